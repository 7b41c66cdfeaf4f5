import numpy as np
import pytest

import MitralGeomLib as mg
from MitralGeomLib.phantom import ATRIAL, FRAGMENT, RIM, VENTRICULAR, make_phantom_image


def side_vertices(ph, region):
    sel = ph.truth.vertex_region == region
    return sel, ph.truth.vertex_eta[sel], ph.truth.vertex_omega[sel]


def test_phantom_is_closed_manifold_outward_genus_one(phantom):
    m = phantom.mesh
    m.validate()
    assert m.is_closed()
    assert m.euler_characteristic() == 0 and m.genus() == 1
    assert len(m.non_manifold_edges()) == 0
    assert m.signed_volume() > 0
    # consistent orientation: each directed edge exactly once
    d = m.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    assert len(np.unique(d, axis=0)) == len(d)


def test_truth_vertices_lie_on_truth_surfaces(phantom):
    ph = phantom
    for region, side in ((ATRIAL, "atrial"), (VENTRICULAR, "ventricular")):
        sel, eta, omega = side_vertices(ph, region)
        assert np.allclose(ph.mesh.points[sel], ph.truth.surface_point(side, eta, omega), atol=1e-12)


def test_distance_between_sides_is_the_truth_thickness(phantom):
    t = phantom.truth
    rng = np.random.default_rng(3)
    omega = rng.uniform(-np.pi, np.pi, 5000)
    s = rng.uniform(0, 1, 5000)
    eta = t.eta_free_edge(omega) + s * (t.eta_annulus(omega) - t.eta_free_edge(omega))
    gap = t.surface_point("ventricular", eta, omega) - t.surface_point("atrial", eta, omega)
    n = t.superquadric.normal(eta, omega)
    thick = t.thickness(eta, omega)
    assert np.allclose(np.linalg.norm(gap, axis=1), thick, rtol=1e-6)
    assert np.allclose(np.einsum("ij,ij->i", gap, n), thick, rtol=1e-6)  # along the normal
    assert 0.5 <= thick.min() and thick.max() <= 2.0


def test_truth_labels_agree_with_normals(phantom):
    ph = phantom
    m = ph.mesh
    c = m.face_centroids()
    eta, omega = ph.truth.superquadric.parameters_of(c)
    dots = np.einsum("ij,ij->i", m.face_normals(), ph.truth.superquadric.normal(eta, omega))
    assert np.all(dots[ph.labels == VENTRICULAR] > 0.8)
    assert np.all(dots[ph.labels == ATRIAL] < -0.8)
    assert np.count_nonzero(ph.labels == RIM) > 0


def test_sizes_are_those_of_a_human_valve(phantom):
    p = phantom.mesh.points
    ann = phantom.truth.rim_curve("annulus")
    cw = np.ptp(ann[:, 0])
    ap = np.ptp(ann[:, 1])
    assert 27 < cw < 33 and 20 < ap < 27 and cw > ap
    height = np.ptp(p[:, 2])
    assert 10 < height < 15
    # saddle: annulus higher at A/P (omega = +-pi/2) than at the commissures
    t = phantom.truth
    z = t.superquadric.point(t.eta_annulus(np.array([0, np.pi / 2])), np.array([0, np.pi / 2]))[:, 2]
    assert z[1] - z[0] > 1.0
    # anterior leaflet longer: free edge lower on +y
    assert t.eta_free_edge(np.pi / 2) < t.eta_free_edge(-np.pi / 2)


def test_rigid_transform_moves_mesh_and_truth_together():
    ph = mg.make_phantom(n_omega=60, n_s=10, transform="random", seed=7)
    ref = mg.make_phantom(n_omega=60, n_s=10)
    R, tr = ph.truth.rotation, ph.truth.translation
    assert np.allclose(ph.mesh.points, ref.mesh.points @ R.T + tr, atol=1e-10)
    assert not np.allclose(R, np.eye(3))
    sel, eta, omega = side_vertices(ph, ATRIAL)
    assert np.allclose(ph.mesh.points[sel], ph.truth.surface_point("atrial", eta, omega), atol=1e-10)
    assert np.allclose(ph.truth.superquadric.axis, R[:, 2])
    assert ph.mesh.signed_volume() > 0


def test_noise_fragments_and_determinism():
    clean = mg.make_phantom(n_omega=60, n_s=10)
    noisy = mg.make_phantom(n_omega=60, n_s=10, noise_mm=0.05, seed=1)
    d = noisy.mesh.points - clean.mesh.points
    assert abs(d.std() - 0.05) < 0.005
    again = mg.make_phantom(n_omega=60, n_s=10, noise_mm=0.05, seed=1)
    assert np.array_equal(again.mesh.points, noisy.mesh.points)
    frag = mg.make_phantom(n_omega=60, n_s=10, fragments=4, seed=2)
    parts = frag.mesh.split_components()
    assert len(parts) == 5 and parts[0].genus() == 1
    assert all(p.genus() == 0 for p in parts[1:])
    assert np.count_nonzero(frag.labels == FRAGMENT) == sum(p.n_faces for p in parts[1:])
    # fragments hang below the leaflets' ventricular side
    frag_pts = frag.mesh.points[frag.truth.vertex_region == FRAGMENT]
    assert frag_pts[:, 2].min() < clean.mesh.points[:, 2].min()


@pytest.mark.parametrize("leaflet", ["anterior", "posterior"])
def test_single_leaflet_is_a_closed_thin_solid(leaflet):
    ph = mg.make_phantom(n_omega=60, n_s=10, leaflet=leaflet)
    m = ph.mesh
    assert m.is_closed() and m.genus() == 0 and m.signed_volume() > 0
    w = ph.truth.vertex_omega
    lo, hi = ph.truth.omega_range
    assert w.min() >= lo - 1e-12 and w.max() <= hi + 1e-12
    assert (np.sin(w) > 0).all() == (leaflet == "anterior")


def test_phantom_image_has_tissue_beads_and_fog():
    import SimpleITK as sitk

    ph = mg.make_phantom(n_omega=120, n_s=20)
    pim = make_phantom_image(ph, spacing=0.3, beads=5, fog_specks=50)
    img = sitk.GetArrayFromImage(pim.image)
    mask = sitk.GetArrayFromImage(pim.tissue_mask)
    assert pim.image.GetSpacing() == (0.3, 0.3, 0.3)
    # voxel volume of the tissue matches the mesh volume within 3%
    vol = mask.sum() * 0.3 ** 3
    assert abs(vol - ph.mesh.signed_volume()) / ph.mesh.signed_volume() < 0.03
    bright = img > 500
    assert bright.sum() > mask.sum()  # beads and fog add bright voxels
    assert pim.fog_voxels == 50 and len(pim.bead_centres) == 5
    # physical placement: the voxel nearest a vertex of the mesh is tissue (or next to it)
    v = ph.mesh.points[::97]
    idx = np.array([pim.tissue_mask.TransformPhysicalPointToIndex(tuple(p)) for p in v])
    from scipy import ndimage
    near = ndimage.binary_dilation(mask > 0, iterations=2)
    assert near[idx[:, 2], idx[:, 1], idx[:, 0]].all()


def test_bad_phantom_options():
    with pytest.raises(mg.InputError, match="n_cap"):
        mg.make_phantom(n_cap=3)
    with pytest.raises(mg.InputError, match="leaflet"):
        mg.make_phantom(leaflet="middle")
    with pytest.raises(mg.InputError, match="rotation"):
        mg.make_phantom(transform=(np.ones((3, 3)), np.zeros(3)))
