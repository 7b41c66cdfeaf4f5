"""Closed and partly open valves given leaflet by leaflet, over leaflet charts, against the
closed-valve phantom family's truth: thickness, rims, ring, fidelity, label maps, refusals."""

import numpy as np
import pytest
from conftest import CHART
from scipy.spatial import cKDTree

import MitralGeomLib as mg
from MitralGeomLib import imaging
from MitralGeomLib.mesh import join_meshes
from MitralGeomLib.phantom_closed import (
    closed_phantom_family,
    closed_phantom_labelmap,
    make_closed_phantom,
    resolution_for,
)

FAMILY = dict(closed_phantom_family())
RING = ("Annulus circumference (3D)", "A-P distance", "AL-PM distance")


def _truth_lookup(leaf_truth, n: int = 200):
    """KD-tree over the truth mid-sheet and the (s, t) of its points."""
    g = np.linspace(0, 1, n)
    S, T = np.meshgrid(g, g, indexing="ij")
    return cKDTree(leaf_truth.mid_sheet(S.ravel(), T.ravel())), S.ravel(), T.ravel()


def _commissural_edge_offsets(model, truth) -> dict:
    """Per leaflet, per commissural edge of the model: its number of points and its median
    distance (mm) from the nearer of the construction's t = 0 / 1 mid-sheet edges less half
    a thickness (the edge runs on the rim's tip, that far out)."""
    s = np.linspace(0, 1, 400)
    out = {}
    for name, leaf in model.leaflets.items():
        tr = truth.leaflets[name]
        trees = [cKDTree(tr.mid_sheet(s, np.full_like(s, t))) for t in (0.0, 1.0)]
        half = 0.5 * float(tr.thickness(0.5, 0.0))
        out[name] = [(len(edge), min(float(np.median(t.query(edge)[0])) for t in trees) - half)
                     for edge in leaf.commissural_edges]
    return out


def _truth_ring_measurements(truth):
    from MitralGeomLib.measures import ring_measurements

    return ring_measurements(truth.tip_ring(), truth.frame)


def _compare(model, truth):
    """Per leaflet: interior thickness RMS error and mid-sheet distance against the truth
    at the nearest truth point, annulus arc distance (mm); ring measurement errors (%)."""
    out = {}
    for name, leaf in model.leaflets.items():
        tr = truth.leaflets[name]
        tree, S, T = _truth_lookup(tr)
        s, t = np.meshgrid(np.linspace(0.1, 0.9, 12), np.linspace(0.1, 0.9, 24), indexing="ij")
        m, _, thick = leaf.mid_sheet(s.ravel(), t.ravel())
        d, j = tree.query(m)
        err = thick - tr.thickness(S[j], T[j])
        arc = cKDTree(tr.tip_arc()).query(leaf.annulus_curve)[0]
        out[name] = {"thickness_rms_mm": float(np.sqrt(np.mean(err ** 2))), "mid_sheet_mm": float(np.median(d)),
                     "annulus_mean_mm": float(arc.mean())}
    meas, ref = model.measurements(), _truth_ring_measurements(truth)
    ring = {k: 100.0 * (meas[k] / ref[k] - 1.0) for k in RING}
    return out, ring


@pytest.mark.parametrize("family", sorted(FAMILY))
def test_closed_family_meshes(family):
    """Every shape of the family at FE resolution (~5k triangles a leaflet), 0.05 mm noise
    and a random rigid motion, with default settings."""
    ph = make_closed_phantom(FAMILY[family], noise_mm=0.05, transform="random", seed=7, **resolution_for(5000))
    model = mg.analyze(ph.leaflets, CHART)
    per_leaf, ring = _compare(model, ph.truth)
    print(f"\n{family}: ring error % {ring}\n  {per_leaf}\n  quality {model.quality}")
    assert model.warnings == []
    for name, q in model.quality.items():
        assert q["folded_fraction"] < 0.005, name
        # 0.027-0.041 mm measured; 0.05 mm noise alone puts a smooth surface ~0.03 mm off
        assert q["reconstruction_mean_mm"] < 0.05, name
        assert abs(q["thickness_check_median_mm"]) < 0.02, name
    for name, d in per_leaf.items():
        assert d["thickness_rms_mm"] < 0.03, name  # 0.010-0.026 mm measured
        assert d["mid_sheet_mm"] < 0.08, name
        assert d["annulus_mean_mm"] < 0.1, name  # 0.060-0.097 mm measured
    # measured: circumference -0.16 to -0.65%, A-P -0.21 to +0.31%, AL-PM -0.80 to +0.92%
    for key in RING:
        assert abs(ring[key]) < 1.0, key
    # the joined ring's frame is the truth's (the valve axis, anterior along +y)
    ring_curve, frame = model.annulus_ring()
    assert frame[:, 2] @ ph.truth.frame[:, 2] > 0.995
    assert frame[:, 1] @ ph.truth.frame[:, 1] > 0.99
    # every leaflet's two commissural corners found: its commissural edges run on the
    # rim's tip, half a thickness out from the construction's t = 0 / 1 edge of the
    # mid-sheet (measured -0.12 to +0.04 mm off that)
    for name, edges in _commissural_edge_offsets(model, ph.truth).items():
        assert len(edges) == 2, name
        for points, off in edges:
            assert points > 5 and abs(off) < 0.2, (name, points, off)


@pytest.mark.parametrize("family", ["default", "billowing"])
def test_thickness_by_the_commissural_corners(family, clean_closed):
    """The thickness field over the whole leaflet against the construction's, clean
    phantoms, default settings. By the commissural corners the modelled mid-sheet leans,
    and each side's offset along its normal came out short there: the field ran up to
    0.25 / 0.22 mm thin at a corner (RMS 0.015 / 0.019 mm). The side-to-side distance
    bounds it from below (`leaflets._fit_leaflet`): measured RMS 0.005 / 0.005 mm, from
    -0.04 / -0.03 to +0.06 / +0.06 mm."""
    ph, model = clean_closed(family)
    errors = []
    for name, leaf in model.leaflets.items():
        tree, S, T = _truth_lookup(ph.truth.leaflets[name], 400)
        medial = leaf.surfaces(None, 60, 180)["medial"]
        j = tree.query(medial.points)[1]
        errors.append(medial.point_data["thickness"] - ph.truth.leaflets[name].thickness(S[j], T[j]))
    e = np.concatenate(errors)
    print(f"\n{family}: thickness RMS {np.sqrt(np.mean(e ** 2)):.4f} mm, from {e.min():+.3f} to {e.max():+.3f} mm")
    assert np.sqrt(np.mean(e ** 2)) < 0.008 and e.min() > -0.06 and e.max() < 0.08


def test_mid_sheet_by_the_free_edge_is_unbiased(clean_closed):
    """The mid-sheet along the last twentieth of the chart towards the free edge, where an
    atrial point a band in from the rim can pair round the rounded edge with the tip:
    such pairs give no mid-sheet samples. Measured on the default closed phantom: the
    mid-sheet +0.001 / -0.001 mm off the construction's on average (p95 0.017 / 0.013),
    its normal at the chart's edge 1.3 deg off; with those pairs it was +0.030 / +0.020
    mm (p95 0.088 / 0.057) and 5.1 / 3.7 deg."""
    ph, model = clean_closed("default")
    s, t = np.meshgrid(np.linspace(0.95, 1.0, 11), np.linspace(0.15, 0.85, 141), indexing="ij")
    S, T = np.meshgrid(np.linspace(0.8, 1.0, 400), np.linspace(0.0, 1.0, 1500), indexing="ij")
    for name, leaf in model.leaflets.items():
        truth = ph.truth.leaflets[name]
        m, n, _ = leaf.mid_sheet(s.ravel(), t.ravel())
        points, normals = truth.mid_sheet(S, T).reshape(-1, 3), truth.normal(S, T).reshape(-1, 3)
        _, i = cKDTree(points).query(m)
        off = np.einsum("ij,ij->i", m - points[i], normals[i])
        tilt = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", n, normals[i])), 0.0, 1.0)))
        print(f"\n{name}: mid-sheet by the free edge {off.mean():+.4f} mm (p95 {np.percentile(np.abs(off), 95):.4f}), "
              f"normal at the edge {np.median(tilt[s.ravel() == 1.0]):.1f} deg")
        assert abs(off.mean()) < 0.01 and np.percentile(np.abs(off), 95) < 0.04, name
        assert np.median(tilt[s.ravel() == 1.0]) < 3.0, name


@pytest.mark.parametrize("family", ["default", "three_leaflet"])
def test_closed_family_label_maps(family):
    """The label-map route: leaflets voxelised at 0.5 mm, surfaces as the library makes
    them from label maps, thickness within a tenth of a voxel."""
    ph = make_closed_phantom(FAMILY[family])
    image, labels = closed_phantom_labelmap(ph, spacing=0.5)
    model = mg.analyze(imaging.label_surfaces(image, labels), CHART)
    per_leaf, ring = _compare(model, ph.truth)
    print(f"\n{family} label map: ring error % {ring}\n  {per_leaf}")
    assert model.warnings == []
    for name, d in per_leaf.items():
        assert d["thickness_rms_mm"] < 0.1, name  # a voxel is 0.5 mm
        assert d["annulus_mean_mm"] < 0.3, name
    # Measured: circumference -0.8 / -1.0%, AL-PM 0.0 / -0.9%, A-P -1.5 / -0.6%. The A-P
    # line ends on the middle of the annulus arcs, where voxels round the leaflets' thin
    # edges back by a fraction of a voxel: -1.5% is 0.4 mm, under one 0.5 mm voxel.
    assert abs(ring["Annulus circumference (3D)"]) < 1.0
    assert abs(ring["AL-PM distance"]) < 1.0
    assert abs(ring["A-P distance"]) * ph.truth.ring_measurements()["A-P distance"] / 100 < 0.5  # a voxel


def test_closed_valve_model_round_trip_and_measures(tmp_path):
    ph = make_closed_phantom()
    model = mg.analyze(ph.leaflets, CHART)
    meas = model.measurements()
    for name in model.leaflets:
        tr = ph.truth.leaflets[name]
        # anatomical length at the middle of the leaflet, along its mid-sheet
        s = np.linspace(0, 1, 200)
        truth_len = np.linalg.norm(np.diff(tr.mid_sheet(s, np.full_like(s, 0.5)), axis=0), axis=1).sum()
        # ours runs from rim tip to rim tip: half a thickness beyond each end of the mid-sheet
        tips = truth_len + 0.5 * (tr.thickness(np.array([0.0]), [0.5]) + tr.thickness(np.array([1.0]), [0.5]))[0]
        assert abs(meas[f"{name} Leaflet length (middle)"] - tips) < 0.03 * tips, (meas[f"{name} Leaflet length (middle)"], tips)
    # no dip at the chart's corners (where the sides curl into the rim and do not pair)
    g = np.linspace(0, 1, 60)
    truth_min = min(float(ph.truth.leaflets[n].thickness(g[:, None], g[None]).min()) for n in model.leaflets)
    assert meas["Min thickness"] > 0.95 * truth_min, (meas["Min thickness"], truth_min)
    # each leaflet keeps its commissural edges, on the rim's tip: half a thickness out from
    # the construction's t = 0 / 1 edge of the mid-sheet
    for name, edges in _commissural_edge_offsets(model, ph.truth).items():
        assert len(edges) == 2
        for _, off in edges:
            assert abs(off) < 0.1, (name, off)
    model.save(tmp_path / "closed")
    again = mg.ValveModel.load(tmp_path / "closed")
    assert again.warnings == model.warnings and again.quality == model.quality
    for name, leaf in model.leaflets.items():
        for edge, back in zip(leaf.commissural_edges, again.leaflets[name].commissural_edges, strict=True):
            np.testing.assert_array_equal(edge, back)
    for k in list(RING) + [k for k in meas if k.startswith("Coaptation")]:
        assert again.measurements()[k] == pytest.approx(meas[k])
    solid = again.closed_solid()
    assert solid.is_closed() and solid.signed_volume() > 0


def test_closed_valve_refusals():
    ph = make_closed_phantom()
    ant, post = ph.leaflets["anterior"], ph.leaflets["posterior"]
    # one leaflet alone cannot be placed in a valve
    from MitralGeomLib.leaflets import analyze_leaflets

    with pytest.raises(mg.InputError, match="at least two leaflets"):
        analyze_leaflets({"anterior": ant}, CHART)
    # leaflets far apart: refused, or the self-check says so; never a quiet answer
    far = post.copy()
    far.points = far.points + np.array([0.0, -60.0, 0.0])
    try:
        model = mg.analyze({"anterior": ant, "posterior": far}, CHART)
    except mg.MitralGeomError as exc:
        assert str(exc)
    else:
        assert model.warnings
    # an empty segment of a label map
    image, labels = closed_phantom_labelmap(ph, spacing=0.5)
    with pytest.raises(mg.MitralGeomError):
        imaging.label_surfaces(image, {**labels, "missing": 9})


def test_fused_closed_valve_is_refused_with_the_reason():
    """Both leaflets of a closed valve voxelised into one label: one fused surface, which
    no route can split into sides at the coaptation."""
    ph = make_closed_phantom()
    image, labels = closed_phantom_labelmap(ph, spacing=0.5)
    import SimpleITK as sitk

    fused = sitk.Cast(image > 0, sitk.sitkUInt8)
    surface = imaging.label_surfaces(fused, {"valve": 1})["valve"]
    with pytest.raises(mg.MitralGeomError) as info:
        mg.analyze(surface)
    print("\nfused:", info.value)
    assert len(str(info.value)) > 40


def _flagged_or_refused(leaflets: dict, what: str):
    """A wrongly assembled valve: refused with a reason, or analysed with warnings."""
    try:
        model = mg.analyze(leaflets, CHART)
    except mg.MitralGeomError as exc:
        print(f"\n{what}: refused:", exc)
        assert str(exc)
        return
    print(f"\n{what}: warnings", model.warnings)
    assert model.warnings


def test_mirrored_leaflet_trips_the_fidelity_check():
    """The posterior leaflet mirrored upside down across the valve's plane."""
    ph = make_closed_phantom()
    wrong = ph.leaflets["posterior"].copy()
    wrong.points = wrong.points * np.array([1.0, 1.0, -1.0])
    wrong.faces = wrong.faces[:, ::-1].copy()
    _flagged_or_refused({"anterior": ph.leaflets["anterior"], "posterior": wrong}, "mirrored")


def test_joined_leaflets_of_two_valves_are_flagged():
    """Leaflets from two different valves (a small and a large one)."""
    small, large = make_closed_phantom(FAMILY["small"]), make_closed_phantom(FAMILY["large"])
    _flagged_or_refused({"anterior": small.leaflets["anterior"], "posterior": large.leaflets["posterior"]},
                        "two valves")


def test_chart_route_is_deterministic():
    ph = make_closed_phantom(noise_mm=0.05, seed=3)
    a = mg.analyze(ph.leaflets, CHART).surfaces()["medial"]
    b = mg.analyze(ph.leaflets, CHART).surfaces()["medial"]
    assert np.array_equal(a.points, b.points)
    assert np.array_equal(join_meshes([a]).faces, b.faces)


def _label_ring(image, axes, label: int = 1, bins: int = 90) -> np.ndarray:
    """The inner edge of an annulus label (its innermost tenth of voxels in each of
    ``bins`` angles about the valve axis), as a closed curve (mm)."""
    import SimpleITK as sitk

    idx = np.argwhere(sitk.GetArrayFromImage(image) == label)[:, ::-1]
    origin, spacing = np.array(image.GetOrigin()), np.array(image.GetSpacing())
    direction = np.array(image.GetDirection()).reshape(3, 3)
    local = axes.to_local(origin + (idx * spacing) @ direction.T)
    phi, r = np.arctan2(local[:, 1], local[:, 0]), np.hypot(local[:, 0], local[:, 1])
    which = ((phi + np.pi) / (2 * np.pi) * bins).astype(int) % bins
    inner = [local[(which == b) & (r <= np.percentile(r[which == b], 10))].mean(axis=0)
             for b in range(bins) if (which == b).sum() >= 3]
    return axes.to_input(np.array(inner))


@pytest.mark.parametrize("sample", ["008_00_gt", "008_00_pred"])
def test_shipped_3d_tee_sample_over_charts(sample, tee_sample):
    """The shipped closed valve, 3-D TEE label maps at 0.5 mm (the manual segmentation and
    a neural network's): the self-check passes, the thickness agrees with a direct measure
    on the label map (twice the distance transform on the leaflets' ridge voxels) within a
    voxel, and the ring lies along the inner edge of the annulus label."""
    import SimpleITK as sitk
    from scipy import ndimage

    from MitralGeomLib.measures import polyline_length

    image, model = tee_sample(sample)
    names = {"anterior": 2, "posterior": 3}
    print("\n3-D TEE sample, self-check:", {n: {k: round(v, 3) for k, v in q.items()} for n, q in model.quality.items()})
    assert model.warnings == []
    labels = sitk.GetArrayFromImage(image)
    spacing = np.array(image.GetSpacing())[::-1]
    for name, value in names.items():
        mask = labels == value
        edt = ndimage.distance_transform_edt(mask, sampling=spacing)
        ridge = mask & (edt == ndimage.maximum_filter(edt, size=3)) & (edt > 0)
        ridge_pts = np.array([image.TransformIndexToPhysicalPoint([int(i) for i in p[::-1]])
                              for p in np.argwhere(ridge)])
        s, t = np.meshgrid(np.linspace(0.05, 0.95, 30), np.linspace(0.05, 0.95, 60), indexing="ij")
        m, _, thick = model.leaflets[name].mid_sheet(s.ravel(), t.ravel())
        d, j = cKDTree(ridge_pts).query(m)
        near = d < 1.0
        diff = thick[near] - 2.0 * edt[ridge][j[near]]
        print(f"{name}: model - direct thickness median {np.median(diff):+.3f} mm, "
              f"median |diff| {np.median(np.abs(diff)):.3f} mm over {near.sum()} points")
        assert near.mean() > 0.8
        assert abs(np.median(diff)) < 0.5 and np.median(np.abs(diff)) < 0.5  # a voxel
        assert model.quality[name]["negative_thickness_fraction"] < 0.01
    meas = model.measurements()
    assert meas["Min thickness"] > 0  # the thickness is modelled as its logarithm
    ring, _ = model.annulus_ring()
    axes = model.leaflets["anterior"].axes
    label_ring = _label_ring(image, axes)
    radial = [np.hypot(*axes.to_local(c)[:, :2].T) for c in (ring, label_ring)]
    phis = [np.arctan2(*axes.to_local(c)[:, 1::-1].T) for c in (ring, label_ring)]
    order = np.argsort(phis[1])
    offset = radial[0] - np.interp(phis[0], phis[1][order], radial[1][order], period=2 * np.pi)
    ratio = meas["Annulus circumference (3D)"] / polyline_length(label_ring)
    print(f"{sample}: ring {meas['Annulus circumference (3D)']:.1f} mm, annulus label's inner edge "
          f"{polyline_length(label_ring):.1f} mm; ring radius - label's {np.median(offset):+.2f} mm (median)")
    # The leaflets' rims end at or inside the annulus label: by 0.1 mm (manual) and 0.6 mm
    # (network) in the median, and their ring runs a little higher (the label is thick).
    assert -1.0 < np.median(offset) < 0.5  # two voxels
    assert 0.9 < ratio < 1.05


def test_given_annulus_curve_places_the_rims():
    """A given annulus curve (here the truth mid-sheet ring, half a thickness inside the
    rims' tips, then lifted 1 mm off the valve) places each leaflet's annulus arc; a curve
    that is not of this valve is refused with the reason."""
    from MitralGeomLib.measures import join_arcs

    ph = make_closed_phantom(noise_mm=0.05, transform="random", seed=3, **resolution_for(5000))
    truth = ph.truth
    ring = join_arcs([truth.leaflets[n].annulus_arc() for n in truth.names], max_gap_fraction=0.25)
    lifted = ring + 1.0 * truth.frame[:, 2]
    model = mg.analyze(ph.leaflets, CHART, annulus_curve=lifted)
    assert model.warnings == []
    assert model.stage_reports["valve"]["given_ring"]
    np.testing.assert_allclose(model.given_annulus, lifted)
    per_leaf, _ = _compare(model, truth)
    for name, leaf in model.leaflets.items():
        true_ends = truth.leaflets[name].commissures
        err = min(np.linalg.norm(leaf.commissures - true_ends, axis=1).max(),
                  np.linalg.norm(leaf.commissures[::-1] - true_ends, axis=1).max())
        print(f"{name}: annulus arc {per_leaf[name]['annulus_mean_mm']:.3f} mm from the truth, commissures "
              f"{err:.2f} mm, given ring {leaf.quality['given_annulus_distance_mm']:.2f} mm away")
        assert per_leaf[name]["annulus_mean_mm"] < 0.15
        assert err < 1.0
        # close to the fit with the rims inferred (p95 0.09-0.14 mm; 0.6-0.9 mm when the arcs
        # ran on along the commissural edges, which also lie near the ring)
        assert leaf.quality["reconstruction_p95_mm"] < 0.35
        assert per_leaf[name]["thickness_rms_mm"] < 0.05
        assert 0.5 < leaf.quality["given_annulus_distance_mm"] < 1.6
    with pytest.raises(mg.MeshError, match="given annulus curve"):
        mg.analyze(ph.leaflets, CHART, annulus_curve=ring + 8.0 * truth.frame[:, 2])
    with pytest.raises(mg.InputError, match="spans"):
        mg.analyze(ph.leaflets, CHART, annulus_curve=10.0 * ring)
    with pytest.raises(mg.InputError, match=r"\(n, 3\)"):
        mg.analyze(ph.leaflets, CHART, annulus_curve=ring[:, :2])


def test_point_data_attributes_of_leaflets_given_apart():
    """A scalar array on each leaflet's input mesh (here a known smooth field of position)
    is modelled over the leaflet's chart and carried by its medial surface."""
    ph = make_closed_phantom(noise_mm=0.05, transform="random", seed=5, **resolution_for(5000))
    frame, centre = ph.truth.frame, ph.truth.centre

    def field(p):  # mm-scale, smooth over the valve: height in the valve frame plus a tilt
        local = (p - centre) @ frame
        return local[:, 2] + 0.1 * local[:, 0]

    meshes = {}
    for name, m in ph.leaflets.items():
        m = m.copy()
        m.point_data["probe"] = field(m.points)
        meshes[name] = m
    model = mg.analyze(meshes, CHART, point_data_attributes=["probe"])
    for name in meshes:
        medial = model.surfaces()[f"{name}/medial"]
        err = medial.point_data["probe"] - field(medial.points)
        inner = medial.point_data["rim"] == 0
        print(f"{name}: attribute error rms {np.sqrt(np.mean(err[inner] ** 2)):.3f} (field range "
              f"{np.ptp(field(medial.points)):.1f}), distances {model.stage_reports[f'attributes/{name}']}")
        # The sides lie half a thickness off the medial surface, where the field differs by
        # up to its gradient (1.005 per mm) times that; the fit averages the two sides. About
        # 0.1 rms measured, under 1% of the field's range.
        assert np.sqrt(np.mean(err[inner] ** 2)) < 0.15
    again = model.surfaces(level=0.99)["medial"].point_data["probe"]
    assert np.isfinite(again).all()
    with pytest.raises(mg.InputError, match="not on leaflet"):
        mg.analyze(ph.leaflets, CHART, point_data_attributes=["absent"])
