"""Mitral Valve Geometry: the 3D Slicer module of MitralGeom.

A thin widget and a logic class over the MitralGeomLib library (which does all the work;
see MitralGeomLib.mrml for the scene bridge). The logic works without the widget, from
Slicer's Python console:

    import MitralGeom
    logic = MitralGeom.MitralGeomLogic()
    nodes = logic.createPhantom()                       # model + segmentation + volume
    folder = logic.analyze(nodes["segmentation"], ["leaflets"], resultName="Phantom valve")
    logic.updateLevel("Phantom valve", 0.99)            # 99% of the spectral power
    logic.export("Phantom valve", "/tmp/valve", "abaqus")
"""

import logging
import os
import sys
from typing import Annotated

import slicer
import vtk
from slicer import vtkMRMLModelNode, vtkMRMLScalarVolumeNode, vtkMRMLSegmentationNode
from slicer.parameterNodeWrapper import WithinRange, parameterNodeWrapper
from slicer.ScriptedLoadableModule import (ScriptedLoadableModule, ScriptedLoadableModuleLogic,
                                           ScriptedLoadableModuleTest, ScriptedLoadableModuleWidget)
from slicer.util import VTKObservationMixin

# Installed extension: MitralGeomLib sits beside this file in the scripted-modules folder.
# Development checkout: it is the sibling folder of this module's folder.
_here = os.path.dirname(os.path.abspath(__file__))
for _candidate in (_here, os.path.dirname(_here)):
    if os.path.isdir(os.path.join(_candidate, "MitralGeomLib")) and _candidate not in sys.path:
        sys.path.append(_candidate)

#: Packages Slicer does not bundle (Resources/requirements.txt lists the same).
REQUIREMENTS = {"finufft": "finufft>=2.2", "skimage": "scikit-image>=0.22", "slicerio": "slicerio>=1.0",
                "threadpoolctl": "threadpoolctl>=3.1"}

#: Segments created for the Segment Editor: name -> (color, SNOMED-CT code of the structure).
SEGMENTS = {
    "leaflets": ((0.85, 0.55, 0.35), "91134007"),  # mitral valve leaflet structure
    "chordae tendineae": ((0.95, 0.9, 0.6), "25526002"),
    "papillary muscles": ((0.75, 0.2, 0.2), "13456006"),
}


def ensureDependencies(requester: str = "MitralGeom") -> bool:
    """Install the missing Python packages after a confirmation; True when all are there."""
    import importlib.util

    missing = [req for module, req in REQUIREMENTS.items() if importlib.util.find_spec(module) is None]
    if not missing:
        return True
    try:
        from slicer.packaging import pip_ensure  # Slicer 5.12+
    except ImportError:
        pip_ensure = None
    if pip_ensure is not None:
        from packaging.requirements import Requirement

        pip_ensure([Requirement(r) for r in missing], requester=requester)
    else:
        if not slicer.util.confirmOkCancelDisplay(
                f"MitralGeom needs these Python packages: {', '.join(missing)}. Install them now?",
                windowTitle="Install Python packages"):
            return False
        slicer.util.pip_install(" ".join(missing))
    return all(importlib.util.find_spec(module) is not None for module in REQUIREMENTS)


#
# MitralGeom
#
class MitralGeom(ScriptedLoadableModule):
    def __init__(self, parent):
        ScriptedLoadableModule.__init__(self, parent)
        self.parent.title = "Mitral Valve Geometry"
        self.parent.categories = ["Cardiac"]
        self.parent.dependencies = ["Segmentations", "Markups", "Models", "Tables", "Plots"]
        self.parent.contributors = ["MitralGeom developers"]
        self.parent.helpText = (
            "Superquadric and sparse spectral models of mitral valve leaflets: atrial and ventricular "
            "surfaces, medial surface with a thickness field, annulus and free edge, measurements, and "
            "export for finite-element solvers. Input: a segmentation, a model or a micro-CT/CT volume.")
        self.parent.acknowledgementText = (
            "The method is that of the thesis 'The Mitral Valve Computational Anatomy and Geometry Analysis'.")


#
# Parameter node
#
@parameterNodeWrapper
class MitralGeomParameterNode:
    inputVolume: vtkMRMLScalarVolumeNode
    inputSegmentation: vtkMRMLSegmentationNode
    inputModel: vtkMRMLModelNode
    medianRadius: Annotated[int, WithinRange(0, 5)] = 1
    timeStep: Annotated[float, WithinRange(0.0001, 0.125)] = 0.001
    iterations: Annotated[int, WithinRange(0, 200)] = 10
    closingMm: Annotated[float, WithinRange(0.0, 5.0)] = 0.5
    leafletSegments: str = "leaflets"
    poseMode: str = "free"
    K: Annotated[int, WithinRange(1, 64)] = 16
    L: Annotated[int, WithinRange(1, 128)] = 32
    lam: Annotated[float, WithinRange(0.0, 1.0)] = 1e-4
    resultName: str = "Mitral valve"
    level: Annotated[float, WithinRange(0.5, 1.0)] = 1.0
    exportFormat: str = "abaqus"
    exportMinThicknessMm: Annotated[float, WithinRange(0.0, 2.0)] = 0.0  # 0: refuse shells with thickness <= 0
    populationFolders: str = ""
    mode: Annotated[int, WithinRange(0, 20)] = 0
    modeSd: Annotated[float, WithinRange(-3.0, 3.0)] = 2.0


#
# Widget
#
class MitralGeomWidget(ScriptedLoadableModuleWidget, VTKObservationMixin):
    def __init__(self, parent=None) -> None:
        ScriptedLoadableModuleWidget.__init__(self, parent)
        VTKObservationMixin.__init__(self)
        self.logic = None
        self._parameterNode = None
        self._parameterNodeGuiTag = None

    def setup(self) -> None:
        ScriptedLoadableModuleWidget.setup(self)
        uiWidget = slicer.util.loadUI(self.resourcePath("UI/MitralGeom.ui"))
        self.layout.addWidget(uiWidget)
        self.ui = slicer.util.childWidgetVariables(uiWidget)
        uiWidget.setMRMLScene(slicer.mrmlScene)
        self.logic = MitralGeomLogic()

        self.ui.segmentEditorWidget.setMRMLSegmentEditorNode(self.logic.getSegmentEditorNode())
        self.ui.exportDirectoryButton.directory = slicer.app.defaultScenePath

        self.ui.createPhantomButton.connect("clicked(bool)", self.onCreatePhantom)
        self.ui.preprocessButton.connect("clicked(bool)", self.onPreprocess)
        self.ui.createSegmentsButton.connect("clicked(bool)", self.onCreateSegments)
        self.ui.cleanUpButton.connect("clicked(bool)", self.onCleanUp)
        self.ui.analyzeButton.connect("clicked(bool)", self.onAnalyze)
        self.ui.applyLevelButton.connect("clicked(bool)", self.onApplyLevel)
        self.ui.exportButton.connect("clicked(bool)", self.onExport)
        self.ui.inputSegmentationSelector.connect("currentNodeChanged(vtkMRMLNode*)", self.onSegmentationChanged)
        self.ui.computeMeanButton.connect("clicked(bool)", self.onComputeMean)
        self.ui.showModeButton.connect("clicked(bool)", self.onShowMode)

        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.StartCloseEvent, self.onSceneStartClose)
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.EndCloseEvent, self.onSceneEndClose)
        self.initializeParameterNode()

    def cleanup(self) -> None:
        self.removeObservers()

    def enter(self) -> None:
        self.initializeParameterNode()

    def exit(self) -> None:
        if self._parameterNode:
            self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
            self._parameterNodeGuiTag = None
            self.removeObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._updateButtons)

    def onSceneStartClose(self, caller, event) -> None:
        self.setParameterNode(None)

    def onSceneEndClose(self, caller, event) -> None:
        if self.parent.isEntered:
            self.initializeParameterNode()

    def initializeParameterNode(self) -> None:
        self.setParameterNode(self.logic.getParameterNode())

    def setParameterNode(self, inputParameterNode) -> None:
        if self._parameterNode:
            self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
            self.removeObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._updateButtons)
        self._parameterNode = inputParameterNode
        if self._parameterNode:
            self._parameterNodeGuiTag = self._parameterNode.connectGui(self.ui)
            self.addObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._updateButtons)
            self._updateButtons()

    def _updateButtons(self, caller=None, event=None) -> None:
        p = self._parameterNode
        hasInput = bool(p and (p.inputSegmentation or p.inputModel))
        self.ui.analyzeButton.enabled = hasInput
        self.ui.preprocessButton.enabled = bool(p and p.inputVolume)
        self.ui.cleanUpButton.enabled = bool(p and p.inputSegmentation)
        self.ui.createSegmentsButton.enabled = bool(p and p.inputSegmentation)
        done = bool(p and self.logic.hasResult(p.resultName))
        self.ui.applyLevelButton.enabled = done
        self.ui.exportButton.enabled = done

    def onSegmentationChanged(self, node) -> None:
        self.ui.segmentEditorWidget.setSegmentationNode(node)
        if self._parameterNode and self._parameterNode.inputVolume:
            self.ui.segmentEditorWidget.setSourceVolumeNode(self._parameterNode.inputVolume)

    # --- actions
    def onCreatePhantom(self) -> None:
        with slicer.util.tryWithErrorDisplay("Could not create the phantom.", waitCursor=True):
            nodes = self.logic.createPhantom()
            self._parameterNode.inputModel = nodes["model"]
            self._parameterNode.inputSegmentation = nodes["segmentation"]
            self._parameterNode.inputVolume = nodes["volume"]
            self.ui.statusLabel.text = "Phantom created: analyse its 'leaflets' segment."

    def onPreprocess(self) -> None:
        p = self._parameterNode
        with slicer.util.tryWithErrorDisplay("Denoising failed.", waitCursor=True):
            out = self.logic.preprocess(p.inputVolume, p.medianRadius, p.timeStep, p.iterations)
            p.inputVolume = out
            self.ui.statusLabel.text = f"Denoised volume: {out.GetName()}"

    def onCreateSegments(self) -> None:
        with slicer.util.tryWithErrorDisplay("Could not create the segments.", waitCursor=True):
            self.logic.createStandardSegments(self._parameterNode.inputSegmentation)

    def onCleanUp(self) -> None:
        p = self._parameterNode
        with slicer.util.tryWithErrorDisplay("Clean-up failed.", waitCursor=True):
            name = p.leafletSegments.split(",")[0].strip()
            self.logic.cleanUpSegment(p.inputSegmentation, name, p.inputVolume, p.closingMm)

    def onAnalyze(self) -> None:
        p = self._parameterNode
        if not ensureDependencies():
            return
        progress = slicer.util.createProgressDialog(windowTitle="Mitral valve analysis", labelText="Starting",
                                                    maximum=100)
        cancelled = []

        def report(fraction, message=""):
            progress.setValue(int(100 * fraction))
            progress.labelText = message
            slicer.app.processEvents()
            if progress.wasCanceled:
                cancelled.append(True)
                raise RuntimeError("analysis cancelled")

        try:
            with slicer.util.tryWithErrorDisplay("The analysis failed.", waitCursor=True):
                if p.inputSegmentation:
                    names = [n.strip() for n in p.leafletSegments.split(",") if n.strip()]
                    self.logic.analyze(p.inputSegmentation, names, p.resultName, p.poseMode, p.K, p.L, p.lam, report)
                else:
                    self.logic.analyze(p.inputModel, None, p.resultName, p.poseMode, p.K, p.L, p.lam, report)
                self.ui.statusLabel.text = f"Results in folder '{p.resultName}'."
        finally:
            progress.close()
            if cancelled:
                self.ui.statusLabel.text = "Analysis cancelled."
            self._updateButtons()

    def onApplyLevel(self) -> None:
        p = self._parameterNode
        with slicer.util.tryWithErrorDisplay("Could not update the surfaces.", waitCursor=True):
            self.logic.updateLevel(p.resultName, p.level)

    def onExport(self) -> None:
        p = self._parameterNode
        with slicer.util.tryWithErrorDisplay("Export failed.", waitCursor=True):
            files = self.logic.export(p.resultName, self.ui.exportDirectoryButton.directory, p.exportFormat,
                                      p.level if p.level < 1.0 else None, p.exportMinThicknessMm or None)
            self.ui.statusLabel.text = f"Wrote {len(files)} file(s) to {self.ui.exportDirectoryButton.directory}"


    def onComputeMean(self) -> None:
        p = self._parameterNode
        if not ensureDependencies():
            return
        with slicer.util.tryWithErrorDisplay("Could not compute the population mean.", waitCursor=True):
            folders = [f.strip() for f in p.populationFolders.split(",") if f.strip()]
            directory = self.ui.populationDirectoryButton.directory
            directories = [os.path.join(directory, d) for d in sorted(os.listdir(directory))
                           if os.path.isfile(os.path.join(directory, d, "model.json"))] if directory else []
            pop = self.logic.computePopulation(folders, directories)
            self.ui.modeSpinBox.maximum = max(0, len(pop.modes) - 1)
            self.ui.statusLabel.text = (f"Mean of {len(pop.valves)} valves; mode 1 explains "
                                        f"{100 * pop.explained_variance_ratio[0]:.0f}% of the variance.")

    def onShowMode(self) -> None:
        p = self._parameterNode
        with slicer.util.tryWithErrorDisplay("Could not show the mode.", waitCursor=True):
            self.logic.showMode(p.mode, p.modeSd)


#
# Logic
#
class MitralGeomLogic(ScriptedLoadableModuleLogic):
    """Everything the widget does, usable from the Python console (see the module docstring)."""

    def __init__(self) -> None:
        ScriptedLoadableModuleLogic.__init__(self)
        self._segmentEditorNode = None

    def getParameterNode(self):
        return MitralGeomParameterNode(super().getParameterNode())

    def getSegmentEditorNode(self):
        if self._segmentEditorNode is None:
            self._segmentEditorNode = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLSegmentEditorNode", "MitralGeom editor")
        return self._segmentEditorNode

    def hasResult(self, resultName: str) -> bool:
        from MitralGeomLib import mrml

        try:
            mrml.model_from_scene(slicer.mrmlScene, resultName)
            return True
        except Exception:  # noqa: BLE001 - no result yet
            return False

    def createPhantom(self, spacing: float = 0.25) -> dict:
        """The library's phantom valve as a model, a segmentation ('leaflets') and a volume."""
        import sitkUtils

        import MitralGeomLib as mg
        from MitralGeomLib import mrml
        from MitralGeomLib.phantom import make_phantom_image

        scene = slicer.mrmlScene
        phantom = mg.make_phantom()
        model = mrml.update_model_node(scene.AddNewNodeByClass("vtkMRMLModelNode", "phantom leaflets"), phantom.mesh)
        segmentation = scene.AddNewNodeByClass("vtkMRMLSegmentationNode", "phantom segmentation")
        segmentation.CreateDefaultDisplayNodes()
        ras = phantom.mesh.copy()
        ras.points = ras.points * [-1.0, -1.0, 1.0]
        segmentation.GetSegmentation().SetSourceRepresentationName("Closed surface")
        segmentation.AddSegmentFromClosedSurfaceRepresentation(mg.mesh.to_vtk(ras), "leaflets", SEGMENTS["leaflets"][0])
        image = make_phantom_image(phantom, spacing=spacing)
        volume = sitkUtils.PushVolumeToSlicer(image.image, name="phantom micro-CT")
        return {"model": model, "segmentation": segmentation, "volume": volume}

    def preprocess(self, volumeNode, medianRadius: int = 1, timeStep: float = 0.001, iterations: int = 10):
        """Median + curvature flow into a new volume node."""
        import sitkUtils

        from MitralGeomLib import imaging

        image = sitkUtils.PullVolumeFromSlicer(volumeNode)
        out = imaging.denoise(image, medianRadius, timeStep, iterations)
        return sitkUtils.PushVolumeToSlicer(out, name=slicer.mrmlScene.GenerateUniqueName(volumeNode.GetName() + " denoised"))

    def createStandardSegments(self, segmentationNode) -> list:
        """Empty segments for leaflets, chordae and papillary muscles (standard names and colours)."""
        segmentation = segmentationNode.GetSegmentation()
        made = []
        for name, (color, code) in SEGMENTS.items():
            if not segmentation.GetSegmentIdBySegmentName(name):
                segId = segmentation.AddEmptySegment("", name, color)
                segment = segmentation.GetSegment(segId)
                # SNOMED-CT anatomy code, in Slicer's terminology-entry form
                segment.SetTag(segment.GetTerminologyEntryTagName(),
                               "Segmentation category and type - 3D Slicer General Anatomy list"
                               f"~SCT^123037004^Anatomical Structure~SCT^{code}^{name}~^^"
                               "~Anatomic codes - DICOM master list~^^~^^")
                made.append(segId)
        return made

    def cleanUpSegment(self, segmentationNode, segmentName: str, referenceVolume=None, closingMm: float = 0.5):
        """Closing and largest-component clean-up of one segment, with the library's morphology."""
        import sitkUtils

        from MitralGeomLib import imaging, mrml

        segId = mrml.segment_id_by_name(segmentationNode, segmentName)
        labelmap = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLLabelMapVolumeNode")
        try:
            ids = vtk.vtkStringArray()
            ids.InsertNextValue(segId)
            slicer.modules.segmentations.logic().ExportSegmentsToLabelmapNode(segmentationNode, ids, labelmap, referenceVolume)
            mask = sitkUtils.PullVolumeFromSlicer(labelmap)
            cleaned = imaging.clean_mask(mask, closing_mm=closingMm)
            sitkUtils.PushVolumeToSlicer(cleaned, targetNode=labelmap)
            slicer.util.updateSegmentBinaryLabelmapFromArray(slicer.util.arrayFromVolume(labelmap), segmentationNode,
                                                             segId, labelmap)
        finally:
            slicer.mrmlScene.RemoveNode(labelmap)

    def analyze(self, inputNode, segmentNames=None, resultName: str = "Mitral valve", poseMode: str = "free",
                K: int = 16, L: int = 32, lam: float = 1e-4, progress=None):
        """Analyse segments (each a leaflet, one shared superquadric) or a model; results in a folder."""
        import MitralGeomLib as mg
        from MitralGeomLib import mrml

        if inputNode is None:
            raise ValueError("Choose a segmentation or a model to analyse.")
        if inputNode.IsA("vtkMRMLSegmentationNode"):
            names = segmentNames or ["leaflets"]
            meshes = {n: mrml.mesh_from_segment(inputNode, mrml.segment_id_by_name(inputNode, n)) for n in names}
            if len(meshes) == 1:
                meshes = {"valve": next(iter(meshes.values()))}
        else:
            meshes = {"valve": mrml.mesh_from_model_node(inputNode)}
        meshes = {n: mg.clean_mesh(m) for n, m in meshes.items()}
        settings = mg.Settings(pose_mode=poseMode, K=int(K), L=int(L), lam=float(lam))
        model = mg.analyze(meshes, settings, progress=progress)
        mrml.model_to_scene(slicer.mrmlScene, model, resultName)
        mrml.store_model(slicer.mrmlScene, model, resultName)
        logging.info("MitralGeom: %s analysed into '%s'", inputNode.GetName(), resultName)
        return resultName

    def updateLevel(self, resultName: str, level: float):
        """Re-evaluate the surfaces from the stored coefficients at a level of detail."""
        from MitralGeomLib import mrml

        model = mrml.model_from_scene(slicer.mrmlScene, resultName)
        return mrml.model_to_scene(slicer.mrmlScene, model, resultName, level=None if level >= 1.0 else level)

    def computePopulation(self, folderNames=(), resultDirectories=(), meanName: str = "Population mean"):
        """Mean valve and modes of analysed valves: result folders in the scene and/or result
        directories written by ``mitralgeom analyze``; the mean goes into its own folder."""
        from MitralGeomLib import mrml
        from MitralGeomLib.model import ValveModel
        from MitralGeomLib.population import analyze_population

        models = {name: mrml.model_from_scene(slicer.mrmlScene, name) for name in folderNames}
        models.update({os.path.basename(os.path.normpath(d)): ValveModel.load(d) for d in resultDirectories})
        self.population = analyze_population(models)
        mrml.model_to_scene(slicer.mrmlScene, self.population.mean, meanName)
        mrml.store_model(slicer.mrmlScene, self.population.mean, meanName)
        return self.population

    def showMode(self, mode: int, standardDeviations: float, name: str = "Population mode"):
        """The valve at mean + k SD along a mode, in its own folder (updated in place)."""
        from MitralGeomLib import mrml

        population = getattr(self, "population", None)
        if population is None:
            raise ValueError("Compute the population mean first.")
        return mrml.model_to_scene(slicer.mrmlScene, population.model_along_mode(mode, standardDeviations), name)

    def export(self, resultName: str, directory: str, fmt: str = "abaqus", level=None, minThicknessMm=None) -> list:
        from MitralGeomLib import mrml
        from MitralGeomLib.export import export_model

        model = mrml.model_from_scene(slicer.mrmlScene, resultName)
        return export_model(model, directory, fmt, level, min_thickness_mm=minThicknessMm)


#
# Test
#
class MitralGeomTest(ScriptedLoadableModuleTest):
    """The whole path on the phantom, inside Slicer."""

    def setUp(self):
        slicer.mrmlScene.Clear()

    def runTest(self):
        self.setUp()
        self.test_PhantomEndToEnd()

    def test_PhantomEndToEnd(self):
        import tempfile

        import numpy as np

        self.delayDisplay("Creating the phantom")
        logic = MitralGeomLogic()
        nodes = logic.createPhantom(spacing=0.4)
        self.assertIsNotNone(nodes["volume"].GetImageData())
        self.delayDisplay("Analysing its leaflets")
        logic.analyze(nodes["segmentation"], ["leaflets"], "Phantom valve", K=8, L=16)
        medial = slicer.util.getNode("medial surface")
        thickness = slicer.util.arrayFromModelPointData(medial, "thickness")
        self.assertTrue(0.5 < float(np.median(thickness)) < 1.6)
        logic.updateLevel("Phantom valve", 0.99)
        with tempfile.TemporaryDirectory() as tmp:
            files = logic.export("Phantom valve", tmp, "abaqus")
            self.assertTrue(os.path.exists(files[0]))
        self.delayDisplay("Test passed")
