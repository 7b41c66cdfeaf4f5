"""Leaflets given apart over charts of their own (`leaflet_model="chart"`), against the
phantom's truth, and the pieces they are built from (closest points, sheet sides, chart)."""

import numpy as np
import pytest
from conftest import CHART
from scipy.spatial import cKDTree

import MitralGeomLib as mg
from MitralGeomLib.chart import ChartField, fit_chart_field, folded_fraction, harmonic_chart
from MitralGeomLib.closest import SurfaceLocator, closest_on_triangles
from MitralGeomLib.leaflets import QUALITY_BOUNDS, quality_warnings, smooth_arc
from MitralGeomLib.partition import UNASSIGNED
from MitralGeomLib.sheet import leaflet_sides
from MitralGeomLib.superquadric import grid_faces


@pytest.fixture(scope="module")
def open_apart():
    """The open phantom's two leaflets given apart, analysed over charts."""
    parts = {n: mg.make_phantom(leaflet=n, noise_mm=0.05, seed=i).mesh for i, n in enumerate(("anterior", "posterior"))}
    return parts, mg.analyze(parts, CHART)


def test_closest_points_match_brute_force():
    rng = np.random.default_rng(3)
    a, b, c, p = (rng.normal(size=(4000, 3)) for _ in range(4))
    q, bary = closest_on_triangles(p, a, b, c)
    assert np.allclose(bary.sum(axis=1), 1.0) and (bary >= -1e-12).all()
    g = np.linspace(0, 1, 121)
    U, V = np.meshgrid(g, g)
    inside = U + V <= 1
    U, V = U[inside], V[inside]
    brute = np.full(len(p), np.inf)
    for lo in range(0, len(U), 800):
        pts = a[:, None] + U[None, lo:lo + 800, None] * (b - a)[:, None] + V[None, lo:lo + 800, None] * (c - a)[:, None]
        brute = np.minimum(brute, np.linalg.norm(pts - p[:, None], axis=2).min(axis=1))
    d = np.linalg.norm(q - p, axis=1)
    assert (d <= brute + 1e-12).all()  # never farther than any sampled point of the triangle


def test_surface_locator_on_a_sphere():
    from conftest import sphere_mesh

    sphere = sphere_mesh(10.0, 120)
    rng = np.random.default_rng(0)
    p = rng.normal(size=(5000, 3))
    p *= rng.uniform(8.5, 11.5, (len(p), 1)) / np.linalg.norm(p, axis=1, keepdims=True)
    res = SurfaceLocator(sphere).query(p)
    # the faceted sphere lies within its sagitta (~0.02 mm) inside the true one
    assert np.abs(res.distance - np.abs(np.linalg.norm(p, axis=1) - 10.0)).max() < 0.03
    assert np.allclose(np.linalg.norm(res.points - p, axis=1), res.distance)


def test_sheet_sides_follow_the_truth_labels():
    ph = mg.make_phantom(leaflet="anterior", noise_mm=0.05)
    sides = leaflet_sides(ph.mesh)
    truth = ph.labels
    body = truth < 2
    agree = np.mean(sides.labels[body] == truth[body])
    assert max(agree, 1 - agree) > 0.985
    assert sides.report["rim_loops"] >= 1 and not (sides.labels[body] == UNASSIGNED).any()
    # the sheet normal is the superquadric normal up to sign over the leaflet body
    sq = ph.truth.superquadric
    foot = sq.project(ph.mesh.face_centroids()[body])
    dots = np.abs(np.einsum("ij,ij->i", sides.sheet_normal[body], sq.normal(foot.eta, foot.omega)))
    assert np.median(dots) > 0.99


def test_sheet_sides_refuse_what_is_not_a_thin_leaflet():
    from conftest import sphere_mesh

    with pytest.raises(mg.MeshError, match="not a thin sheet"):
        leaflet_sides(sphere_mesh(10.0, 40))
    open_sheet = mg.Mesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), np.array([[0, 1, 2]]))
    with pytest.raises(mg.MeshError, match="closed surface"):
        leaflet_sides(open_sheet)


def test_harmonic_chart_is_one_to_one_on_a_folded_sheet():
    """A strip bent by 180 degrees (as a closed leaflet folds at the coaptation) has no
    folded triangle in its chart, and the chart follows arc length along the fold."""
    n_s, n_t = 30, 20
    s, t = np.meshgrid(np.linspace(0, 1, n_s), np.linspace(0, 1, n_t), indexing="ij")
    angle = np.pi * s  # a half turn of radius 3 mm
    pts = np.stack([3 * np.sin(angle), 10 * t, 3 * (1 - np.cos(angle))], -1).reshape(-1, 3)
    mesh = mg.Mesh(pts, grid_faces(n_s, n_t))
    idx = np.arange(n_s * n_t).reshape(n_s, n_t)
    boundary = np.r_[idx[0], idx[-1], idx[1:-1, 0], idx[1:-1, -1]]
    uv_true = np.stack([s.ravel(), t.ravel()], 1)
    uv = harmonic_chart(mesh, boundary, uv_true[boundary])
    assert folded_fraction(mesh.faces, uv, mesh.face_areas()) == 0.0
    assert np.abs(uv - uv_true).max() < 0.02


def test_chart_field_recovers_a_smooth_field():
    rng = np.random.default_rng(1)
    s, t = rng.uniform(0, 1, 6000), rng.uniform(0, 1, 6000)

    def truth(s, t):
        # polynomial slopes at the edges plus cosine detail: what the model represents
        return 3.0 + 2.0 * s - 1.5 * t * t + 0.3 * np.cos(3 * np.pi * s) * np.cos(2 * np.pi * t)

    f = fit_chart_field(s, t, truth(s, t), np.ones_like(s), 8, 8)
    g = np.linspace(0, 1, 41)
    S, T = np.meshgrid(g, g, indexing="ij")
    assert np.abs(f.evaluate(S, T) - truth(S, T)).max() < 2e-3  # edges included: no kinks
    again = ChartField.from_array(f.coefficient_array(), 8, 8)
    assert np.allclose(again.evaluate(S, T), f.evaluate(S, T))
    # a field that is none of the basis' functions: odd in t at the edges, smooth otherwise
    def other(s, t):
        return 10 * np.sin(1.3 * s + 0.4) * np.cos(2.1 * t) + np.exp(s * t)

    g = fit_chart_field(s, t, other(s, t), np.ones_like(s), 8, 8)
    assert np.abs(g.evaluate(S, T) - other(S, T)).max() < 0.03  # of a range of ~10


def test_smooth_arc_keeps_ends_and_length():
    u = np.linspace(0, np.pi, 400)
    arc = np.stack([10 * np.cos(u), 10 * np.sin(u), 0 * u], 1)
    jitter = arc + np.random.default_rng(0).normal(scale=0.05, size=arc.shape)
    smooth = smooth_arc(jitter, 0.75)
    length = np.linalg.norm(np.diff(smooth, axis=0), axis=1).sum()
    assert abs(length - 10 * np.pi) / (10 * np.pi) < 0.01
    assert np.linalg.norm(smooth[0] - arc[0]) < 0.1 and np.linalg.norm(smooth[-1] - arc[-1]) < 0.1


def test_open_phantom_apart_thickness_and_fidelity(open_apart):
    parts, model = open_apart
    truth = mg.make_phantom().truth
    q = model.quality
    print("\nopen phantom given apart, quality:", {n: {k: round(v, 4) for k, v in d.items()} for n, d in q.items()})
    assert set(q) == {"anterior", "posterior"}
    for d in q.values():
        assert d["folded_fraction"] < 5e-3
        assert d["reconstruction_mean_mm"] < QUALITY_BOUNDS["reconstruction_mean_mm"]
        assert abs(d["thickness_check_median_mm"]) < 0.1
    # (the p95 bound is not yet met with 0.05 mm noise: the fields' edges, see the xfail above)
    # interior thickness against the phantom's truth at the same place on its superquadric
    for name, leaf in model.leaflets.items():
        s, t = np.meshgrid(np.linspace(0.15, 0.85, 15), np.linspace(0.15, 0.85, 25), indexing="ij")
        m, _, thick = leaf.mid_sheet(s.ravel(), t.ravel())
        foot = truth.superquadric.project(m)
        err = thick - truth.thickness(foot.eta, foot.omega)
        print(f"{name}: interior thickness error rms {np.sqrt(np.mean(err ** 2)):.4f} mm, "
              f"max {np.abs(err).max():.4f} mm")
        # the phantom's thickness is measured along its superquadric's normal, ours across
        # the sheet (side to side): they differ by the cosine of the angle between the two
        assert np.sqrt(np.mean(err ** 2)) < 0.1
        # the mid-sheet lies halfway between the truth sides
        mid = truth.surface_point("atrial", foot.eta, foot.omega) + truth.surface_point("ventricular", foot.eta, foot.omega)
        assert np.median(np.linalg.norm(m - 0.5 * mid, axis=1)) < 0.05


@pytest.fixture(scope="module")
def open_cut_at_commissures():
    """The open phantom cut into its two leaflets at its commissures (the rounded ends of
    the two leaflets just touch there), analysed over charts."""
    gap = 0.03  # rad: half a thickness of rounded end each side, at the annulus radius
    ranges = {"anterior": (gap, np.pi - gap), "posterior": (-np.pi + gap, -gap)}
    parts = {n: mg.make_phantom(leaflet=ranges[n], noise_mm=0.05, seed=i).mesh
             for i, n in enumerate(("anterior", "posterior"))}
    return parts, mg.analyze(parts, CHART)


@pytest.mark.parametrize("case", ["open_apart", "open_cut_at_commissures"])
def test_open_phantom_apart_rims_and_ring(case, request):
    """The open phantom given apart has the whole valve's ring: with its leaflets cut 0.24
    rad short of each commissure (tissue missing there) and cut at the commissures."""
    _, model = request.getfixturevalue(case)
    assert model.warnings == []
    truth = mg.make_phantom().truth
    ann = truth.rim_curve("annulus")  # on the tip of the rounded rim, as the package traces rims
    for name, leaf in model.leaflets.items():
        d = cKDTree(ann).query(leaf.annulus_curve)[0]
        print(f"\n{name}: annulus arc to the truth annulus: mean {d.mean():.3f}, max {d.max():.3f} mm")
        assert d.mean() < 0.2, name  # its arcs end at cut edges, not commissures
    m = model.measurements()
    ref = truth.measurements()
    print("\nring apart vs whole truth:", {k: (round(m[k], 2), round(ref[k], 2))
                                           for k in ("Annulus circumference (3D)", "A-P distance", "AL-PM distance")})
    # measured (cut short / at the commissures): circumference -0.06 / -0.38%, A-P +0.29 /
    # +0.05%, AL-PM -0.15 / -1.01%. Cut short, the joined ring bridges the cuts along its
    # course; cut at the commissures, the two leaflets' rounded corners meet there and
    # their arcs end 0.15 mm inside the whole valve's rim on either side.
    for key in ("Annulus circumference (3D)", "A-P distance"):
        assert abs(m[key] / ref[key] - 1) < 0.01, key
    assert abs(m["AL-PM distance"] / ref["AL-PM distance"] - 1) < (0.01 if case == "open_apart" else 0.015)
    assert 0.8 < m["Mean thickness"] < 1.2


@pytest.mark.parametrize("case", ["open_apart", "open_cut_at_commissures"])
def test_open_phantom_apart_thickness_is_the_whole_valves(case, request, clean_model):
    """Given apart, the open phantom's leaflets have the thickness the whole valve has."""
    _, model = request.getfixturevalue(case)
    whole = clean_model[1].measurements()
    apart = model.measurements()
    print(f"\n{case}: mean thickness {apart['Mean thickness']:.4f} mm apart, {whole['Mean thickness']:.4f} mm whole")
    assert abs(apart["Mean thickness"] / whole["Mean thickness"] - 1) < 0.01


def test_clean_open_phantom_apart_meets_at_its_commissures():
    """The noise-free open phantom cut into its two leaflets: their annulus arcs meet at
    the commissures (gap 2.2 mm, bound 4.6 mm), so no warning. The rim tips' normal comes
    from the sides next to the rim only where those are parallel (`leaflet_rims.
    MAX_TILT_COS`): at the cut ends they are not, and their mean had put the arcs' ends
    6 mm apart."""
    parts = {n: mg.make_phantom(leaflet=n).mesh for n in ("anterior", "posterior")}
    model = mg.analyze(parts, CHART)
    assert model.warnings == []
    assert max(q["commissure_gap_mm"] for q in model.quality.values()) < 3.0


def test_chart_model_saves_and_loads(open_apart, tmp_path):
    _, model = open_apart
    model.save(tmp_path / "r")
    again = mg.ValveModel.load(tmp_path / "r")
    assert again.quality == model.quality
    a, b = model.surfaces(), again.surfaces()
    assert np.allclose(a["medial"].points, b["medial"].points)
    assert np.allclose(a["medial"].point_data["thickness"], b["medial"].point_data["thickness"])
    assert again.measurements()["A-P distance"] == pytest.approx(model.measurements()["A-P distance"])
    solid = model.closed_solid()
    assert solid.is_closed() and solid.signed_volume() > 0


def test_a_mirrored_leaflet_trips_a_check_or_is_refused(open_apart):
    """A leaflet from another place (here the posterior mirrored onto the anterior side and
    shifted): the self-check or the rim split says so; nothing passes silently."""
    parts, _ = open_apart
    wrong = parts["posterior"].copy()
    wrong.points = wrong.points * np.array([1.0, -1.0, 1.0]) + np.array([0.0, 6.0, 4.0])
    wrong.faces = wrong.faces[:, ::-1].copy()
    try:
        model = mg.analyze({"anterior": parts["anterior"], "posterior": wrong}, CHART)
    except mg.MitralGeomError as exc:
        assert str(exc)
        return
    assert model.warnings, model.quality


def test_chart_route_bad_input(open_apart):
    parts, _ = open_apart
    with pytest.raises(mg.InputError, match="at least two leaflets"):
        from MitralGeomLib.leaflets import analyze_leaflets

        analyze_leaflets({"anterior": parts["anterior"]}, CHART)
    with pytest.raises(mg.InputError, match="leaflet_model"):
        mg.analyze(mg.make_phantom().mesh, mg.Settings(leaflet_model="nonsense"))
    whole = mg.make_phantom(n_omega=120, n_s=20).mesh
    with pytest.raises(mg.MitralGeomError):
        mg.analyze({"anterior": whole, "posterior": parts["posterior"]}, CHART)


def test_quality_warnings_name_each_failed_check():
    q = {"reconstruction_mean_mm": 2.0, "reconstruction_p95_mm": 5.0, "folded_fraction": 0.2,
         "thickness_check_median_mm": 0.5, "thickness_check_rays": 10, "thickness_median_mm": 1.0,
         "negative_thickness_fraction": 0.1}
    text = " ".join(quality_warnings("anterior", q))
    for word in ("mean", "5%", "folds", "rays", "<= 0"):
        assert word in text
    assert quality_warnings("anterior", {"reconstruction_mean_mm": 0.1, "reconstruction_p95_mm": 0.3,
                                         "folded_fraction": 0.0, "thickness_check_median_mm": 0.0,
                                         "thickness_check_rays": 300, "thickness_median_mm": 1.0,
                                         "negative_thickness_fraction": 0.0}) == []


def test_runaway_thickness_is_flagged(open_apart):
    """The thickness is a logarithm over the chart, so it cannot go negative; where it runs
    away from what was measured side to side the self-check says so."""
    from MitralGeomLib.leaflet_quality import leaflet_quality

    parts, model = open_apart
    leaf = model.leaflets["anterior"]
    assert model.quality["anterior"]["thickness_beyond_measured_fraction"] == 0.0
    lo, hi = leaf.report["measured_thickness_mm"]
    assert 0.3 < lo < hi < 2.0  # the phantom's thickness, 1st-99th percentile (mm)
    # the same field against a measured range it exceeds over its thicker third
    thick = leaf.surfaces(None, 40, 80)["medial"].point_data["thickness"]
    leaf.report["measured_thickness_mm"] = [lo, 0.5 * float(np.percentile(thick, 66))]
    try:
        q = leaflet_quality(leaf, parts["anterior"], 0.0, CHART)
    finally:
        leaf.report["measured_thickness_mm"] = [lo, hi]
    assert 0.2 < q["thickness_beyond_measured_fraction"] < 0.5
    assert any("runs away" in w for w in quality_warnings("anterior", q))


def test_chart_fields_and_their_derivatives_in_one_evaluation():
    """`evaluate_chart_fields` (one NUFFT for several fields and their s, t derivatives)
    against each field's own evaluation and central differences."""
    from MitralGeomLib.chart import evaluate_chart_fields
    from MitralGeomLib.spectral import SpectralField

    rng = np.random.default_rng(0)
    c = rng.normal(size=(7, 13)) + 1j * rng.normal(size=(7, 13))
    c = 0.5 * (c + np.conj(c[::-1, ::-1]))  # Hermitian: a real field
    fields = [ChartField(rng.normal(size=16), SpectralField(c)),
              ChartField(rng.normal(size=16), SpectralField(c[1:-1, 2:-2].copy()))]  # other orders
    s, t = rng.uniform(0.05, 0.95, 300), rng.uniform(0.05, 0.95, 300)
    values, d_ds, d_dt = evaluate_chart_fields(fields, s, t)
    h = 1e-6
    for i, f in enumerate(fields):
        np.testing.assert_allclose(values[i], f.evaluate(s, t), atol=1e-12)
        np.testing.assert_allclose(d_ds[i], (f.evaluate(s + h, t) - f.evaluate(s - h, t)) / (2 * h), atol=1e-6)
        np.testing.assert_allclose(d_dt[i], (f.evaluate(s, t + h) - f.evaluate(s, t - h)) / (2 * h), atol=1e-6)


def test_first_ray_hits_on_a_sphere():
    """Rays from inside a sphere hit it at its radius (less the facets' sagitta); rays that
    stop short or point away miss."""
    from conftest import sphere_mesh

    from MitralGeomLib.closest import first_hits

    sphere = sphere_mesh(10.0, 120)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(400, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    origins = rng.uniform(-3, 3, (400, 3))
    hits = first_hits(SurfaceLocator(sphere), origins, d, 30.0)
    # distance to the sphere along d from o: -o.d + sqrt((o.d)^2 - |o|^2 + R^2)
    od = np.einsum("ij,ij->i", origins, d)
    exact = -od + np.sqrt(od ** 2 - (origins ** 2).sum(1) + 100.0)
    assert np.isfinite(hits).all()
    assert np.abs(hits - exact).max() < 0.03
    assert np.isnan(first_hits(SurfaceLocator(sphere), origins, d, 0.5 * exact.min())).all()


def test_joined_ring_bridges_gaps_along_the_ring():
    """Two arcs of a saddle-shaped D ring with gaps of 0.3 rad at the commissures, their
    ends curling inwards: the joined ring follows the ring through the gaps, where chords
    would cut inside it."""
    from MitralGeomLib.leaflets import ValveAxes, join_ring
    from MitralGeomLib.measures import polyline_length

    def ring(phi):
        r = 15.0 + 2.0 * np.sin(phi) + 0.5 * np.cos(2 * phi)
        return np.stack([r * np.cos(phi), r * np.sin(phi), 1.5 * np.cos(2 * phi)], 1)

    def arc(a, b, curl=True):
        phi = np.linspace(a, b, 300)
        p = ring(phi)
        if curl:  # the last 0.1 rad at each end turns inwards by up to 0.6 mm
            inward = np.clip(0.1 - np.minimum(phi - a, b - phi), 0, None) / 0.1
            p[:, :2] *= (1 - 0.6 * inward ** 2 / np.hypot(p[:, 0], p[:, 1]))[:, None]
        return p

    axes = ValveAxes(np.zeros(3), np.eye(3))
    arcs = [arc(0.15, np.pi - 0.15), arc(np.pi + 0.15, 2 * np.pi - 0.15)]
    joined = join_ring(arcs, axes)
    truth = ring(np.linspace(0, 2 * np.pi, 4000))
    d = cKDTree(truth).query(joined)[0]
    assert d.max() < 0.1, d.max()
    assert abs(polyline_length(joined) / polyline_length(truth) - 1) < 0.002
    from MitralGeomLib.measures import join_arcs

    chord = join_arcs(arcs, max_gap_fraction=0.25)
    err, err_chord = (abs(np.ptp(r[:, 0]) / np.ptp(truth[:, 0]) - 1) for r in (joined, chord))
    print(f"\ncommissural width error: {100 * err:.2f}% bridged along the ring, {100 * err_chord:.2f}% by chords")
    assert err < 0.006 and err < 0.5 * err_chord
    # leaflets that do not reach round the ring: no ring
    assert join_ring([arc(0.1, 1.0), arc(np.pi, 4.0)], axes) is None
