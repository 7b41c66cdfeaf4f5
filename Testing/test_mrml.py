"""The MRML bridge on real MRML nodes (PyPI slicer-core; no Qt, no Slicer application)."""

import numpy as np
import pytest
from conftest import CHART

import MitralGeomLib as mg

slicer = pytest.importorskip("slicer")


@pytest.fixture()
def scene():
    scene = slicer.vtkMRMLScene()
    app = slicer.vtkSlicerApplicationLogic()
    app.SetMRMLScene(scene)
    logics = []
    for cls, name in (("vtkSlicerSegmentationsModuleLogic", "Segmentations"), ("vtkSlicerMarkupsLogic", "Markups"),
                      ("vtkSlicerModelsLogic", "Models"), ("vtkSlicerTablesLogic", "Tables"),
                      ("vtkSlicerSubjectHierarchyModuleLogic", "SubjectHierarchy"), ("vtkSlicerColorLogic", "Colors")):
        logic = getattr(slicer, cls)()
        if hasattr(logic, "SetMRMLApplicationLogic"):
            logic.SetMRMLApplicationLogic(app)
        logic.SetMRMLScene(scene)
        app.SetModuleLogic(name, logic)
        logics.append(logic)
    slicer.mrmlScene = scene
    yield scene
    scene.Clear(1)


def test_segment_and_model_round_trip_lps_ras(scene):
    from MitralGeomLib import mrml

    ph = mg.make_phantom(n_omega=80, n_s=12)
    poly = mg.mesh.to_vtk(mg.Mesh(ph.mesh.points * [-1, -1, 1], ph.mesh.faces))  # RAS, as Slicer holds it
    seg = scene.AddNewNodeByClass("vtkMRMLSegmentationNode", "valve segmentation")
    seg.GetSegmentation().SetSourceRepresentationName("Closed surface")
    seg_id = seg.AddSegmentFromClosedSurfaceRepresentation(poly, "leaflets")
    back = mrml.mesh_from_segment(seg, seg_id)
    assert back.n_faces == ph.mesh.n_faces
    assert np.abs(back.points - ph.mesh.points).max() < 1e-6
    assert mrml.segment_id_by_name(seg, "leaflets") == seg_id
    with pytest.raises(mg.InputError, match="not in"):
        mrml.mesh_from_segment(seg, "")
    model = scene.AddNewNodeByClass("vtkMRMLModelNode", "leaflets model")
    mrml.update_model_node(model, ph.mesh)
    ras = slicer.util.arrayFromModelPoints(model)
    assert np.allclose(ras, ph.mesh.points * [-1, -1, 1])
    assert np.allclose(mrml.mesh_from_model_node(model).points, ph.mesh.points)


def test_valve_model_into_one_folder_and_updated_in_place(scene):
    from MitralGeomLib import mrml

    ph = mg.make_phantom(n_omega=120, n_s=20)
    model = mg.analyze(ph.mesh, mg.Settings(K=8, L=16))
    nodes = mrml.model_to_scene(scene, model, "Phantom valve")
    classes = {role: n.GetClassName() for role, n in nodes.items()}
    assert classes["medial"] == "vtkMRMLModelNode" and classes["annulus"] == "vtkMRMLMarkupsClosedCurveNode"
    assert classes["measurements"] == "vtkMRMLTableNode" and classes["spectrum_chart"] == "vtkMRMLPlotChartNode"
    medial = nodes["medial"]
    t = slicer.util.arrayFromModelPointData(medial, "thickness")
    assert np.allclose(t, model.surfaces()["medial"].point_data["thickness"])
    assert medial.GetDisplayNode().GetActiveScalarName() == "thickness"
    assert medial.GetDisplayNode().GetColorNodeID() == "vtkMRMLColorTableNodeFileViridis.txt"
    curve = slicer.util.arrayFromMarkupsControlPoints(nodes["annulus"])
    assert np.allclose(curve * [-1, -1, 1], model.partition.annulus)
    marks = nodes["landmarks"]
    assert marks.GetClassName() == "vtkMRMLMarkupsFiducialNode" and marks.GetNumberOfControlPoints() == 4
    for i in range(4):
        label = marks.GetNthControlPointLabel(i)
        ras = np.array(marks.GetNthControlPointPositionWorld(i))
        assert np.allclose(ras * [-1, -1, 1], model.partition.frame.landmarks[label])
    table = nodes["measurements"].GetTable()
    meas = model.measurements()
    got = {table.GetValue(i, 0).ToString(): table.GetValue(i, 1).ToDouble() for i in range(table.GetNumberOfRows())}
    assert got.keys() == meas.keys() and all(np.isclose(got[k], meas[k]) for k in meas)
    assert table.GetValue(0, 2).ToString() == model.units(next(iter(meas)))
    sh = slicer.vtkMRMLSubjectHierarchyNode.GetSubjectHierarchyNode(scene)
    folder = sh.GetItemChildWithName(sh.GetSceneItemID(), "Phantom valve")
    assert all(sh.GetItemParent(sh.GetItemByDataNode(n)) == folder for n in nodes.values())
    # a second run updates the same nodes
    n_nodes = scene.GetNumberOfNodes()
    again = mrml.model_to_scene(scene, model, "Phantom valve", level=0.99)
    assert scene.GetNumberOfNodes() == n_nodes
    assert {r: n.GetID() for r, n in again.items()} == {r: n.GetID() for r, n in nodes.items()}


def test_leaflets_given_apart_show_the_joined_annulus(scene):
    from MitralGeomLib import mrml

    parts = {name: mg.make_phantom(n_omega=120, n_s=20, leaflet=name).mesh for name in ("anterior", "posterior")}
    model = mg.analyze(parts, mg.Settings(K=6, L=12))
    nodes = mrml.model_to_scene(scene, model, "Two leaflets")
    assert nodes["annulus"].GetClassName() == "vtkMRMLMarkupsClosedCurveNode"
    ring = slicer.util.arrayFromMarkupsControlPoints(nodes["annulus"]) * [-1, -1, 1]
    assert np.allclose(ring, model.annulus_ring()[0])
    marks = nodes["landmarks"]
    got = {marks.GetNthControlPointLabel(i): np.array(marks.GetNthControlPointPositionWorld(i)) * [-1, -1, 1]
           for i in range(marks.GetNumberOfControlPoints())}
    assert got.keys() == {"A", "P", "AL", "PM"}
    assert all(np.allclose(got[k], v) for k, v in model.landmarks().items())


def test_model_kept_in_scene_survives_save_and_reload(scene, tmp_path):
    from MitralGeomLib import mrml

    ph = mg.make_phantom(n_omega=100, n_s=16)
    model = mg.analyze(ph.mesh, mg.Settings(K=6, L=12))
    mrml.model_to_scene(scene, model, "Valve A")
    mrml.store_model(scene, model, "Valve A")
    scene.SetRootDirectory(str(tmp_path))
    scene.SetURL(str(tmp_path / "valve.mrml"))
    assert scene.Commit()
    reloaded = slicer.vtkMRMLScene()
    app = slicer.vtkSlicerApplicationLogic()
    app.SetMRMLScene(reloaded)
    shl = slicer.vtkSlicerSubjectHierarchyModuleLogic()
    shl.SetMRMLScene(reloaded)
    reloaded.SetURL(str(tmp_path / "valve.mrml"))
    assert reloaded.Connect()
    back = mrml.model_from_scene(reloaded, "Valve A")
    assert np.array_equal(back.atrial.coefficients, model.atrial.coefficients)
    assert back.measurements() == model.measurements()
    with pytest.raises(mg.InputError, match="no folder"):
        mrml.model_from_scene(reloaded, "Valve B")


def test_labelmap_to_named_segments(scene):
    import SimpleITK as sitk

    from MitralGeomLib import mrml

    lm = sitk.ReadImage(str(mg.sample_data_path("mvtool_3dtee/008_00_gt.nii.gz")))
    node = scene.AddNewNodeByClass("vtkMRMLLabelMapVolumeNode", "mvtool")
    arr = sitk.GetArrayFromImage(lm).astype(np.int16)
    slicer.util.updateVolumeFromArray(node, arr)
    node.SetSpacing(lm.GetSpacing())
    seg = mrml.labelmap_to_segmentation(scene, node, {1: "annulus", 2: "anterior leaflet", 3: "posterior leaflet"})
    s = seg.GetSegmentation()
    assert sorted(s.GetNthSegment(i).GetName() for i in range(s.GetNumberOfSegments())) == \
        ["annulus", "anterior leaflet", "posterior leaflet"]
    mesh = mrml.mesh_from_segment(seg, mrml.segment_id_by_name(seg, "posterior leaflet"))
    assert mesh.n_faces > 1000
    assert abs(mesh.signed_volume()) > 0.5 * (arr == 3).sum() * 0.125


def test_population_from_scene_folders(scene):
    from MitralGeomLib import mrml
    from MitralGeomLib.population import analyze_population

    for i, thick in enumerate((0.9, 1.3)):
        ph = mg.make_phantom(n_omega=100, n_s=16, transform="random", seed=i,
                             shape=mg.PhantomShape(thickness_mean=thick))
        model = mg.analyze(ph.mesh, mg.Settings(K=6, L=12))
        mrml.model_to_scene(scene, model, f"Valve {i}")
        mrml.store_model(scene, model, f"Valve {i}")
    models = {n: mrml.model_from_scene(scene, n) for n in ("Valve 0", "Valve 1")}
    pop = analyze_population(models)
    nodes = mrml.model_to_scene(scene, pop.mean, "Population mean")
    t = slicer.util.arrayFromModelPointData(nodes["medial"], "thickness")
    both = [m.measurements()["Mean thickness"] for m in models.values()]
    assert abs(np.median(t) - np.mean(both)) < 0.1
    along = mrml.model_to_scene(scene, pop.model_along_mode(0, 2.0), "Population mode")
    assert along["medial"].GetPolyData().GetNumberOfPoints() == nodes["medial"].GetPolyData().GetNumberOfPoints()


def _labelmap_node(scene, image, name):
    """A label-map volume node holding a SimpleITK label image (LPS) with its geometry (RAS)."""
    import SimpleITK as sitk
    import vtk

    node = scene.AddNewNodeByClass("vtkMRMLLabelMapVolumeNode", name)
    slicer.util.updateVolumeFromArray(node, sitk.GetArrayFromImage(image).astype(np.int16))
    m = vtk.vtkMatrix4x4()
    direction = np.array(image.GetDirection()).reshape(3, 3) * np.array(image.GetSpacing())
    ijk_to_ras = np.eye(4)
    ijk_to_ras[:3, :3] = direction * np.array([[-1.0], [-1.0], [1.0]])
    ijk_to_ras[:3, 3] = np.array(image.GetOrigin()) * [-1.0, -1.0, 1.0]
    for i in range(4):
        for j in range(4):
            m.SetElement(i, j, ijk_to_ras[i, j])
    node.SetIJKToRASMatrix(m)
    return node


def test_labelmap_segment_gives_the_library_surface_whatever_the_conversion_settings(scene):
    """A labelmap segment's surface is the library's surface of the same label map, point for
    point, not Slicer's smoothed closed surface."""
    import SimpleITK as sitk

    from MitralGeomLib import imaging, mrml

    lm = imaging.read_image(mg.sample_data_path("mvtool_3dtee/008_00_gt.nii.gz"))
    node = _labelmap_node(scene, lm, "mvtool")
    seg = mrml.labelmap_to_segmentation(scene, node, {2: "anterior leaflet", 3: "posterior leaflet"})
    seg.GetSegmentation().SetConversionParameter("Smoothing factor", "0.9")
    assert mrml.segment_source_representation(seg) == "labelmap"
    seg_id = mrml.segment_id_by_name(seg, "posterior leaflet")
    mask = mrml.segment_mask_image(seg, seg_id)
    # on the label map's own grid (the segment's voxels are kept cropped by Slicer)
    assert mask.GetSize() == lm.GetSize() and np.allclose(mask.GetOrigin(), lm.GetOrigin())
    assert np.allclose(mask.GetDirection(), lm.GetDirection()) and np.allclose(mask.GetSpacing(), lm.GetSpacing())
    assert np.array_equal(sitk.GetArrayFromImage(mask) == 1, sitk.GetArrayFromImage(lm) == 3)
    ours = mrml.mesh_from_segment(seg, seg_id)
    theirs = imaging.label_surfaces(lm, {"posterior": 3})["posterior"]
    assert np.array_equal(ours.faces, theirs.faces) and np.allclose(ours.points, theirs.points, atol=1e-9)
    # forced through Slicer's closed surface instead: a different (smoothed) surface
    smoothed = mrml.mesh_from_segment(seg, seg_id, representation="closed surface")
    assert smoothed.n_points != theirs.n_points
    with pytest.raises(mg.InputError, match="representation"):
        mrml.mesh_from_segment(seg, seg_id, representation="voxels")


def test_empty_labelmap_segment_says_so(scene):
    from MitralGeomLib import mrml

    seg = scene.AddNewNodeByClass("vtkMRMLSegmentationNode", "empty")
    seg_id = seg.GetSegmentation().AddEmptySegment("", "leaflets")
    with pytest.raises(mg.InputError, match="empty"):
        mrml.mesh_from_segment(seg, seg_id)


def test_fibre_field_shown_as_glyphs_and_read_from_a_model_node(scene):
    import copy

    from MitralGeomLib import mrml
    from MitralGeomLib.fibres import add_fibre_field
    from MitralGeomLib.phantom_fibres import phantom_fibres

    ph = mg.make_phantom(n_omega=96, n_s=16)
    model = mg.analyze(ph.mesh, mg.Settings(K=8, L=16))
    fib, truths = phantom_fibres(ph, dispersed=False, with_splay=True)
    # the fibre map as a lab's model node: the phantom surface (RAS) with a vector array
    region = ph.truth.vertex_region
    mesh = mg.Mesh(ph.mesh.points, ph.mesh.faces)
    vec = np.tile([1.0, 0.0, 0.0], (mesh.n_points, 1))
    vec[region <= 1] = fib.directions
    mesh.point_data["fibres"] = vec
    node = mrml.update_model_node(scene.AddNewNodeByClass("vtkMRMLModelNode", "fibre map"), mesh)
    ras = slicer.util.arrayFromModelPointData(node, "fibres") if hasattr(slicer, "util") else None
    back = mrml.fibres_from_model_node(node)
    assert np.allclose(back.points, mesh.points) and np.allclose(back.directions, vec, atol=1e-6)
    if ras is not None:
        assert np.allclose(ras, vec * [-1, -1, 1], atol=1e-6)
    m = copy.deepcopy(model)
    add_fibre_field(m, mg.FibreInput(back.points[region <= 1], back.directions[region <= 1], fib.splay_deg))
    nodes = mrml.model_to_scene(scene, m, "Fibre valve")
    glyph = nodes["fibres"].GetPolyData()
    n_lines = glyph.GetNumberOfLines()
    assert n_lines > 500 and glyph.GetNumberOfPoints() == 2 * n_lines and glyph.GetNumberOfPolys() == 0
    assert nodes["fibres"].GetDisplayNode().GetActiveScalarName() == "fibre_splay_deg"
    # each segment (RAS) along the truth fibre at its centre (LPS)
    from vtk.util import numpy_support

    p = numpy_support.vtk_to_numpy(glyph.GetPoints().GetData()) * [-1, -1, 1]
    d = p[n_lines:] - p[:n_lines]
    truth_d, _ = truths["valve"].at_points(0.5 * (p[n_lines:] + p[:n_lines]))
    cos = np.abs(np.einsum("ij,ij->i", d, truth_d)) / np.linalg.norm(d, axis=1)
    assert np.median(np.degrees(np.arccos(np.clip(cos, 0, 1)))) < 2.0
    # updated in place at another level
    again = mrml.model_to_scene(scene, m, "Fibre valve", level=0.99)
    assert again["fibres"] is nodes["fibres"]


def test_coaptation_lines_shown_and_emptied_when_gone(scene):
    """Two leaflets that touch: the coaptation's base and margin lines as model nodes of
    polylines (LPS -> RAS), run by run as the table's lines; a model of leaflets that stand
    apart, written into the same folder, empties them rather than leaving the old lines."""
    from MitralGeomLib import mrml
    from MitralGeomLib.phantom_closed import closed_phantom_family, make_closed_phantom
    from MitralGeomLib.valve_measures import valve_coaptation

    family = dict(closed_phantom_family())
    model = mg.analyze(make_closed_phantom(family["default"]).leaflets, CHART)
    nodes = mrml.model_to_scene(scene, model, "Closed valve")
    lines = valve_coaptation(model)[1][("anterior", "posterior")]
    for role, runs, colour in (("coaptation_base", lines.base_runs, (1.0, 0.0, 0.0)),
                               ("coaptation_margin", lines.margin_runs, (0.0, 0.3, 1.0))):
        poly = nodes[role].GetPolyData()
        got = slicer.util.arrayFromModelPoints(nodes[role]) * [-1, -1, 1]
        assert np.allclose(got, np.vstack(runs))
        assert poly.GetNumberOfLines() == sum(len(r) - 1 for r in runs)
        assert np.allclose(nodes[role].GetDisplayNode().GetColor(), colour)
    assert nodes["coaptation_base"].GetName() == "coaptation base line"
    apart = mg.analyze(make_closed_phantom(family["partly_open"]).leaflets, CHART)
    again = mrml.model_to_scene(scene, apart, "Closed valve")
    assert "coaptation_base" not in again and "coaptation_margin" not in again
    for role in ("coaptation_base", "coaptation_margin"):
        assert nodes[role].GetPolyData().GetNumberOfPoints() == 0
