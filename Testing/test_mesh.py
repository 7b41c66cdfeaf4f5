import numpy as np
import pytest
from conftest import sphere_mesh

import MitralGeomLib as mg
from MitralGeomLib.mesh import from_vtk, orient_consistently, to_vtk


def small_mesh():
    ph = mg.make_phantom(n_omega=48, n_s=8, n_cap=4)
    m = ph.mesh.copy()
    m.point_data["eta"] = ph.truth.vertex_eta
    m.point_data["vec"] = np.stack([ph.truth.vertex_eta, ph.truth.vertex_omega, ph.truth.vertex_eta * 2], 1)
    m.cell_data["label"] = ph.labels.astype(np.int32)
    return m


@pytest.mark.parametrize("ext", [".vtk", ".vtp", ".stl", ".ply", ".obj"])
def test_round_trip_every_format(tmp_path, ext):
    m = small_mesh()
    path = mg.write_mesh(m, tmp_path / f"valve{ext}")
    back = mg.read_mesh(path)
    assert back.n_faces == m.n_faces
    if ext == ".stl":
        # STL stores each triangle's corners as float32 and merges them on reading
        assert back.n_points == m.n_points
        assert np.allclose(back.points[back.faces], m.points[m.faces], atol=1e-5)
        return
    assert back.n_points == m.n_points
    tol = 1e-12 if ext in (".vtk", ".vtp", ".ply") else 1e-5
    assert np.allclose(back.points, m.points, atol=tol)
    assert np.array_equal(back.faces, m.faces)
    if ext in (".vtk", ".vtp"):
        for k, v in m.point_data.items():
            assert np.allclose(back.point_data[k], v)
        assert np.array_equal(back.cell_data["label"], m.cell_data["label"])


def test_vtk_header_is_lps_and_ras_files_are_converted(tmp_path):
    m = small_mesh()
    path = mg.write_mesh(m, tmp_path / "a.vtk")
    head = path.read_bytes()[:200].decode("latin1")
    assert "SPACE=LPS" in head
    # A Slicer file saved in RAS: same bytes with the header changed, points flipped.
    ras = path.read_bytes().replace(b"SPACE=LPS", b"SPACE=RAS")
    (tmp_path / "ras.vtk").write_bytes(ras)
    back = mg.read_mesh(tmp_path / "ras.vtk")
    assert np.allclose(back.points[:, :2], -m.points[:, :2])
    assert np.allclose(back.points[:, 2], m.points[:, 2])


def test_vtk_polydata_conversion_triangulates_quads():
    from vtkmodules.vtkFiltersSources import vtkPlaneSource

    plane = vtkPlaneSource()
    plane.SetResolution(3, 2)
    plane.Update()
    m = from_vtk(plane.GetOutput())
    assert m.n_faces == 12 and m.n_points == 12
    assert np.isclose(m.area(), 1.0)
    back = from_vtk(to_vtk(m))
    assert np.array_equal(back.faces, m.faces)


def test_cleaning_merges_duplicates_and_drops_bad_triangles():
    m = small_mesh()
    # Split every triangle into its own three points (as STL does), add a degenerate and a
    # duplicated triangle, and flip a third of the triangles.
    pts = m.points[m.faces].reshape(-1, 3)
    faces = np.arange(len(pts)).reshape(-1, 3)
    rng = np.random.default_rng(0)
    flip = rng.random(len(faces)) < 0.33
    faces[flip] = faces[flip][:, ::-1]
    faces = np.vstack([faces, faces[:1], [[0, 0, 1]]])
    dirty = mg.Mesh(pts, faces)
    clean = mg.clean_mesh(dirty)
    assert clean.n_points == m.n_points
    assert clean.n_faces == m.n_faces
    assert clean.is_closed() and clean.euler_characteristic() == 0
    assert np.isclose(clean.signed_volume(), m.signed_volume(), rtol=1e-12)
    # consistent: every edge is traversed once in each direction
    d = clean.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    assert len(np.unique(d, axis=0)) == len(d)


def test_orientation_of_inside_out_closed_surface_is_fixed():
    m = small_mesh()
    inside_out = mg.Mesh(m.points, m.faces[:, ::-1])
    assert inside_out.signed_volume() < 0
    fixed = orient_consistently(inside_out)
    assert np.array_equal(fixed.faces, m.faces)


def test_normals_areas_and_topology_of_a_sphere():
    s = sphere_mesh(2.0, 64)
    assert s.genus() == 0 and s.euler_characteristic() == 2
    assert abs(s.area() - 4 * np.pi * 4) / (4 * np.pi * 4) < 0.01
    assert np.isclose(s.vertex_areas().sum(), s.area())
    radial = s.points / np.linalg.norm(s.points, axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", s.vertex_normals(), radial).min() > 0.99
    assert np.einsum("ij,ij->i", s.face_normals(), s.face_centroids() / 2).min() > 0.99
    # per-vertex sums of triangle vectors: each triangle's vector at each of its corners
    values = np.random.default_rng(1).normal(size=(s.n_faces, 3))
    expected = np.zeros((s.n_points, 3))
    for k in range(3):
        np.add.at(expected, s.faces[:, k], values)
    assert np.array_equal(s.vertex_sums(values), expected)
    assert np.allclose(s.vertex_sums(np.ones((s.n_faces, 3)))[:, 0], np.bincount(s.faces.ravel()))


def test_boundary_loops_components_and_submesh(phantom):
    m = phantom.mesh
    ventricular, vmap = m.submesh(phantom.labels == 1)
    loops = ventricular.boundary_loops()
    assert len(loops) == 2
    assert sorted(len(l) for l in loops) == [240, 240]
    assert ventricular.euler_characteristic() == 0  # an annulus: two loops, no handle
    assert np.array_equal(ventricular.points, m.points[vmap])
    two = mg.Mesh(np.vstack([m.points, m.points + 100]), np.vstack([m.faces, m.faces + m.n_points]))
    parts = two.split_components()
    assert len(parts) == 2 and all(p.genus() == 1 for p in parts)


def test_bad_inputs_give_clear_errors(tmp_path):
    with pytest.raises(mg.InputError, match="does not exist"):
        mg.read_mesh(tmp_path / "missing.vtp")
    (tmp_path / "valve.xyz").write_text("1 2 3", encoding="utf-8")
    with pytest.raises(mg.InputError, match="unknown mesh file extension"):
        mg.read_mesh(tmp_path / "valve.xyz")
    (tmp_path / "empty.vtp").write_text("", encoding="utf-8")
    with pytest.raises(mg.MeshError, match="no triangles"):
        mg.read_mesh(tmp_path / "empty.vtp")
    with pytest.raises(mg.MeshError, match="empty"):
        mg.Mesh(np.zeros((0, 3)), np.zeros((0, 3))).validate()
    m = small_mesh()
    pts = m.points.copy()
    pts[5] = np.nan
    with pytest.raises(mg.MeshError, match="NaN"):
        mg.Mesh(pts, m.faces).validate()
    # three triangles on one edge
    nm = mg.Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], [[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    with pytest.raises(mg.MeshError, match="1 non-manifold edge"):
        nm.validate()
    with pytest.raises(mg.MeshError, match="one value per point"):
        mg.Mesh(m.points, m.faces, {"x": np.zeros(3)})
    with pytest.raises(mg.MeshError, match="empty"):
        mg.write_mesh(mg.Mesh(np.zeros((0, 3)), np.zeros((0, 3))), tmp_path / "x.vtp")
    with pytest.raises(mg.MeshError, match="boundary loop"):
        m.submesh(np.arange(m.n_faces) < 100)[0].genus()


@pytest.mark.parametrize("same_winding", [False, True])
@pytest.mark.parametrize("handedness", [1, -1])
@pytest.mark.parametrize("shift", [(0.0, 0.0, 0.0), (100.0, 0.0, 0.0), (-60.0, 0.0, 0.0), (0.0, 0.0, -100.0)])
def test_closed_grid_solid_is_closed_outward_anywhere(handedness, shift, same_winding):
    """Two sides of a curved sheet on one grid, of either handedness, anywhere in space,
    each facing out or both wound alike (as two copies of one grid), join into one
    consistently oriented, outward solid of the sheet's volume."""
    from MitralGeomLib.mesh import Mesh, closed_grid_solid, grid_faces

    rows, cols, radius, thick = 12, 30, 15.0, 1.0
    u, v = np.meshgrid(np.linspace(0.0, 1.2, cols), np.linspace(0.0, 8.0, rows))
    u = u * handedness

    def side(r):
        return np.stack([r * np.cos(u), r * np.sin(u), v], -1).reshape(-1, 3) + np.asarray(shift)

    faces = grid_faces(rows, cols)
    # the sides' own orientations: outward (away from the axis) on the outer one
    outer, inner = Mesh(side(radius + thick / 2), faces), Mesh(side(radius - thick / 2), faces[:, ::-1])
    probe = outer.face_normals()[0] @ (outer.points[outer.faces[0]].mean(axis=0) - np.asarray(shift))[[0, 1, 2]]
    if probe < 0:  # this handedness winds the grid the other way: keep the sides outward
        outer, inner = Mesh(outer.points, faces[:, ::-1]), Mesh(inner.points, faces)
    if same_winding:
        inner = Mesh(inner.points, outer.faces)
    solid = closed_grid_solid(outer, inner, rows, cols)
    f = solid.faces
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)  # every edge once each way
    expected = 1.2 * 8.0 * radius * thick  # the shell's volume (mm^3), to its polygon chords
    assert solid.signed_volume() == pytest.approx(expected, rel=0.01)
