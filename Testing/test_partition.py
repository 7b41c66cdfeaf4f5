import numpy as np
import pytest
import SimpleITK as sitk
from scipy.spatial import cKDTree

import MitralGeomLib as mg
from MitralGeomLib import imaging
from MitralGeomLib.measures import partition_measurements, ring_measurements
from MitralGeomLib.partition import partition
from MitralGeomLib.superquadric import fit

from conftest import sphere_mesh

SAMPLES = mg.sample_data_path()


def fitted(mesh, **kw):
    return fit(mesh.points, mesh.vertex_areas(), mode="free", refine="radial", **kw)[0]


def label_accuracy(part, ph):
    sel = ph.labels <= 1  # the truth's atrial and ventricular triangles (caps and fragments excluded)
    return np.mean(part.labels[sel] == ph.labels[sel])


def rim_error(part, ph, sq):
    """Mean distance (mm) of the rims from the truth's cap tips, taken relative to the
    superquadric the partition used (a round cap's tip depends on the reference normal)."""
    ta = cKDTree(ph.truth.rim_curve("annulus", 4000, sq)).query(part.annulus)[0].mean()
    tf = cKDTree(ph.truth.rim_curve("free_edge", 4000, sq)).query(part.free_edge)[0].mean()
    return ta, tf


@pytest.fixture(scope="module")
def clean_case():
    ph = mg.make_phantom()
    sq = fitted(ph.mesh)
    return ph, partition(ph.mesh, sq), sq


@pytest.mark.parametrize("options", [{"noise_mm": 0.05, "seed": 1}, {"fragments": 4, "seed": 2},
                                     {"transform": "random", "seed": 3}])
def test_labels_and_rims_under_noise_fragments_and_motion(options):
    ph = mg.make_phantom(**options)
    loss = "soft_l1" if "fragments" in options else "linear"
    sq = fitted(ph.mesh, loss=loss)
    part = partition(ph.mesh, sq)
    assert part.kind == "valve"
    assert label_accuracy(part, ph) >= 0.995
    ann, free = rim_error(part, ph, sq)
    assert ann < 0.1 and free < 0.1
    if "fragments" in options:
        frag = ph.labels == 3
        assert (part.labels[frag] == 2).all()


def test_clean_phantom_partition(clean_case):
    ph, part, sq = clean_case
    assert label_accuracy(part, ph) >= 0.995
    ann, free = rim_error(part, ph, sq)
    assert ann < 0.1 and free < 0.1
    # annulus is the rim nearer the atrium
    assert part.annulus_eta_omega[:, 0].mean() > part.free_edge_eta_omega[:, 0].mean()
    # curves are ordered by increasing omega
    w = np.unwrap(part.annulus_eta_omega[:, 1])
    assert np.all(np.diff(w) > 0)
    # the sides are sub-meshes mapping back to input vertices
    side, vmap = part.atrial
    assert np.array_equal(side.points, ph.mesh.points[vmap])
    assert len(side.boundary_loops()) == 2


def test_valve_frame_points_to_anterior_and_commissures(clean_case):
    ph, part, sq = clean_case
    R = part.frame.rotation
    assert part.frame.anterior_inferred
    assert R[:, 1] @ np.array([0, 1.0, 0]) > 0.99  # phantom's anterior is +y
    assert abs(R[:, 0] @ np.array([1.0, 0, 0])) > 0.99
    assert R[:, 2] @ np.array([0, 0, 1.0]) > 0.99
    given = partition(ph.mesh, fitted(ph.mesh), anterior_point=[0, -30.0, 0])
    assert given.frame.rotation[:, 1] @ np.array([0, 1.0, 0]) < -0.99
    assert not given.frame.anterior_inferred


def test_measurements_match_truth_definition(clean_case):
    ph, part, sq = clean_case
    got = partition_measurements(part)
    truth = ph.truth.measurements(reference=sq)
    for k in ("Annulus circumference (3D)", "A-P distance", "AL-PM distance", "Annulus height",
              "Annulus area (2D)", "Annulus area (3D)"):
        assert abs(got[k] - truth[k]) <= 0.01 * abs(truth[k]), (k, got[k], truth[k])
    free_truth = mg.measures.polyline_length(ph.truth.rim_curve("free_edge", 4000, sq))
    assert abs(got["Free edge length"] - free_truth) <= 0.01 * free_truth
    # leaflet area: the atrial side up to the rims (cap tips), on a dense phantom
    dense = mg.make_phantom(n_omega=1200, n_s=200, n_cap=16)
    a = dense.mesh.face_areas()
    truth_area = a[dense.labels == 0].sum() + 0.5 * a[dense.labels == 2].sum()
    assert abs(got["Leaflet area (atrial) - all (3D)"] - truth_area) <= 0.01 * truth_area
    assert got["Leaflet area (atrial) - anterior (3D)"] > got["Leaflet area (atrial) - posterior (3D)"]  # anterior leaflets are longer


def test_leaflets_analysed_apart_over_one_superquadric():
    a = mg.make_phantom(leaflet="anterior")
    p = mg.make_phantom(leaflet="posterior")
    both = mg.Mesh(np.vstack([a.mesh.points, p.mesh.points]), np.vstack([a.mesh.faces, p.mesh.faces + a.mesh.n_points]))
    sq = fitted(both)
    for ph, other in ((a, p), (p, a)):
        part = partition(ph.mesh, sq, other_leaflets=other.mesh.points)
        assert part.kind == "leaflet"
        assert label_accuracy(part, ph) >= 0.995
        ann, free = rim_error(part, ph, sq)
        assert ann < 0.1 and free < 0.1


def test_single_sheet_is_passed_on_as_medial():
    sheet = mg.make_phantom().truth.surface("medial")
    part = partition(sheet, fitted(sheet))
    assert part.kind == "single-sheet" and part.report["single_sheet"]
    assert part.atrial[0].n_faces == sheet.n_faces
    assert part.annulus_eta_omega[:, 0].mean() > part.free_edge_eta_omega[:, 0].mean()


def test_sphere_is_refused_with_figures():
    sphere = sphere_mesh(10.0, 40)
    with pytest.raises(mg.MeshError, match=r"no hole.*genus: 0.*separate segments"):
        partition(sphere, fitted(sphere))


def ring(name):
    return np.loadtxt(SAMPLES / "kaiser_annulus" / f"kaiser_{name}_mitral_annulus_ring_mm.csv", delimiter=",", skiprows=1)


@pytest.mark.parametrize("name", ["normal_1", "hcm_d"])
def test_kaiser_rings_agree_with_direct_computation(name):
    r = ring(name)
    assert len(r) == {"normal_1": 450, "hcm_d": 537}[name]
    got = ring_measurements(r)
    # direct: perimeter of the closed polyline, height from the SVD plane, widths by brute force
    assert np.isclose(got["Annulus circumference (3D)"], np.linalg.norm(np.diff(np.vstack([r, r[:1]]), axis=0), axis=1).sum())
    c = r.mean(0)
    _, _, vt = np.linalg.svd(r - c)
    h = (r - c) @ vt[2]
    assert abs(got["Annulus height"] - np.ptp(h)) < 0.02
    if name == "normal_1":
        # planar up to the 1e-4 mm rounding of the published coordinates
        assert got["Annulus height"] < 0.01 and np.isclose(got["Annulus area (3D)"], got["Annulus area (2D)"], rtol=1e-3)
    else:
        assert 2.0 < got["Annulus height"] < 2.8
    # commissural width: the ring's width along its long axis through the centroid
    planar = (r - c) @ vt[:2].T
    long_axis = planar[:, 0]
    near_axis = np.abs(planar[:, 1]) < 0.5
    assert abs(got["AL-PM distance"] - np.ptp(long_axis[near_axis])) < 0.5
    near_minor = np.abs(planar[:, 0]) < 0.5
    assert abs(got["A-P distance"] - np.ptp(planar[near_minor, 1])) < 0.5
    assert got["AL-PM distance"] > got["A-P distance"]


@pytest.fixture(scope="module", params=["gt", "pred"])
def mvtool(request):
    image = imaging.read_image(SAMPLES / "mvtool_3dtee" / f"008_00_{request.param}.nii.gz")
    leaflets = {lab: imaging.label_surface(image, lab).split_components()[0] for lab in (2, 3)}
    return request.param, image, leaflets


def test_real_closed_valve_leaflets_partitioned_and_fused_refused(mvtool):
    name, image, leaflets = mvtool
    arr = sitk.GetArrayFromImage(image)
    ann_idx = np.argwhere(arr == 1)[:, ::-1]
    ann_pts = np.array([image.TransformIndexToPhysicalPoint(tuple(int(v) for v in i)) for i in ann_idx])
    pts = np.vstack([m.points for m in leaflets.values()])
    w = np.concatenate([m.vertex_areas() for m in leaflets.values()])
    c = ann_pts.mean(0)
    normal = np.linalg.svd(ann_pts - c, full_matrices=False)[2][2]
    atrial = -np.sign(((pts - c) @ normal).mean()) * normal
    sq, _ = fit(pts, w, mode="free", refine="radial", atrial_direction=atrial)
    tree = cKDTree(ann_pts)
    voxel = 0.5
    for lab, mesh in leaflets.items():
        others = np.vstack([m.points for l2, m in leaflets.items() if l2 != lab])
        part = partition(mesh, sq, other_leaflets=others)
        assert part.kind == "leaflet"
        assert part.report["label_counts"]["atrial"] > 0.3 * mesh.n_faces
        d = tree.query(part.annulus)[0]
        assert np.median(d) <= 2 * voxel
        if name == "gt":
            assert d.mean() <= 2 * voxel
    fused_mask = sitk.Cast((image >= 2) & (image <= 3), sitk.sitkUInt8)
    fused = imaging.mask_surface(fused_mask).split_components()[0]
    with pytest.raises(mg.MeshError, match="genus"):
        partition(fused, sq)


def test_surface_cut_open_at_the_annulus():
    ph = mg.make_phantom()
    eta_c = ph.truth.superquadric.parameters_of(ph.mesh.face_centroids())[0]
    mid = 0.5 * (ph.truth.eta_annulus(0.0) + ph.truth.eta_free_edge(0.0))
    annulus_cap = (ph.labels == 2) & (eta_c > mid)
    cut, _ = ph.mesh.submesh(~annulus_cap)
    assert len(cut.boundary_loops()) == 2
    sq = fitted(cut)
    part = partition(cut, sq)
    assert part.kind == "open-valve"
    keep = ph.labels[~annulus_cap]
    sel = keep <= 1
    assert np.mean(part.labels[sel] == keep[sel]) >= 0.995
    # the annulus stands between the two cut edges: the medial rim point, half a thickness
    # inside the cap's tip
    tip = cKDTree(ph.truth.rim_curve("annulus", 4000)).query(part.annulus)[0]
    assert 0.3 < np.mean(tip) < 0.8
    free = cKDTree(ph.truth.rim_curve("free_edge", 4000, sq)).query(part.free_edge)[0]
    assert free.mean() < 0.1
