"""The Slicer module (MitralGeom/MitralGeom.py + its .ui) on Slicer's own Python layer.

3D Slicer does not run on the build machines. The slicer harness (a Slicer without Qt: Slicer's
released Python sources over slicer-core's MRML and module logics, with Qt stand-ins) lets the
module run as a user clicks it. Each flow runs in a subprocess of its own (the harness takes
over the ``slicer`` module of its process) and asserts the scene after each step.

The harness is looked for in $MITRALGEOM_SLICER_HARNESS, else beside the checkout
(../shared/slicer-harness); the tests are skipped when it is absent. $MITRALGEOM_SLICER_TAG
picks the Slicer tag (default v5.12.3).
"""

import hashlib
import logging
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HARNESS = Path(os.environ.get("MITRALGEOM_SLICER_HARNESS") or ROOT.parent / "shared" / "slicer-harness")
TAG = os.environ.get("MITRALGEOM_SLICER_TAG", "v5.12.3")
FLOWS = ("widget", "console", "mvtool", "sample_data")

if __name__ != "__main__":
    import pytest

    if not (HARNESS / "slicer_env.py").is_file():
        pytest.skip(f"no slicer harness at {HARNESS} (set MITRALGEOM_SLICER_HARNESS): the Slicer module "
                    "flows are not run", allow_module_level=True)

    def _run_flow(flow):
        env = dict(os.environ, MPLBACKEND="Agg", MITRALGEOM_SLICER_HARNESS=str(HARNESS))
        env.pop("SLICER_HARNESS_KEEP", None)
        return subprocess.run([sys.executable, __file__, flow], capture_output=True, encoding="utf-8",
                              errors="replace", env=env, timeout=900,
                              cwd=tempfile.gettempdir())

    @pytest.fixture(scope="module")
    def flow_runs():
        """All flows started at once, two at a time (one per core); each test waits for its own."""
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=2) as pool:
            yield {flow: pool.submit(_run_flow, flow) for flow in FLOWS}

    @pytest.mark.parametrize("flow", FLOWS)
    def test_module_flow_on_slicer(flow, flow_runs):
        r = flow_runs[flow].result()
        out = (r.stdout + r.stderr)[-6000:]
        assert r.returncode == 0 and f"flow {flow}: ok" in r.stdout, out
        # nothing a user would see in Slicer's console: tracebacks, MRML/VTK errors
        noise = [line for line in r.stderr.splitlines() if "Traceback" in line or "ERR|" in line or "Error:" in line]
        assert not noise, "\n".join(noise[:20])


# ---------------------------------------------------------------------------- inside the subprocess
class Recorder:
    """Messages the user would see (error/warning popups) and ERROR log records."""

    def __init__(self, slicer):
        self.errors, self.warnings, self.log_errors = [], [], []
        util = slicer.util
        self._orig = (util.errorDisplay, util.warningDisplay)
        util.errorDisplay = lambda text, *a, **k: self.errors.append(text)
        util.warningDisplay = lambda text, *a, **k: self.warnings.append(text)
        rec = self

        class Handler(logging.Handler):
            def emit(self, record):
                # errors, and what real Qt would warn about (bad signal names ...)
                message = record.getMessage()
                if message.startswith("MRMLIDImageIO is not available"):
                    return  # Slicer 5.10's sitkUtils without Slicer's own SimpleITK (PyPI's lacks it)
                if record.levelno >= logging.ERROR or record.name == "harness":
                    rec.log_errors.append(message)

        logging.getLogger().addHandler(Handler())

    def clear(self):
        self.errors.clear()
        self.warnings.clear()
        self.log_errors.clear()

    def assert_quiet(self, step):
        assert not self.errors, f"{step}: error popup {self.errors}"
        assert not self.log_errors, f"{step}: errors logged {self.log_errors}"


def start():
    sys.path.insert(0, str(HARNESS))
    import slicer_env

    slicer_env.start(TAG, project_root=str(ROOT))
    import slicer

    return slicer_env, slicer


def click(button):
    """A user's click: the button must be enabled; a slot that raises would print a traceback."""
    assert button.enabled, f"{button.objectName} is disabled"
    assert button.click()


def combo_items(combo):
    count = combo.count() if callable(combo.count) else combo.count  # a property in PythonQt
    return [combo.itemText(i) for i in range(count)]


def folder_nodes(slicer, name):
    sh = slicer.vtkMRMLSubjectHierarchyNode.GetSubjectHierarchyNode(slicer.mrmlScene)
    folder = sh.GetItemChildWithName(sh.GetSceneItemID(), name)
    if not folder:
        return {}
    import vtk

    ids = vtk.vtkIdList()
    sh.GetItemChildren(folder, ids)
    nodes = [sh.GetItemDataNode(ids.GetId(i)) for i in range(ids.GetNumberOfIds())]
    return {n.GetName(): n for n in nodes if n is not None}


def measurements(table_node):
    t = table_node.GetTable()
    return {t.GetValue(i, 0).ToString(): t.GetValue(i, 1).ToDouble() for i in range(t.GetNumberOfRows())}


def segment_voxels(segmentation_node, name):
    import SimpleITK as sitk

    from MitralGeomLib import mrml

    seg_id = segmentation_node.GetSegmentation().GetSegmentIdBySegmentName(name)
    return int(sitk.GetArrayFromImage(mrml.segment_mask_image(segmentation_node, seg_id)).sum())


def type_code(segment):
    import slicer

    entry = slicer.vtkSlicerTerminologyEntry()
    assert slicer.vtkSlicerTerminologiesModuleLogic.DeserializeTerminologyEntry(segment.GetTerminology(), entry), \
        f"segment {segment.GetName()!r} has no terminology"
    return entry.GetTypeObject().GetCodeValue()


def thickness_rms(module, slicer, folder):
    import numpy as np

    import MitralGeomLib as mg
    from MitralGeomLib import mrml

    errors = module.phantomThicknessErrors(mrml.model_from_scene(slicer.mrmlScene, folder), mg.make_phantom())
    return float(np.sqrt(np.mean(errors ** 2)))


def flow_widget():
    import numpy as np

    slicer_env, slicer = start()
    rec = Recorder(slicer)
    module, _instance, _parent = slicer_env.load_module("MitralGeom")
    widget, parent = slicer_env.create_widget(module)  # crash 1 (Choice annotations): setup() must not raise
    slicer_env.enter(widget, parent)
    ui, scene = widget.ui, slicer.mrmlScene
    p = widget._parameterNode
    assert p is not None and widget._parameterNodeGuiTag is not None

    # --- the GUI is bound to the parameter node, both ways
    assert combo_items(ui.poseModeComboBox) == module.POSE_MODES
    assert combo_items(ui.exportFormatComboBox) == module.EXPORT_FORMATS
    ui.poseModeComboBox.currentIndex = 1
    assert p.poseMode == "z-axis"
    p.exportFormat = "febio"
    assert ui.exportFormatComboBox.currentText == "febio"
    p.poseMode, p.exportFormat = "free", "abaqus"
    s = ui.levelSlider
    assert (s.minimum, s.maximum, s.value) == (0.5, 1.0, 1.0) and 0 < s.singleStep <= 0.01 and s.decimals >= 3
    s.value = 0.955
    assert p.level == 0.955
    p.level = 1.0
    s = ui.modeSdSlider
    assert (s.minimum, s.maximum, s.value) == (-3.0, 3.0, 2.0) and 0 < s.singleStep <= 0.25
    assert ui.timeStepSpinBox.singleStep < 0.01 and ui.closingSpinBox.singleStep <= 0.1
    # leaving and entering again re-binds without error
    slicer_env.exit_(widget, parent)
    slicer_env.enter(widget, parent)
    p = widget._parameterNode
    rec.assert_quiet("setup / enter")

    # --- 1. Input: Create phantom
    click(ui.createPhantomButton)
    seg, volume, model = p.inputSegmentation, p.inputVolume, p.inputModel
    assert (seg.GetName(), volume.GetName(), model.GetName()) == ("phantom segmentation", "phantom micro-CT",
                                                                   "phantom leaflets")
    segmentation = seg.GetSegmentation()
    assert segmentation.GetSourceRepresentationName() == "Binary labelmap"
    leaflets = segmentation.GetSegment(segmentation.GetSegmentIdBySegmentName("leaflets"))
    assert type_code(leaflets) == "46807008"  # SCT Mitral valve leaflet
    voxels = segment_voxels(seg, "leaflets")
    assert voxels > 10000 and volume.GetImageData() is not None
    editor = ui.segmentEditorWidget
    assert editor.segmentationNode() is seg and editor.sourceVolumeNode() is volume
    assert editor.mrmlSegmentEditorNode().GetScene() is scene
    rec.assert_quiet("create phantom")

    # --- 2. Preprocess: one new volume, named once
    p.iterations = 2
    click(ui.preprocessButton)
    assert p.inputVolume.GetName() == "phantom micro-CT denoised" and p.inputVolume is not volume
    assert editor.sourceVolumeNode() is p.inputVolume
    assert slicer.util.arrayFromVolume(p.inputVolume).shape == slicer.util.arrayFromVolume(volume).shape
    rec.assert_quiet("preprocess")

    # --- 3. Segment: standard segments with terminology, then clean-up (crash 2)
    click(ui.createSegmentsButton)
    names = [segmentation.GetNthSegment(i).GetName() for i in range(segmentation.GetNumberOfSegments())]
    assert names == ["leaflets", "chordae tendineae", "papillary muscles"], names
    codes = {n: type_code(segmentation.GetSegment(segmentation.GetSegmentIdBySegmentName(n))) for n in names}
    assert codes == {"leaflets": "46807008", "chordae tendineae": "102298001", "papillary muscles": "71616004"}
    assert p.leafletSegments == "leaflets"
    p.closingMm = 0.25
    click(ui.cleanUpButton)
    after = segment_voxels(seg, "leaflets")
    assert abs(after - voxels) < 0.05 * voxels, (voxels, after)
    assert segmentation.GetSourceRepresentationName() == "Binary labelmap"
    rec.assert_quiet("clean up")

    # --- 4. Analyze: packages missing (declined, then testing mode) -> a message, nothing else
    # Slicer 5.12+: slicer.packaging checks and installs; 5.10: the module's own check, util.pip_install
    try:
        import slicer.packaging as installer
        check_name = "pip_check"
    except ImportError:
        installer, check_name = module, "_satisfied"
    install_owner = installer if installer is not module else slicer.util
    real_check, real_install = getattr(installer, check_name), install_owner.pip_install
    real_confirm = slicer.util.confirmOkCancelDisplay
    installed = []
    setattr(installer, check_name, lambda r, *a: bool(installed) or "finufft" not in str(r))
    slicer.util.confirmOkCancelDisplay = lambda *a, **k: False
    click(ui.analyzeButton)
    assert "finufft" in ui.statusLabel.text and rec.warnings and "finufft" in rec.warnings[-1]
    assert not folder_nodes(slicer, p.resultName)
    slicer.app.setTestingEnabled(True)
    rec.warnings.clear()
    click(ui.analyzeButton)
    assert rec.warnings and "finufft" in rec.warnings[-1] and not folder_nodes(slicer, p.resultName)
    slicer.app.setTestingEnabled(False)
    rec.assert_quiet("missing packages")
    # accepted: pip installs (stubbed here), then the analysis goes on -- cancelled at once
    slicer.util.confirmOkCancelDisplay = lambda *a, **k: True
    install_owner.pip_install = lambda reqs, **k: installed.append(list(reqs))
    real_dialog = slicer.util.createProgressDialog

    def cancelling_dialog(*a, **k):
        dialog = real_dialog(*a, **k)
        dialog.cancel()
        return dialog

    slicer.util.createProgressDialog = cancelling_dialog
    n_nodes = scene.GetNumberOfNodes()
    rec.clear()
    click(ui.analyzeButton)  # --- 4. Cancel: no popup, no traceback, a clean status
    assert installed and "finufft" in installed[0][0]
    assert "cancelled" in ui.statusLabel.text.lower()
    assert scene.GetNumberOfNodes() == n_nodes and not folder_nodes(slicer, p.resultName)
    rec.assert_quiet("cancel")
    slicer.util.createProgressDialog = real_dialog
    setattr(installer, check_name, real_check)
    install_owner.pip_install, slicer.util.confirmOkCancelDisplay = real_install, real_confirm

    # the analysis itself
    p.resultName = "Phantom valve"
    assert not ui.applyLevelButton.enabled
    click(ui.analyzeButton)
    nodes = folder_nodes(slicer, "Phantom valve")
    for role in ("medial surface", "atrial surface", "ventricular surface", "annulus", "free edge", "measurements",
                 "superquadric parameters", "power spectrum", "valve model data"):
        assert role in nodes, (role, sorted(nodes))
    assert nodes["annulus"].GetClassName() == "vtkMRMLMarkupsClosedCurveNode"
    rms = thickness_rms(module, slicer, "Phantom valve")
    assert rms < 0.05, f"thickness RMS {rms:.3f} mm against the phantom's truth"
    meas = measurements(nodes["measurements"])
    assert 0.5 < meas["Mean thickness"] < 1.5 and ui.applyLevelButton.enabled and ui.exportButton.enabled
    assert "Phantom valve" in ui.statusLabel.text
    rec.assert_quiet("analyze")

    # --- 5. Level of detail
    full = slicer.util.arrayFromModelPoints(nodes["atrial surface"]).copy()
    ui.levelSlider.value = 0.9
    click(ui.applyLevelButton)
    coarse = slicer.util.arrayFromModelPoints(nodes["atrial surface"])
    assert coarse.shape == full.shape and 1e-4 < np.abs(coarse - full).max() < 1.0
    assert folder_nodes(slicer, "Phantom valve")["atrial surface"] is nodes["atrial surface"]  # updated in place
    rec.assert_quiet("level of detail")

    # --- 6. Export
    export_dir = tempfile.mkdtemp()
    ui.exportDirectoryButton.directory = export_dir
    p.exportFormat = "vtp"
    click(ui.exportButton)
    written = sorted(os.listdir(export_dir))
    assert "medial.vtp" in written or any(f.endswith(".vtp") for f in written), written
    rec.assert_quiet("export")

    # --- 6b. Structural attributes: a fibre field (CSV) on the valve, its glyphs, FE export with it
    import MitralGeomLib as mg
    from MitralGeomLib.fibres import write_fibres_csv
    from MitralGeomLib.phantom_fibres import phantom_fibres

    fibres, _ = phantom_fibres(mg.make_phantom(), dispersed=False, with_splay=True)
    fibre_csv = write_fibres_csv(fibres, os.path.join(tempfile.mkdtemp(), "fibres.csv"))
    widget.fibrePathLineEdit.currentPath = str(fibre_csv)
    click(widget.loadFibresButton)
    assert "Fibres:" in ui.statusLabel.text, ui.statusLabel.text
    glyphs = folder_nodes(slicer, "Phantom valve")["fibre directions"]
    assert glyphs.GetPolyData().GetNumberOfLines() > 500
    assert glyphs.GetDisplayNode().GetActiveScalarName() == "fibre_splay_deg"
    p.exportFormat = "abaqus"
    fe_dir = tempfile.mkdtemp()
    ui.exportDirectoryButton.directory = fe_dir
    click(ui.exportButton)
    inp = open(os.path.join(fe_dir, "medial_shells.inp")).read()
    assert "*ORIENTATION, NAME=FIBRE_ORI" in inp and "ORIENTATION=FIBRE_ORI" in inp and "*NODAL THICKNESS" in inp
    rec.assert_quiet("fibres")

    # --- 7. Population: a second valve (the phantom's exact surface), mean and a mode; the
    # population directory is empty by default: nothing from the working directory
    work = tempfile.mkdtemp()
    os.makedirs(os.path.join(work, "stray result"))
    Path(work, "stray result", "model.json").write_text("{}", encoding="utf-8")  # would break the mean if scanned
    os.chdir(work)
    p.inputSegmentation = None
    p.resultName = "Phantom model valve"
    p.K, p.L = 16, 32
    click(ui.analyzeButton)
    assert folder_nodes(slicer, "Phantom model valve")
    assert thickness_rms(module, slicer, "Phantom model valve") < 0.05
    p.populationFolders = "Phantom valve, Phantom model valve"
    assert ui.populationDirectoryPathLineEdit.currentPath == ""
    click(ui.computeMeanButton)
    assert "Mean of 2 valves" in ui.statusLabel.text, ui.statusLabel.text
    assert "medial surface" in folder_nodes(slicer, "Population mean")
    p.mode, p.modeSd = 0, 1.5
    click(ui.showModeButton)
    assert "medial surface" in folder_nodes(slicer, "Population mode")
    rec.assert_quiet("population")

    # --- leaving the module: the embedded editor's effect is switched off, the GUI unbound
    calls = []
    real_set_effect = editor.setActiveEffect
    editor.setActiveEffect = lambda effect: calls.append(effect)
    slicer_env.exit_(widget, parent)
    assert calls == [None] and widget._parameterNodeGuiTag is None
    editor.setActiveEffect = real_set_effect
    p.poseMode = "thesis"
    assert ui.poseModeComboBox.currentText == "free"  # not bound while away
    slicer_env.enter(widget, parent)
    assert ui.poseModeComboBox.currentText == "thesis"
    p.poseMode = "free"

    # --- save and reload: .mrb, then a .mrml with its data files (a scene saved to a directory)
    scene_dir = tempfile.mkdtemp()
    for fname in ("valve.mrb", "valve scene"):
        path = os.path.join(scene_dir, fname)
        assert slicer.util.saveScene(path)
        if not fname.endswith(".mrb"):
            path = next(str(f) for f in Path(path).glob("*.mrml"))
        scene.Clear(0)
        assert widget._parameterNode is not None and widget._parameterNode.inputSegmentation is None
        assert editor.mrmlSegmentEditorNode() is not None and editor.mrmlSegmentEditorNode().GetScene() is scene
        slicer.util.loadScene(path, {"clear": True})
        p = widget._parameterNode
        assert p.resultName == "Phantom model valve" and p.inputModel is not None, (fname, p.resultName)
        assert widget.logic.hasResult("Phantom valve"), fname
        assert editor.mrmlSegmentEditorNode().GetScene() is scene
        p.resultName = "Phantom valve"
        p.level = 0.95
        click(ui.applyLevelButton)
        p.resultName = "Phantom model valve"
        rec.assert_quiet(f"reload {fname}")

    # --- 3. close the scene: a new editor node in the scene, a fresh parameter node
    scene.Clear(0)
    assert editor.mrmlSegmentEditorNode() is not None and editor.mrmlSegmentEditorNode().GetScene() is scene
    p = widget._parameterNode
    assert p is not None and p.inputSegmentation is None and p.resultName == "Mitral valve"
    click(ui.createPhantomButton)
    assert editor.segmentationNode() is p.inputSegmentation and editor.sourceVolumeNode() is p.inputVolume
    assert editor.mrmlSegmentEditorNode().GetScene() is scene
    rec.assert_quiet("close scene")


def flow_console():
    """The README's console lines, then the module's own self-test."""
    import numpy as np

    slicer_env, slicer = start()
    rec = Recorder(slicer)
    module, _instance, _parent = slicer_env.load_module("MitralGeom")
    import MitralGeom

    logic = MitralGeom.MitralGeomLogic()
    nodes = logic.createPhantom()
    seg = nodes["segmentation"]
    assert seg.GetSegmentation().GetSourceRepresentationName() == "Binary labelmap"
    logic.cleanUpSegment(seg, "leaflets", nodes["volume"], 0.25)  # crash 2, from the console
    logic.analyze(seg, ["leaflets"], "Phantom valve")
    assert thickness_rms(module, slicer, "Phantom valve") < 0.05
    folder = folder_nodes(slicer, "Phantom valve")
    before = slicer.util.arrayFromModelPoints(folder["medial surface"]).copy()
    logic.updateLevel("Phantom valve", 0.99)
    assert np.abs(slicer.util.arrayFromModelPoints(folder["medial surface"]) - before).max() > 0
    out = tempfile.mkdtemp()
    files = logic.export("Phantom valve", out, "febio")
    assert files and all(os.path.isfile(f) for f in files) and any(str(f).endswith(".feb") for f in files)
    # closed-valve segments: anterior and posterior leaflets with their terminology
    made = logic.createStandardSegments(seg, leafletsApart=True)
    segmentation = seg.GetSegmentation()
    names = [segmentation.GetSegment(i).GetName() for i in made]
    assert names == ["anterior leaflet", "posterior leaflet", "chordae tendineae", "papillary muscles"], names
    assert [type_code(segmentation.GetSegment(i)) for i in made[:2]] == ["21498007", "57793009"]
    assert [logic.leafletName(segmentation.GetSegment(i)) for i in made[:2]] == ["anterior", "posterior"]
    # missing packages from the console: a clear error naming them
    real = MitralGeom.missingRequirements
    MitralGeom.missingRequirements = lambda: ["finufft>=2.3"]
    try:
        logic.analyze(seg, ["leaflets"], "Other")
    except RuntimeError as exc:
        assert "finufft" in str(exc)
    else:
        raise AssertionError("analyze ran without its packages")
    finally:
        MitralGeom.missingRequirements = real
    assert MitralGeom.loadRequirements() == [r for r in MitralGeom.loadRequirements() if not r.startswith("#")]
    assert {r.split(">")[0] for r in MitralGeom.loadRequirements()} == {"finufft", "scikit-image", "slicerio",
                                                                      "threadpoolctl"}
    assert MitralGeom.missingRequirements() == []
    rec.assert_quiet("console")
    # the module's self-test (as Slicer's test runner calls it)
    MitralGeom.MitralGeomTest().runTest()
    rec.assert_quiet("self-test")


def flow_mvtool():
    """The shipped 3-D TEE label map through Slicer segments (the widget) and through the library."""
    slicer_env, slicer = start()
    rec = Recorder(slicer)
    module, _instance, _parent = slicer_env.load_module("MitralGeom")
    widget, parent = slicer_env.create_widget(module)
    slicer_env.enter(widget, parent)
    ui, p = widget.ui, widget._parameterNode

    import MitralGeomLib as mg
    from MitralGeomLib import imaging

    path = mg.sample_data_path("mvtool_3dtee/008_00_gt.nii.gz")
    labelmap = slicer.util.loadLabelVolume(str(path), {"name": "mvtool 008 manual"})
    p.inputVolume = labelmap
    click(ui.importLabelmapButton)
    seg = p.inputSegmentation
    segmentation = seg.GetSegmentation()
    names = [segmentation.GetNthSegment(i).GetName() for i in range(segmentation.GetNumberOfSegments())]
    assert names == ["annulus", "anterior leaflet", "posterior leaflet"], names
    assert [type_code(segmentation.GetNthSegment(i)) for i in (1, 2)] == ["21498007", "57793009"]
    assert p.leafletsApart and p.leafletSegments == "anterior leaflet, posterior leaflet"
    # Slicer's own closed-surface conversion settings play no part
    seg.GetSegmentation().SetConversionParameter("Smoothing factor", "0.9")
    p.resultName = "mvtool"
    click(ui.analyzeButton)
    ours = measurements(folder_nodes(slicer, "mvtool")["measurements"])
    lm = imaging.read_image(path)
    model = mg.analyze(imaging.label_surfaces(lm, {"anterior": 2, "posterior": 3}))
    theirs = model.measurements()
    # the self-check rides along in the table, one row per leaflet and check
    checks = {k: v for k, v in ours.items() if k.startswith("Self-check ")}
    ours = {k: v for k, v in ours.items() if k not in checks}
    assert set(ours) == set(theirs), sorted(set(ours) ^ set(theirs))
    assert checks and set(checks) == {f"Self-check {n}: {k}" for n, q in model.quality.items() for k in q}
    assert model.warnings == [] and widget.logic.lastWarnings == []
    for key in ("Mean thickness", "Annulus circumference (3D)", "A-P distance", "AL-PM distance",
                "Leaflet area (atrial) - anterior (3D)", "Leaflet area (atrial) - posterior (3D)"):
        assert abs(ours[key] - theirs[key]) <= 0.01 * abs(theirs[key]), (key, ours[key], theirs[key])
    print(f"mvtool through Slicer: mean thickness {ours['Mean thickness']:.3f} mm, annulus "
          f"{ours['Annulus circumference (3D)']:.1f} mm; library {theirs['Mean thickness']:.3f} mm, "
          f"{theirs['Annulus circumference (3D)']:.1f} mm")
    rec.assert_quiet("mvtool")


def flow_sample_data():
    """Sample Data registration, template style, on application start-up."""
    import types

    slicer_env, slicer = start()
    rec = Recorder(slicer)
    connected = []
    slicer.app.connect = lambda signal, slot: connected.append((signal, slot))
    registered, categories = [], []

    class SampleDataLogic:
        @staticmethod
        def registerCustomSampleDataCategory(category, title):
            categories.append((category, title))

        @staticmethod
        def registerCustomSampleDataSource(**kwargs):
            registered.append(kwargs)

    sys.modules["SampleData"] = types.SimpleNamespace(SampleDataLogic=SampleDataLogic)
    module, _instance, _parent = slicer_env.load_module("MitralGeom")
    assert connected == [("startupCompleted()", module.registerSampleData)]
    module.registerSampleData()
    assert categories == [("MitralGeom", "Mitral valve")]
    assert [r["sampleName"] for r in registered] == ["MitralGeomPhantom", "MitralValve3DTEE",
                                                     "MitralValve3DTEEPredicted"]
    import urllib.parse
    import urllib.request

    logic = module.MitralGeomLogic()
    for r in registered:
        path = urllib.request.url2pathname(urllib.parse.urlparse(r["uris"]).path)
        assert os.path.isfile(path) and os.path.isfile(os.path.join(os.path.dirname(path), "LICENSE")), path
        assert r["checksums"] == "SHA256:" + hashlib.sha256(Path(path).read_bytes()).hexdigest()
        assert os.path.isfile(r["thumbnailFileName"]) and r["loadFileProperties"] == {"labelmap": True}
        # what SampleData then does: load the file as a label map under the node name
        node = slicer.util.loadLabelVolume(path, {"name": r["nodeNames"]})
        seg = logic.segmentationFromLabelmap(node)
        names = [seg.GetSegmentation().GetNthSegment(i).GetName() for i in range(seg.GetSegmentation().GetNumberOfSegments())]
        assert names == (["leaflets"] if "Phantom" in r["sampleName"] else ["annulus", "anterior leaflet",
                                                                            "posterior leaflet"]), names
    # the shipped phantom label map is the library's phantom (regenerate it if the phantom changes)
    import numpy as np
    import SimpleITK as sitk

    import MitralGeomLib as mg
    from MitralGeomLib.phantom import make_phantom_image

    shipped = sitk.ReadImage(str(mg.sample_data_path("phantom/phantom_leaflets_label.nii.gz")))
    made = make_phantom_image(mg.make_phantom()).tissue_mask
    assert shipped.GetSize() == made.GetSize() and np.allclose(shipped.GetOrigin(), made.GetOrigin())
    assert np.array_equal(sitk.GetArrayFromImage(shipped), sitk.GetArrayFromImage(made))
    assert (ROOT / "Resources" / "Screenshot.png").is_file()  # the extension's screenshot URL
    rec.assert_quiet("sample data")


if __name__ == "__main__":
    flow = sys.argv[1]
    logging.basicConfig(level=logging.WARNING)
    globals()["flow_" + flow]()
    print(f"flow {flow}: ok", flush=True)
