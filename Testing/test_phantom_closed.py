"""The closed-valve phantom family against its own construction's truth."""

from dataclasses import replace

import numpy as np
import pytest

from MitralGeomLib.errors import InputError
from MitralGeomLib.measures import join_arcs, polyline_length
from MitralGeomLib.phantom_closed import (
    ATRIAL,
    CAP,
    VENTRICULAR,
    ClosedValveShape,
    closed_phantom_family,
    closed_phantom_labelmap,
    make_closed_phantom,
    resolution_for,
)

FAMILY = dict(closed_phantom_family())
COARSE = resolution_for(2000)
FINE = resolution_for(50000)


def signed_distance(mesh, points):
    """Signed distance (mm) of points to a closed outward surface: negative inside."""
    from vtkmodules.util import numpy_support as ns
    from vtkmodules.vtkFiltersCore import vtkImplicitPolyDataDistance

    from MitralGeomLib.mesh import to_vtk

    f = vtkImplicitPolyDataDistance()
    f.SetInput(to_vtk(mesh))
    out = ns.numpy_to_vtk(np.zeros(len(points)), deep=True)
    f.FunctionValue(ns.numpy_to_vtk(np.ascontiguousarray(points, float), deep=True), out)
    return ns.vtk_to_numpy(out).copy()


@pytest.fixture(scope="module")
def coarse():
    return {name: make_closed_phantom(shape, **COARSE) for name, shape in FAMILY.items()}


@pytest.fixture(scope="module")
def fine():
    return {name: make_closed_phantom(FAMILY[name], **FINE) for name in ("default", "three_leaflet")}


def test_family_spans_the_requested_variety():
    names = set(FAMILY)
    assert {"small", "large", "flat_saddle", "high_saddle", "short_coaptation", "tall_coaptation",
            "symmetric", "asymmetric", "billowing", "three_leaflet", "partly_open", "open"} <= names
    widths = [s.commissural_diameter_mm for s in FAMILY.values()]
    assert min(widths) <= 27 and max(widths) >= 39
    assert {s.closure for s in FAMILY.values()} == {1.0, 0.5, 0.0}
    assert {s.n_leaflets for s in FAMILY.values()} == {2, 3}
    assert FAMILY["flat_saddle"].saddle_height_mm == 0 and FAMILY["high_saddle"].saddle_height_mm >= 7


@pytest.mark.parametrize("name", list(FAMILY))
def test_every_leaflet_is_a_clean_closed_genus0_solid(coarse, name):
    ph = coarse[name]
    assert tuple(ph.leaflets) == ph.truth.names == ph.shape.leaflet_names()
    for leaflet, m in ph.leaflets.items():
        m.validate()
        assert m.is_closed() and len(m.non_manifold_edges()) == 0
        directed = m.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
        assert len(np.unique(directed, axis=0)) == len(directed)  # consistently oriented
        assert m.signed_volume() > 0
        assert m.genus() == 0
        p = m.points[m.faces]
        edges = np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2)
        quality = 4 * np.sqrt(3) * m.face_areas() / (edges ** 2).sum(1)  # 1 for equilateral
        assert m.face_areas().min() > 1e-3 and quality.min() > 0.05, leaflet


@pytest.mark.parametrize("name", ["default", "three_leaflet", "open"])
def test_mesh_vertices_are_the_truth_sides(coarse, name):
    for leaflet, m in coarse[name].leaflets.items():
        tr = coarse[name].truth.leaflets[leaflet]
        assert len(tr.vertex_s) == len(tr.vertex_t) == len(tr.vertex_region) == m.n_points
        assert len(tr.face_region) == m.n_faces
        for region, side in ((ATRIAL, tr.atrial), (VENTRICULAR, tr.ventricular)):
            sel = tr.vertex_region == region
            assert np.allclose(m.points[sel], side(tr.vertex_s[sel], tr.vertex_t[sel]), atol=1e-9)
        # the sides are T apart along N, and the cap is a half circle of radius T/2 round the rim
        s, t = tr.vertex_s[tr.vertex_region == ATRIAL], tr.vertex_t[tr.vertex_region == ATRIAL]
        gap = np.linalg.norm(tr.atrial(s, t) - tr.ventricular(s, t), axis=1)
        assert np.allclose(gap, tr.thickness(s, t), rtol=1e-12)
        cap = tr.vertex_region == CAP
        r = np.linalg.norm(m.points[cap] - tr.mid_sheet(tr.vertex_s[cap], tr.vertex_t[cap]), axis=1)
        assert np.allclose(r, 0.5 * tr.thickness(tr.vertex_s[cap], tr.vertex_t[cap]), rtol=1e-9)
        assert np.all((tr.vertex_s[cap] == 0) | (tr.vertex_s[cap] == 1) | (tr.vertex_t[cap] == 0)
                      | (tr.vertex_t[cap] == 1))


def test_nearest_other_side_is_one_thickness_away(fine):
    """On a fine mesh the nearest point of the other side is T away to ~1e-3: a few 1e-4
    typically (facets), up to ~2e-3 where the thickness changes fastest, at the short
    commissural edges, and the sides are not quite parallel."""
    rng = np.random.default_rng(0)
    for ph in fine.values():
        for leaflet, m in ph.leaflets.items():
            tr = ph.truth.leaflets[leaflet]
            for here, there in ((ATRIAL, VENTRICULAR), (VENTRICULAR, ATRIAL)):
                other, _ = m.submesh(tr.face_region == there)
                sel = np.flatnonzero(tr.vertex_region == here)
                # every vertex near the commissures, where the error peaks; a sample elsewhere
                ends = (tr.vertex_t[sel] < 0.05) | (tr.vertex_t[sel] > 0.95)
                sel = np.r_[sel[ends], rng.choice(sel[~ends], 2000, replace=False)]
                d = np.abs(signed_distance(other, m.points[sel]))
                rel = np.abs(d / tr.thickness(tr.vertex_s[sel], tr.vertex_t[sel]) - 1)
                assert np.median(rel) < 6e-4 and np.percentile(rel, 95) < 1.5e-3 and rel.max() < 3e-3, leaflet


def smallest_gap(a, b, reach=3.0):
    """Smallest signed distance (mm) of either mesh's vertices to the other closed mesh:
    negative where they cross. Only vertices within ``reach`` of the other's are measured
    (a vertex inside a leaflet is within about T/2 + an edge of one of its vertices)."""
    from scipy.spatial import cKDTree

    best = np.inf
    for one, other in ((a, b), (b, a)):
        near = cKDTree(other.points).query(one.points, distance_upper_bound=reach)[0] < reach
        if near.any():
            best = min(best, float(signed_distance(other, one.points[near]).min()))
    return best


def test_neighbours_touch_when_closed_and_part_when_open(coarse):
    def gaps(ph):
        return np.array([smallest_gap(ph.leaflets[a], ph.leaflets[b]) for a, b in ph.truth.neighbours])

    # edges of ~0.5 mm: facets of the curved contact surface stay well below 0.02 mm deep
    medium = resolution_for(8000)
    for name in ("default", "three_leaflet", "small", "large", "asymmetric", "tall_coaptation", "billowing"):
        g = gaps(make_closed_phantom(FAMILY[name], **medium))
        assert np.all(g > -0.02) and np.all(g < 0.05), name  # touching, never crossing
    shape = FAMILY["partly_open"]
    assert np.all(gaps(coarse["partly_open"]) > 1.9 * (1 - shape.closure) * shape.open_gap_mm)
    assert np.all(gaps(coarse["open"]) > 1.0)


def test_a_central_gap_parts_the_bands_over_the_middle():
    """central_gap_mm: the bands that far apart over the middle half of t, touching within
    a fifth of either commissure; no coaptation height in the gap; refused with three
    leaflets."""
    ph = make_closed_phantom(replace(FAMILY["default"], central_gap_mm=0.6), **COARSE)
    ant, post = ph.truth.leaflets["anterior"], ph.truth.leaflets["posterior"]
    for t, want in ((np.linspace(0.3, 0.7, 9), 0.6), (np.linspace(0.02, 0.18, 9), 0.0)):
        s = ant.band_start(t)[None, :] + np.linspace(0.1, 0.9, 5)[:, None] * (1 - ant.band_start(t)[None, :])
        d = signed_distance(ph.leaflets["posterior"], ant.atrial(s, np.broadcast_to(t, s.shape)).reshape(-1, 3))
        assert np.allclose(d, want, atol=0.02), (want, d.min(), d.max())
    assert np.all(ant.coaptation_height(np.linspace(0.3, 0.7, 9)) == 0)
    assert np.allclose(post.coaptation_height(np.r_[0.0, 0.1, 0.9]), post.band_height(np.r_[0.0, 0.1, 0.9]))
    with pytest.raises(InputError, match="central_gap_mm"):
        replace(FAMILY["three_leaflet"], central_gap_mm=0.6).validate()


def test_a_commissural_gap_parts_the_bands_by_the_first_commissure():
    """commissural_gap_mm over commissural_gap_length_mm: the bands that far apart along
    the last 5 mm (along the coaptation line's chord) before the first commissure, on both
    leaflets (which run the line opposite ways), touching from 2 mm past that on (to
    0.03 mm: the coarse meshes' facets); no coaptation height over the gap; refused with
    three leaflets, when the gap and its opening run over more than half the coaptation
    line, and with one of the two 0."""
    ph = make_closed_phantom(replace(FAMILY["default"], commissural_gap_mm=1.0, commissural_gap_length_mm=5.0),
                             **COARSE)
    first = ph.shape.ring(ph.shape.commissures()[0])
    t = np.linspace(0.0, 1.0, 400)
    for name, other in (("anterior", "posterior"), ("posterior", "anterior")):
        leaf = ph.truth.leaflets[name]
        top = ph.truth.to_valve(leaf.atrial(leaf.band_start(t), t))
        ends = top[[0, -1], :2]
        near, far = sorted(ends, key=lambda e: np.linalg.norm(e - first[:2]))
        chord = (far - near) / np.linalg.norm(far - near)
        along = (top[:, :2] - near) @ chord  # mm from the first commissure's end of the line
        for sel, want in ((along < 4.5, 1.0), ((along > 7.5) & (along < 12.0), 0.0)):
            ts = t[sel]
            s = leaf.band_start(ts)[None, :] + np.linspace(0.1, 0.9, 5)[:, None] * (1 - leaf.band_start(ts)[None, :])
            d = signed_distance(ph.leaflets[other], leaf.atrial(s, np.broadcast_to(ts, s.shape)).reshape(-1, 3))
            assert np.allclose(d, want, atol=0.03), (name, want, d.min(), d.max())
        assert np.all(leaf.coaptation_height(t[along < 6.9]) == 0)
        assert np.allclose(leaf.coaptation_height(t[along > 7.1]), leaf.band_height(t[along > 7.1]))
    with pytest.raises(InputError, match="commissural_gap_mm"):
        replace(FAMILY["three_leaflet"], commissural_gap_mm=1.0, commissural_gap_length_mm=5.0).validate()
    with pytest.raises(InputError, match="commissural_gap_length_mm"):  # the line is 27 mm long
        replace(FAMILY["default"], commissural_gap_mm=1.0, commissural_gap_length_mm=12.0).validate()
    replace(FAMILY["default"], commissural_gap_mm=1.0, commissural_gap_length_mm=11.5).validate()
    for gap, length in ((1.0, 0.0), (0.0, 5.0)):
        with pytest.raises(InputError, match="both be 0"):
            replace(FAMILY["default"], commissural_gap_mm=gap, commissural_gap_length_mm=length).validate()


def test_coaptation_band_is_shared_and_tapers(fine):
    ph = fine["default"]
    ant, post = (ph.truth.leaflets[n] for n in ("anterior", "posterior"))
    shape = ph.shape
    t = np.linspace(0.05, 0.95, 19)
    h = ant.coaptation_height(t)
    assert np.isclose(ant.coaptation_height(0.5)[0], shape.coaptation_height_mm)
    assert np.isclose(ant.coaptation_height(0.0)[0], shape.commissure_coaptation_mm)
    assert h.max() <= shape.coaptation_height_mm + 1e-9 and np.all(h > 0)
    # points of the anterior's atrial side in the band lie on the posterior's atrial side
    s = ant.band_start(t) + 0.5 * (1 - ant.band_start(t))
    band = ant.atrial(s, t)
    assert np.all(np.abs(signed_distance(ph.leaflets["posterior"], band)) < 0.01)
    assert np.allclose(ph.truth.coaptation_height("posterior", t), post.band_height(t))
    # closure < 1: no contact, so no coaptation
    assert np.all(make_closed_phantom(FAMILY["partly_open"], **COARSE).truth.coaptation_height("anterior", t) == 0)


@pytest.mark.parametrize("name", [n for n, s in FAMILY.items() if s.closure == 1.0])
def test_the_sheet_folds_at_the_coaptation(coarse, name):
    for tr in coarse[name].truth.leaflets.values():
        for t, least in ((0.3, 70), (0.5, 80), (0.7, 70)):
            # the body's normal turns away from the band's by more than 80 deg at the valve's
            # middle (less towards the commissures of a high saddle, whose slope tilts the
            # body): a real fold, no single projection sees the sheet one to one
            body = tr.normal(np.linspace(0.0, tr.band_start(t)[0], 40), t)
            turn = np.degrees(np.arccos(np.clip(body @ tr.normal(1.0, t), -1, 1)))
            assert turn.max() > least, t
            # in the band the sheet hangs vertically, its atrial side facing the neighbour
            s = np.linspace(tr.band_start(t)[0], 1.0, 5)
            assert np.all(np.abs(tr.normal(s, t) @ coarse[name].truth.atrial_direction) < 0.05)
        assert tr.normal(0.1, 0.5) @ coarse[name].truth.atrial_direction > 0.5  # atrial side up on the body


@pytest.mark.parametrize("name", ["default", "three_leaflet", "asymmetric", "open"])
def test_commissures_of_neighbours_meet(coarse, name):
    ph = coarse[name]
    shape = ph.shape
    tmax = shape.thickness_mm + shape.thickness_edge_mm + shape.thickness_belly_mm
    gap = 2 * (1 - shape.closure) * shape.open_gap_mm
    for a, b in ph.truth.neighbours:
        ca, cb = ph.truth.leaflets[a].commissures, ph.truth.leaflets[b].commissures
        d = np.linalg.norm(ca[:, None] - cb[None], axis=2)
        # annulus arc ends: each T/2 (+ the opening) from the line between the leaflets, a
        # little more apart where the ring crosses that line obliquely and slopes
        assert shape.thickness_mm + gap - 1e-6 <= d.min() <= 1.1 * (shape.thickness_mm + gap)
        fa, fb = ph.truth.leaflets[a].free_edge(50), ph.truth.leaflets[b].free_edge(50)
        ends = np.linalg.norm(np.stack([fa[0], fa[-1]])[:, None] - np.stack([fb[0], fb[-1]])[None], axis=2)
        assert ends.min() <= tmax + gap + 2 * (1 - shape.closure) * shape.open_edge_mm + 1e-6
    for tr in ph.truth.leaflets.values():
        # a real commissural edge: the leaflet's t = 0 / 1 ends do not collapse
        edge = tr.mid_sheet(np.linspace(0, 1, 50), 0.0)
        assert polyline_length(edge, closed=False) > 3.0


def test_contact_columns_follow_the_neighbours_own_surface(fine):
    """Where a leaflet's band lies within a tolerance of its neighbour, from the
    construction, checked against the neighbour's mesh (VTK's distance to it): two
    leaflets touch over the whole band; with three each pair over the arm it shares,
    from its commissure to where the arms round off at the Y's centre, further the larger
    the tolerance; an open valve nowhere."""
    tr = fine["default"].truth
    assert len(tr.contact_columns("anterior", "posterior", 0.3)) == 2000
    with pytest.raises(InputError, match="not neighbours"):
        tr.contact_columns("anterior", "anterior", 0.3)
    assert len(make_closed_phantom(FAMILY["partly_open"], **COARSE).truth.contact_columns(
        "anterior", "posterior", 0.3)) == 0
    ph = fine["three_leaflet"]
    tr = ph.truth
    tol = 0.3
    for a, b in tr.neighbours:
        for first, second in ((a, b), (b, a)):
            leaf = tr.leaflets[first]
            t = tr.contact_columns(first, second, tol)
            step = 1.0 / 1999
            assert len(t) > 500 and np.all(np.diff(t) < 1.5 * step), (first, second)  # one run
            # from the commissure the arm runs from (t = 0 or 1) towards the centre
            from_start = t[0] == 0.0
            assert from_start or t[-1] == 1.0
            inner = t[-1] if from_start else t[0]
            beyond = inner + (0.01 if from_start else -0.01)  # a little towards the centre

            def gap(tt, leaf=leaf, other=ph.leaflets[second]):
                sb = leaf.band_start(tt)[0]
                band = leaf.atrial(sb + np.linspace(0, 1, 12) * (1 - sb), np.full(12, tt))
                return np.abs(signed_distance(other, band)).min()

            # the mesh's facets lie within 0.01 mm of the construction
            assert gap(inner) <= tol + 0.01 and gap(beyond) > tol - 0.01, (first, second)
            assert gap(t[len(t) // 2]) < 0.01
            wider = tr.contact_columns(first, second, 2 * tol)
            assert len(wider) > len(t) and set(t) <= set(wider)


def test_three_leaflets_meet_in_a_y(coarse):
    ph = coarse["three_leaflet"]
    assert ph.truth.names == ("anterior", "septal", "posterior")
    assert len(ph.truth.neighbours) == 3
    centre = np.array([0.0, -ph.shape.coaptation_offset_mm, 0.0])
    for tr in ph.truth.leaflets.values():
        edge = ph.truth.to_valve(tr.free_edge(200))
        assert np.linalg.norm(edge[:, :2] - centre[:2], axis=1).min() < 3.0  # reaches the centre
        assert np.linalg.norm(edge[[0, -1], :2] - centre[:2], axis=1).min() > 8.0  # ends at the commissures


def test_ring_measurements_match_the_formula():
    # plain ellipse: Ramanujan's perimeter, the diameters, zero height
    flat = make_closed_phantom(ClosedValveShape(saddle_height_mm=0.0, asymmetry=0.0), **COARSE)
    m = flat.truth.ring_measurements()
    a, b = 16.0, 13.0
    h = ((a - b) / (a + b)) ** 2
    ramanujan = np.pi * (a + b) * (1 + 3 * h / (10 + np.sqrt(4 - 3 * h)))
    assert m["Annulus circumference (3D)"] == pytest.approx(ramanujan, rel=1e-5)
    assert m["AL-PM distance"] == pytest.approx(32.0, abs=1e-3)
    assert m["A-P distance"] == pytest.approx(26.0, abs=1e-3)
    assert m["Annulus area (2D)"] == pytest.approx(np.pi * a * b, rel=1e-4)
    assert m["Annulus height"] == pytest.approx(0.0, abs=1e-9)
    # the default saddle, D-shaped: finite, its height and diameters as asked; the saddle
    # adds a little length to the plane perimeter
    ph = make_closed_phantom(**COARSE)
    m = ph.truth.ring_measurements()
    assert all(np.isfinite(v) for v in m.values())
    assert m["Annulus height"] == pytest.approx(ph.shape.saddle_height_mm, rel=0.03)  # plane tilts a little
    assert m["AL-PM distance"] == pytest.approx(32.0, rel=0.01)  # taken in the ring's tilted plane
    assert m["A-P distance"] == pytest.approx(26.0, rel=0.01)
    assert 1.0 < m["Annulus circumference (3D)"] / ramanujan < 1.03
    # the leaflets' annulus arcs, joined across the commissures, give back the ring
    arcs = [tr.annulus_arc(300) for tr in ph.truth.leaflets.values()]
    ring = join_arcs(arcs)
    assert ring is not None
    assert polyline_length(ring) == pytest.approx(m["Annulus circumference (3D)"], rel=5e-3)


def test_rigid_motion_moves_truth_and_mesh_together():
    still = make_closed_phantom(**COARSE)
    moved = make_closed_phantom(transform="random", seed=4, **COARSE)
    R, t = moved.truth.rotation, moved.truth.translation
    assert np.allclose(R @ R.T, np.eye(3)) and not np.allclose(R, np.eye(3))
    assert np.allclose(moved.truth.frame, R) and np.allclose(moved.truth.centre, t)
    assert np.allclose(moved.truth.atrial_direction, R[:, 2])
    for name in still.leaflets:
        assert np.allclose(moved.leaflets[name].points, still.leaflets[name].points @ R.T + t)
        a, b = still.truth.leaflets[name], moved.truth.leaflets[name]
        s, tt = np.meshgrid(np.linspace(0, 1, 7), np.linspace(0, 1, 9))
        assert np.allclose(b.mid_sheet(s, tt), a.mid_sheet(s, tt) @ R.T + t)
        assert np.allclose(b.normal(s, tt), a.normal(s, tt) @ R.T)
        assert np.allclose(b.thickness(s, tt), a.thickness(s, tt))
        assert np.allclose(b.commissures, a.commissures @ R.T + t)
        assert np.allclose(moved.truth.to_valve(b.free_edge(20)), a.free_edge(20))
    assert np.allclose(moved.truth.annulus_ring(64), still.truth.annulus_ring(64) @ R.T + t)
    ms, mm = still.truth.ring_measurements(), moved.truth.ring_measurements()
    for key in ms:
        assert mm[key] == pytest.approx(ms[key], rel=1e-6, abs=1e-6), key
    given = make_closed_phantom(transform=(R, t), **COARSE)
    assert np.allclose(given.leaflets["anterior"].points, moved.leaflets["anterior"].points)


def test_noise_is_seeded_and_leaves_the_truth_alone():
    clean = make_closed_phantom(**COARSE)
    a = make_closed_phantom(noise_mm=0.1, seed=1, **COARSE)
    b = make_closed_phantom(noise_mm=0.1, seed=1, **COARSE)
    d = a.leaflets["anterior"].points - clean.leaflets["anterior"].points
    assert np.allclose(a.leaflets["anterior"].points, b.leaflets["anterior"].points)
    assert d.std() == pytest.approx(0.1, rel=0.1)
    assert np.allclose(a.truth.leaflets["anterior"].mid_sheet(0.5, 0.5),
                       clean.truth.leaflets["anterior"].mid_sheet(0.5, 0.5))
    assert a.truth.noise_mm == 0.1


def test_areas_and_volumes_agree_with_the_truth(fine):
    ph = fine["default"]
    for name, m in ph.leaflets.items():
        tr = ph.truth.leaflets[name]
        mid = m.submesh(tr.face_region == ATRIAL)[0]
        mid.points = tr.mid_sheet(tr.vertex_s[tr.vertex_region == ATRIAL], tr.vertex_t[tr.vertex_region == ATRIAL])
        assert mid.area() == pytest.approx(tr.area, rel=2e-3)
        # solid volume = integral of T over the mid-sheet + the caps round the rim, each a
        # half disc of radius T/2 drawn as n_cap chords
        k = 200
        c = (np.arange(k) + 0.5) / k
        s, t = np.meshgrid(c, c, indexing="ij")
        h = 1e-6
        ms = (tr.mid_sheet(s + h, t) - tr.mid_sheet(s - h, t)) / (2 * h)
        mt = (tr.mid_sheet(s, t + h) - tr.mid_sheet(s, t - h)) / (2 * h)
        body = float((tr.thickness(s, t) * np.linalg.norm(np.cross(ms, mt), axis=-1)).mean())
        u = np.linspace(0, 1, 400)
        rim = 0.0
        for ss, tt in ((0 * u, u), (0 * u + 1, u), (u, 0 * u), (u, 0 * u + 1)):
            seg = np.linalg.norm(np.diff(tr.mid_sheet(ss, tt), axis=0), axis=1)
            th = tr.thickness(ss, tt)
            n_cap = FINE["n_cap"]
            half_disc = 0.5 * n_cap * np.sin(np.pi / n_cap) * (0.25 * (th[1:] + th[:-1])) ** 2
            rim += float((half_disc * seg).sum())
        assert m.signed_volume() == pytest.approx(body + rim, rel=2e-3)


def test_label_map_on_one_grid(coarse):
    import SimpleITK as sitk

    for name in ("default", "three_leaflet"):
        ph = coarse[name]
        img, labels = closed_phantom_labelmap(ph, spacing=0.5)
        assert img.GetSpacing() == (0.5, 0.5, 0.5)
        assert img.GetPixelID() == sitk.sitkUInt8
        assert labels == {n: i + 1 for i, n in enumerate(ph.truth.names)}
        arr = sitk.GetArrayFromImage(img)
        assert set(np.unique(arr)) == {0, *labels.values()}
        for leaflet, value in labels.items():
            expected = ph.leaflets[leaflet].signed_volume() / 0.5 ** 3
            assert np.count_nonzero(arr == value) == pytest.approx(expected, rel=0.15), leaflet
        # every mesh lies inside the image
        lo = np.array(img.GetOrigin())
        hi = lo + 0.5 * (np.array(img.GetSize()) - 1)
        for m in ph.leaflets.values():
            assert np.all(m.points >= lo) and np.all(m.points <= hi)


def test_resolution_for_hits_the_triangle_budget():
    for target in (2000, 50000, 500000):
        r = resolution_for(target)
        count = 4 * (r["n_s"] - 1) * (r["n_t"] - 1) + 4 * r["n_cap"] * (r["n_s"] + r["n_t"] - 2)
        assert count == pytest.approx(target, rel=0.1)
    for target in (2000, 50000):
        ph = make_closed_phantom(**resolution_for(target))
        assert all(m.n_faces == pytest.approx(target, rel=0.1) for m in ph.leaflets.values())


@pytest.mark.parametrize("kwargs, match", [
    (dict(shape=ClosedValveShape(n_leaflets=4)), "n_leaflets"),
    (dict(shape=ClosedValveShape(closure=1.5)), "closure"),
    (dict(shape=ClosedValveShape(commissure_angles=(0.0, 1.0, 2.0))), "commissure_angles"),
    (dict(shape=ClosedValveShape(commissure_angles=(0.0, 0.3))), "40 deg"),
    (dict(shape=ClosedValveShape(thickness_edge_mm=-0.1)), "thickness"),
    (dict(shape=ClosedValveShape(names=("a", "a"))), "names"),
    (dict(shape=ClosedValveShape(asymmetry=0.7)), "asymmetry"),
    (dict(shape=ClosedValveShape(coaptation_height_mm=0.0)), "coaptation_height_mm"),
    (dict(shape=ClosedValveShape(coaptation_offset_mm=12.0)), "coaptation"),
    (dict(shape=ClosedValveShape(commissure_inset_mm=0.8, commissure_drop_mm=0.8, thickness_mm=1.6)), "bends"),
    (dict(shape=ClosedValveShape(coaptation_depth_mm=-6.0)), "below the annulus"),
    (dict(shape=ClosedValveShape(closure=0.0, open_gap_mm=6.0)), "opening"),
    (dict(n_cap=1), "n_cap"),
    (dict(n_s=2), "n_s"),
    (dict(noise_mm=-1.0), "noise_mm"),
    (dict(transform="spin"), "transform"),
    (dict(transform=(np.diag([1.0, 1.0, -1.0]), np.zeros(3))), "rotation"),
])
def test_bad_arguments_say_what_to_do(kwargs, match):
    with pytest.raises(InputError, match=match):
        make_closed_phantom(**kwargs)


def test_bad_helper_arguments():
    with pytest.raises(InputError, match="at least"):
        resolution_for(50)
    with pytest.raises(InputError, match="spacing"):
        closed_phantom_labelmap(make_closed_phantom(**COARSE), spacing=0.0)


def test_shapes_are_hashable_and_replaceable():
    shape = replace(ClosedValveShape(), billow_mm=2.0)
    assert hash(shape) != hash(ClosedValveShape())
    assert make_closed_phantom(shape, **COARSE).shape is shape
