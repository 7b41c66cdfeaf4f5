"""Bridge between MRML nodes (3D Slicer's scene) and the library's objects. Qt-free.

Slicer is imported inside the functions, so the library imports without it. Every function
takes the scene as an argument. MRML holds coordinates in RAS; the library in LPS: points
are converted on the way in (RAS -> LPS) and out (LPS -> RAS).

A segment comes in through its segmentation's source representation: voxels (binary labelmap)
give the surface the library makes from a label map (`imaging.label_surfaces`), so that the
same label map gives the same numbers in Slicer and through the library; a closed-surface
source gives that surface.

Results of one analysed valve go into one subject-hierarchy folder: model nodes (the
superquadric band, atrial, ventricular and medial surfaces with their point scalars),
closed-curve markups for the annulus and the free edge, a point list of the annulus
landmarks (A, P, AL, PM), a Metric/Value/Unit measurement table, a superquadric parameter
table, a power-spectrum plot, line glyphs of a fibre field when the model has one
(`fibres_to_scene`), and for two leaflets that touch the coaptation's base and margin lines
(model nodes of line cells, one polyline per run: the lines break where the contact does).
Running again with the same folder name updates those nodes in place (and empties the
coaptation lines when the new model has none).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .mesh import Mesh, from_vtk, to_vtk
from .superquadric import is_full_range

_LPS_RAS = np.array([-1.0, -1.0, 1.0])

#: Node names inside a result folder, by role.
ROLES = {
    "superquadric": "superquadric", "atrial": "atrial surface", "ventricular": "ventricular surface",
    "medial": "medial surface", "annulus": "annulus", "free_edge": "free edge",
    "measurements": "measurements", "parameters": "superquadric parameters",
    "spectrum_table": "power spectrum table", "spectrum_chart": "power spectrum",
    "landmarks": "annulus landmarks", "fibres": "fibre directions",
    "coaptation_base": "coaptation base line", "coaptation_margin": "coaptation margin line",
}


def _ras_to_lps(points: np.ndarray) -> np.ndarray:
    return np.asarray(points, float) * _LPS_RAS


# ------------------------------------------------------------------ into the library
def mesh_from_model_node(model_node, directions=("Normals",)) -> Mesh:
    """`Mesh` (LPS) of a model node's polydata (RAS), point and cell arrays kept.

    ``directions``: the names of the 3-vector point arrays that are directions, converted to
    LPS with the points (None: every 3-vector array); other arrays (colours, strains, ...)
    are kept as they are.
    """
    if model_node is None or model_node.GetPolyData() is None:
        raise InputError("the model node has no surface; choose a model that shows in the 3-D view.")
    mesh = from_vtk(model_node.GetPolyData())
    mesh.points = _ras_to_lps(mesh.points)
    for k, v in mesh.point_data.items():
        if np.ndim(v) == 2 and np.shape(v)[1] == 3 and (directions is None or k in directions):
            mesh.point_data[k] = _ras_to_lps(v)
    return mesh


def fibres_from_model_node(model_node, array: str | None = None, splay_array: str | None = None):
    """`fibres.FibreInput` (LPS) of a model node holding a fibre map: its vector point-data
    array ``array`` (the only 3-vector one when None) and optionally a splay array (deg)."""
    from .fibres import fibres_from_mesh

    # a fibre map's vector arrays are directions
    return fibres_from_mesh(mesh_from_model_node(model_node, directions=None), array, splay_array,
                            source=f"model {model_node.GetName()!r}")


def _check_segment(segmentation_node, segment_id: str):
    segmentation = segmentation_node.GetSegmentation() if segmentation_node is not None else None
    if segmentation is None:
        raise InputError("no segmentation node given.")
    ids = [segmentation.GetNthSegmentID(i) for i in range(segmentation.GetNumberOfSegments())]
    # An empty or unknown id makes Slicer's converters misbehave: check it first.
    if not segment_id or segment_id not in ids:
        raise InputError(f"segment {segment_id!r} is not in {segmentation_node.GetName()!r}; its segments are {ids}.")
    return segmentation


def segment_mask_image(segmentation_node, segment_id: str):
    """One segment's voxels as a SimpleITK uint8 image (1 inside), in physical LPS mm.

    The voxels are the segment's binary labelmap as the segmentation holds it: its source
    representation when that is a labelmap (painted, thresholded, imported from a label map),
    else Slicer's conversion of the source.
    """
    import SimpleITK as sitk
    import slicer
    from vtkmodules.util import numpy_support

    segmentation = _check_segment(segmentation_node, segment_id)
    labelmap_name = slicer.vtkSegmentationConverter.GetBinaryLabelmapRepresentationName()
    if not segmentation.ContainsRepresentation(labelmap_name):
        segmentation_node.CreateBinaryLabelmapRepresentation()
    image = slicer.vtkOrientedImageData()
    if not segmentation_node.GetBinaryLabelmapRepresentation(segment_id, image):
        raise InputError(f"segment {segment_id!r} of {segmentation_node.GetName()!r} has no voxels (binary labelmap).")
    dims = image.GetDimensions()
    scalars = image.GetPointData().GetScalars()
    if min(dims) <= 0 or scalars is None:
        raise InputError(f"segment {segment_id!r} is empty; paint or threshold it first.")
    arr = numpy_support.vtk_to_numpy(scalars).reshape(dims[2], dims[1], dims[0]) != 0
    if not arr.any():
        raise InputError(f"segment {segment_id!r} is empty; paint or threshold it first.")
    ijk_to_ras = _image_to_world(image)
    extent = list(image.GetExtent())
    # Slicer keeps a segment's voxels cropped to where it is nonzero; on the segmentation's
    # reference grid (e.g. the label map it was imported from) when that is the same lattice,
    # so that the surface is made on the very grid the library would use.
    reference = slicer.vtkOrientedImageData()
    geometry = segmentation.GetConversionParameter(
        slicer.vtkSegmentationConverter.GetReferenceImageGeometryParameterName())
    if geometry and slicer.vtkSegmentationConverter.DeserializeImageGeometry(geometry, reference, False) \
            and np.allclose(_image_to_world(reference), ijk_to_ras, atol=1e-6):
        ref_extent = reference.GetExtent()
        full = [min(extent[0], ref_extent[0]), max(extent[1], ref_extent[1]), min(extent[2], ref_extent[2]),
                max(extent[3], ref_extent[3]), min(extent[4], ref_extent[4]), max(extent[5], ref_extent[5])]
        padded = np.zeros((full[5] - full[4] + 1, full[3] - full[2] + 1, full[1] - full[0] + 1), bool)
        k, j, i = extent[4] - full[4], extent[2] - full[2], extent[0] - full[0]
        padded[k:k + arr.shape[0], j:j + arr.shape[1], i:i + arr.shape[2]] = arr
        arr, extent = padded, full
    spacing = np.linalg.norm(ijk_to_ras[:3, :3], axis=0)
    first = np.array(extent[::2], float)  # the extent need not start at 0
    origin_ras = ijk_to_ras[:3, :3] @ first + ijk_to_ras[:3, 3]
    direction_lps = (ijk_to_ras[:3, :3] / spacing) * _LPS_RAS[:, None]
    out = sitk.GetImageFromArray(arr.astype(np.uint8))
    out.SetSpacing(tuple(float(v) for v in spacing))
    out.SetOrigin(tuple(float(v) for v in origin_ras * _LPS_RAS))
    out.SetDirection(tuple(float(v) for v in direction_lps.ravel()))
    return out


def _image_to_world(image) -> np.ndarray:
    import vtk

    m = vtk.vtkMatrix4x4()
    image.GetImageToWorldMatrix(m)
    return np.array([[m.GetElement(i, j) for j in range(4)] for i in range(4)])


def segment_source_representation(segmentation_node) -> str:
    """"labelmap" or "closed surface": what the segmentation's segments are made of."""
    import slicer

    name = segmentation_node.GetSegmentation().GetSourceRepresentationName()
    return "closed surface" if name == slicer.vtkSegmentationConverter.GetClosedSurfaceRepresentationName() else "labelmap"


def mesh_from_segment(segmentation_node, segment_id: str, representation: str | None = None) -> Mesh:
    """`Mesh` (LPS) of one segment, from the segmentation's source representation.

    * Binary labelmap source (painted, thresholded, imported label maps): the surface of the
      segment's voxels computed exactly as `imaging.label_surfaces` computes it from a label
      map (flying edges, the same smoothing, largest piece), so a label map gives the same
      numbers through Slicer as through the library, whatever the segmentation's
      closed-surface conversion settings (its smoothing factor is not used).
    * Closed-surface source (a surface imported into the segmentation): that surface.

    ``representation`` ("labelmap" or "closed surface") overrides the choice.
    """
    import vtk

    _check_segment(segmentation_node, segment_id)
    representation = representation or segment_source_representation(segmentation_node)
    if representation == "labelmap":
        from .imaging import label_surfaces

        return label_surfaces(segment_mask_image(segmentation_node, segment_id), {"segment": 1})["segment"]
    if representation != "closed surface":
        raise InputError(f"representation must be 'labelmap' or 'closed surface', not {representation!r}.")
    segmentation_node.CreateClosedSurfaceRepresentation()
    poly = vtk.vtkPolyData()
    segmentation_node.GetClosedSurfaceRepresentation(segment_id, poly)
    if poly.GetNumberOfPoints() == 0:
        raise InputError(f"segment {segment_id!r} is empty; paint or threshold it first.")
    mesh = from_vtk(poly)
    mesh.points = _ras_to_lps(mesh.points)
    return mesh


def segment_id_by_name(segmentation_node, name: str) -> str:
    """The ID of the segment called ``name`` in a segmentation node (InputError if none)."""
    segmentation = segmentation_node.GetSegmentation()
    seg_id = segmentation.GetSegmentIdBySegmentName(name)
    if not seg_id:
        names = [segmentation.GetNthSegment(i).GetName() for i in range(segmentation.GetNumberOfSegments())]
        raise InputError(f"no segment named {name!r} in {segmentation_node.GetName()!r}; its segments are {names}.")
    return seg_id


# ------------------------------------------------------------------ out of the library
def _folder(scene, name: str, create: bool = True):
    """(subject hierarchy, the top-level folder ``name``); made when missing unless not
    ``create`` (then the folder id is 0)."""
    import slicer

    sh = slicer.vtkMRMLSubjectHierarchyNode.GetSubjectHierarchyNode(scene)
    folder = sh.GetItemChildWithName(sh.GetSceneItemID(), name)
    if not folder and create:
        folder = sh.CreateFolderItem(sh.GetSceneItemID(), name)
    return sh, folder


def _children(sh, folder) -> list:
    import vtk

    ids = vtk.vtkIdList()
    sh.GetItemChildren(folder, ids)
    return [ids.GetId(i) for i in range(ids.GetNumberOfIds())]


def _find_child_node(sh, folder, class_name: str, name: str):
    for item in _children(sh, folder):
        node = sh.GetItemDataNode(item)
        if node is not None and node.IsA(class_name) and node.GetName() == name:
            return node
    return None


def _child_node_by_name(scene, sh, folder, class_name: str, name: str):
    node = _find_child_node(sh, folder, class_name, name)
    if node is not None:
        return node
    node = scene.AddNewNodeByClass(class_name, name)
    item = sh.GetItemByDataNode(node)
    if item:
        sh.SetItemParent(item, folder)
    else:  # without the Qt subject-hierarchy plugins nothing has made its item yet
        sh.CreateItem(folder, node)
    return node


def update_model_node(node, mesh: Mesh, scalar: str | None = None, color_node_id: str | None = None,
                      scalar_range=None):
    """Put a mesh (LPS) into a model node (RAS), with an active scalar and its colours
    (3-vector point arrays are directions: converted too)."""
    ras = mesh.copy()
    ras.points = ras.points * _LPS_RAS
    for k, v in ras.point_data.items():
        if np.ndim(v) == 2 and np.shape(v)[1] == 3:
            ras.point_data[k] = np.asarray(v, float) * _LPS_RAS
    node.SetAndObservePolyData(to_vtk(ras))
    if node.GetDisplayNode() is None:
        node.CreateDefaultDisplayNodes()
    display = node.GetDisplayNode()
    if scalar and scalar in mesh.point_data:
        display.SetActiveScalarName(scalar)
        display.SetScalarVisibility(True)
        if color_node_id:
            display.SetAndObserveColorNodeID(color_node_id)
        lo, hi = scalar_range if scalar_range is not None else (float(np.min(mesh.point_data[scalar])),
                                                                 float(np.max(mesh.point_data[scalar])))
        display.SetScalarRangeFlag(display.UseManualScalarRange)
        display.SetScalarRange(lo, hi)
    return node


def update_curve_node(node, curve_lps: np.ndarray):
    """Set a markups curve node's control points to an (n, 3) LPS curve (mm), as RAS."""
    import vtk

    pts = vtk.vtkPoints()
    for p in np.asarray(curve_lps, float) * _LPS_RAS:
        pts.InsertNextPoint(*p)
    node.SetControlPointPositionsWorld(pts)
    return node


def update_point_list_node(node, points_lps: dict):
    """Replace a point list's control points by labelled points {label: (3,) LPS mm}."""
    node.RemoveAllControlPoints()
    for label, p in points_lps.items():
        r, a, s = np.asarray(p, float) * _LPS_RAS
        node.AddControlPointWorld(r, a, s, label)
    return node


def update_table_node(node, columns: dict):
    """Fill a table node: {column name: list of str or float}."""
    import vtk

    table = node.GetTable()
    table.Initialize()
    for name, values in columns.items():
        if values and isinstance(values[0], str):
            arr = vtk.vtkStringArray()
            for v in values:
                arr.InsertNextValue(v)
        else:
            arr = vtk.vtkDoubleArray()
            for v in values:
                arr.InsertNextValue(float(v))
        arr.SetName(name)
        table.AddColumn(arr)
    node.Modified()
    return node


def _eta_band(model) -> tuple[float, float]:
    """The eta range of the leaflets on the superquadric (to draw it): from the rims' series
    over the superquadric, or from the rims projected on it for leaflets over charts."""
    lo, hi = [], []
    w = np.linspace(-np.pi, np.pi, 90)
    for leaf in model.leaflets.values():
        if hasattr(leaf, "free_edge") and callable(leaf.free_edge):
            lo.append(float(leaf.free_edge(w).min()))
            hi.append(float(leaf.annulus(w).max()))
        else:
            eta = model.superquadric.project(np.vstack([leaf.annulus_curve, leaf.free_edge_curve])).eta
            lo.append(float(eta.min()))
            hi.append(float(eta.max()))
    return min(lo), max(hi)


def model_to_scene(scene, model, folder_name: str = "Mitral valve", level=None) -> dict:
    """Write a `ValveModel` into one subject-hierarchy folder; returns {role: node}.

    Running again with the same folder name updates the same nodes in place.
    """
    sh, folder = _folder(scene, folder_name)
    nodes = {}
    surfaces = model.surfaces(level)
    sq = model.superquadric
    lo, hi = _eta_band(model)
    band = sq.surface((lo - 0.05, hi + 0.05), n_eta=24, n_omega=96)
    nodes["superquadric"] = update_model_node(_child_node_by_name(scene, sh, folder, "vtkMRMLModelNode", ROLES["superquadric"]), band)
    for role in ("atrial", "ventricular"):
        nodes[role] = update_model_node(_child_node_by_name(scene, sh, folder, "vtkMRMLModelNode", ROLES[role]),
                                        surfaces[role], "deviation", "vtkMRMLColorTableNodeFileColdToHotRainbow.txt")
    t = surfaces["medial"].point_data["thickness"]
    nodes["medial"] = update_model_node(_child_node_by_name(scene, sh, folder, "vtkMRMLModelNode", ROLES["medial"]),
                                        surfaces["medial"], "thickness", "vtkMRMLColorTableNodeFileViridis.txt",
                                        (float(np.floor(10 * t.min()) / 10), float(np.ceil(10 * t.max()) / 10)))
    leaf = model.leaflets[next(iter(model.leaflets))]
    ring = model.annulus_ring()
    closed = is_full_range(getattr(leaf, "omega_range", (0.0, 0.0)))
    # the whole annulus when there is one (leaflets given apart: their annulus parts joined)
    for role, curve, is_closed in (("annulus", ring[0] if ring is not None else leaf.annulus_curve, ring is not None),
                                   ("free_edge", leaf.free_edge_curve, closed)):
        cls = "vtkMRMLMarkupsClosedCurveNode" if is_closed else "vtkMRMLMarkupsCurveNode"
        nodes[role] = update_curve_node(_child_node_by_name(scene, sh, folder, cls, ROLES[role]), curve)
    landmarks = model.landmarks()
    if landmarks:
        nodes["landmarks"] = update_point_list_node(
            _child_node_by_name(scene, sh, folder, "vtkMRMLMarkupsFiducialNode", ROLES["landmarks"]), landmarks)
    meas = model.measurements()
    rows = [(k, v, model.units(k)) for k, v in meas.items()]
    # the self-check of leaflets modelled over charts, beside the numbers it vouches for
    rows += [(f"Self-check {name}: {key}", float(value), "mm" if key.endswith("_mm") else "")
             for name, q in model.quality.items() for key, value in q.items()]
    nodes["measurements"] = update_table_node(
        _child_node_by_name(scene, sh, folder, "vtkMRMLTableNode", ROLES["measurements"]),
        {"Metric": [r[0] for r in rows], "Value": [r[1] for r in rows], "Unit": [r[2] for r in rows]})
    nodes.update(_coaptation_to_scene(scene, sh, folder, model))
    params = sq.parameters()
    keys = ["a1", "a2", "a3", "e1", "e2", "theta", "x0", "y0", "z0"]
    nodes["parameters"] = update_table_node(
        _child_node_by_name(scene, sh, folder, "vtkMRMLTableNode", ROLES["parameters"]),
        {"Parameter": keys, "Value": [params[k] for k in keys],
         "Unit": ["mm", "mm", "mm", "", "", "rad", "mm", "mm", "mm"]})
    # power spectrum of the atrial field, by omega order (summed over the eta order); of the
    # log-thickness field's cosines, by order across, for a leaflet over its chart
    spectral = leaf.atrial if hasattr(leaf, "atrial") else leaf.log_thickness.cosine
    p = np.abs(spectral.coefficients) ** 2
    _, l = spectral.mode_numbers()
    per_l = p.sum(axis=0)
    db = 10 * np.log10(np.maximum(per_l / per_l.max(), 1e-12))
    table = update_table_node(_child_node_by_name(scene, sh, folder, "vtkMRMLTableNode", ROLES["spectrum_table"]),
                              {"omega order": [float(v) for v in l], "atrial power (dB)": list(db)})
    series = _child_node_by_name(scene, sh, folder, "vtkMRMLPlotSeriesNode", "atrial power")
    series.SetAndObserveTableNodeID(table.GetID())
    series.SetXColumnName("omega order")
    series.SetYColumnName("atrial power (dB)")
    chart = _child_node_by_name(scene, sh, folder, "vtkMRMLPlotChartNode", ROLES["spectrum_chart"])
    if not chart.HasPlotSeriesNodeID(series.GetID()):
        chart.AddAndObservePlotSeriesNodeID(series.GetID())
    nodes["spectrum_table"], nodes["spectrum_chart"] = table, chart
    from .export import model_attributes

    direction, _ = model_attributes(model)
    if direction is not None:
        nodes["fibres"] = fibres_to_scene(scene, model, folder_name, direction, level, surfaces)
    return nodes


def _coaptation_to_scene(scene, sh, folder, model) -> dict:
    """The coaptation's base and margin lines (`valve_measures.valve_coaptation`) as model
    nodes of polylines, red and blue; an earlier run's nodes emptied where there are none."""
    from .valve_measures import valve_coaptation

    _, lines = valve_coaptation(model)
    out = {}
    for role, field, colour in (("coaptation_base", "base_runs", (1.0, 0.0, 0.0)),
                                ("coaptation_margin", "margin_runs", (0.0, 0.3, 1.0))):
        runs = [run for got in lines.values() for run in getattr(got, field)]
        if runs:
            node = _child_node_by_name(scene, sh, folder, "vtkMRMLModelNode", ROLES[role])
            out[role] = update_glyph_node(node, polyline_glyphs(runs), colour=colour)
        else:
            node = _find_child_node(sh, folder, "vtkMRMLModelNode", ROLES[role])
            if node is not None:
                update_glyph_node(node, polyline_glyphs([]), colour=colour)
    return out


def polyline_glyphs(runs: list) -> LineGlyphs:
    """Polylines ((K, 3) LPS each) as line segments: each run's consecutive points joined,
    none across runs."""
    runs = [np.asarray(r, float).reshape(-1, 3) for r in runs]
    starts = np.cumsum([0] + [len(r) for r in runs])
    segments = [np.stack([np.arange(a, b - 1), np.arange(a + 1, b)], 1) for a, b in zip(starts[:-1], starts[1:],
                                                                                         strict=True) if b - a > 1]
    return LineGlyphs(np.vstack(runs) if runs else np.zeros((0, 3)),
                      np.vstack(segments) if segments else np.zeros((0, 2), int), {})


@dataclass
class LineGlyphs:
    """Line segments (LPS, mm): points (N, 3), lines (K, 2) point indices, point_data."""

    points: np.ndarray
    lines: np.ndarray
    point_data: dict


def fibre_glyphs(medial: Mesh, name: str = "fibre", length_mm: float | None = None,
                 max_glyphs: int = 4000) -> LineGlyphs:
    """Line glyphs of a direction field on a medial mesh (LPS): one segment centred on each of
    up to ``max_glyphs`` nodes along its direction (a fibre has no arrow head: it is a line),
    ``length_mm`` long (default: 1.5 glyph spacings); point data ``name_splay_deg`` when the
    field has it."""
    if name not in medial.point_data:
        raise InputError(f"the medial surface carries no direction {name!r}; load a fibre field first.")
    step = max(1, int(np.ceil(medial.n_points / max_glyphs)))
    idx = np.arange(0, medial.n_points, step)
    p, d = medial.points[idx], np.asarray(medial.point_data[name], float)[idx]
    if length_mm is None:
        spacing = np.sqrt(medial.area() / max(len(idx), 1))
        length_mm = 1.5 * spacing
    pts = np.vstack([p - 0.5 * length_mm * d, p + 0.5 * length_mm * d])
    splay = f"{name}_splay_deg"
    data = {splay: np.tile(np.asarray(medial.point_data[splay], float)[idx], 2)} if splay in medial.point_data else {}
    return LineGlyphs(pts, np.stack([np.arange(len(idx)), np.arange(len(idx)) + len(idx)], 1), data)


def update_glyph_node(node, glyphs: LineGlyphs, scalar: str | None = None, colour=(1.0, 1.0, 1.0)):
    """Put line glyphs (`fibre_glyphs`, LPS) into a model node (RAS) as line cells, coloured
    by point data ``scalar`` when given, else ``colour`` (RGB in 0-1)."""
    import vtk
    from vtk.util import numpy_support

    points = vtk.vtkPoints()
    points.SetData(numpy_support.numpy_to_vtk(np.ascontiguousarray(glyphs.points * _LPS_RAS), deep=True))
    lines = vtk.vtkCellArray()
    for a, b in glyphs.lines:
        lines.InsertNextCell(2)
        lines.InsertCellPoint(int(a))
        lines.InsertCellPoint(int(b))
    poly = vtk.vtkPolyData()
    poly.SetPoints(points)
    poly.SetLines(lines)
    for k, v in glyphs.point_data.items():
        arr = numpy_support.numpy_to_vtk(np.ascontiguousarray(v, float), deep=True)
        arr.SetName(k)
        poly.GetPointData().AddArray(arr)
    node.SetAndObservePolyData(poly)
    if node.GetDisplayNode() is None:
        node.CreateDefaultDisplayNodes()
    display = node.GetDisplayNode()
    display.SetLineWidth(2.0)
    if scalar and scalar in glyphs.point_data:
        display.SetActiveScalarName(scalar)
        display.SetScalarVisibility(True)
        display.SetAndObserveColorNodeID("vtkMRMLColorTableNodeFileColdToHotRainbow.txt")
    else:
        display.SetColor(*colour)
    return node


def fibres_to_scene(scene, model, folder_name: str = "Mitral valve", name: str = "fibre", level=None,
                    surfaces: dict | None = None):
    """Show a model's direction field as line glyphs on its medial surface, in the result
    folder (node "fibre directions", coloured by the splay when modelled); returns the node.
    ``surfaces``: the model's surfaces at that level, when already evaluated."""
    sh, folder = _folder(scene, folder_name)
    glyphs = fibre_glyphs((surfaces or model.surfaces(level))["medial"], name)
    node = _child_node_by_name(scene, sh, folder, "vtkMRMLModelNode", ROLES["fibres"])
    return update_glyph_node(node, glyphs, f"{name}_splay_deg")


# ------------------------------------------------------------------ the model itself
_MODEL_TEXT_NODE = "valve model data"


def store_model(scene, model, folder_name: str = "Mitral valve"):
    """Keep the whole model (its model.json and fields, base64) in a text node of the folder,
    so that a saved and reloaded scene still holds it (see `model_from_scene`)."""
    import base64
    import json
    import tempfile
    from pathlib import Path

    sh, folder = _folder(scene, folder_name)
    with tempfile.TemporaryDirectory() as tmp:
        target = Path(tmp) / "model"
        model.save(target)
        doc = {"model.json": (target / "model.json").read_text(encoding="utf-8"),
               "fields.npz": base64.b64encode((target / "fields.npz").read_bytes()).decode("ascii")}
    node = _child_node_by_name(scene, sh, folder, "vtkMRMLTextNode", _MODEL_TEXT_NODE)
    node.SetText(json.dumps(doc))
    return node


def model_from_scene(scene, folder_name: str = "Mitral valve"):
    """The `ValveModel` stored in a result folder by `store_model`."""
    import base64
    import json
    import tempfile
    from pathlib import Path

    from .model import ValveModel

    sh, folder = _folder(scene, folder_name, create=False)
    if not folder:
        raise InputError(f"no folder {folder_name!r} in the scene; analyse a valve first.")
    node = _find_child_node(sh, folder, "vtkMRMLTextNode", _MODEL_TEXT_NODE)
    if node is None:
        raise InputError(f"folder {folder_name!r} holds no MitralGeom model data.")
    doc = json.loads(node.GetText())
    with tempfile.TemporaryDirectory() as tmp:
        target = Path(tmp)
        (target / "model.json").write_text(doc["model.json"], encoding="utf-8")
        (target / "fields.npz").write_bytes(base64.b64decode(doc["fields.npz"]))
        return ValveModel.load(target)


def labelmap_to_segmentation(scene, labelmap_node, names: dict | None = None, segmentation_node=None):
    """A segmentation with one named segment per label of a label-map volume node.

    ``names`` maps label values to segment names (default "label <value>").
    """
    import slicer

    if labelmap_node is None or labelmap_node.GetImageData() is None:
        raise InputError("the label-map volume has no image data.")
    seg = segmentation_node or scene.AddNewNodeByClass("vtkMRMLSegmentationNode", labelmap_node.GetName() + " segments")
    if not seg.GetSegmentation().GetConversionParameter(
            slicer.vtkSegmentationConverter.GetReferenceImageGeometryParameterName()):
        # the label map's grid is the segmentation's: its segments' surfaces are then made on it
        seg.SetReferenceImageGeometryParameterFromVolumeNode(labelmap_node)
    if not slicer.vtkSlicerSegmentationsModuleLogic.ImportLabelmapToSegmentationNode(labelmap_node, seg):
        raise InputError(f"could not import {labelmap_node.GetName()!r} as segments.")
    segmentation = seg.GetSegmentation()
    for i in range(segmentation.GetNumberOfSegments()):
        segment = segmentation.GetNthSegment(i)
        value = segment.GetLabelValue()
        if names and value in names:
            segment.SetName(names[value])
    return seg
