"""The clinical measurement suite against truth: analytic rings, the open phantom, the
closed-valve family, the Kaiser rings and papillary tips, the mvtool 3-D TEE sample, and
annulus curves given as Slicer markups."""

import json

import numpy as np
import pytest
from conftest import CHART, read_png, shipped_sample
from scipy.integrate import quad
from scipy.spatial import cKDTree

import MitralGeomLib as mg
from MitralGeomLib import markups
from MitralGeomLib.coaptation import coaptation_measurements, tenting_measurements
from MitralGeomLib.measures import UNITS, annulus_landmarks, resample_closed, ring_measurements, unit_of
from MitralGeomLib.mesh import Mesh
from MitralGeomLib.papillary import group_points, papillary_measurements
from MitralGeomLib.phantom import random_rotation
from MitralGeomLib.phantom_closed import closed_phantom_family, make_closed_phantom
from MitralGeomLib.report import coaptation_notes
from MitralGeomLib.superquadric import grid_faces

FAMILY = dict(closed_phantom_family())
HALVES, QUADRANTS = ("A", "P", "AL", "PM"), ("AAL", "PAL", "APM", "PPM")


def _kaiser(name: str, what: str):
    return shipped_sample(f"kaiser_annulus/kaiser_{name}_{what}_mm.csv")


# ------------------------------------------------------------------ analytic ring
def _saddle_ring(R=15.0, h=4.0, n=4000):
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([R * np.cos(phi), R * np.sin(phi), -0.5 * h * np.cos(2 * phi)], 1)


@pytest.mark.parametrize("h", [0.0, 4.0, 8.0])
def test_circular_saddle_ring_against_closed_forms(h):
    """A circular saddle ring (radius R, height h), moved rigidly: every ring metric
    against its closed form."""
    R = 15.0
    rng = np.random.default_rng(3)
    rot, shift = random_rotation(rng), rng.uniform(-30, 30, 3)
    ring = _saddle_ring(R, h) @ rot.T + shift
    got = ring_measurements(ring, frame=rot)
    length = quad(lambda p: np.sqrt(R ** 2 + (h * np.sin(2 * p)) ** 2), 0, 2 * np.pi)[0]
    k = h / (2 * R * R)  # the minimal surface: z = k (x^2 - y^2), harmonic, to O(k^4)
    area_3d = np.pi * R * R if h == 0 else np.pi / (6 * k * k) * ((1 + 4 * k * k * R * R) ** 1.5 - 1)
    # each half's least-squares plane: the smallest principal direction of its (y, z)
    # covariance, y = R sin(phi), z = -h/2 + h sin(phi)^2 for phi uniform in (0, pi)
    cov_yz = h * R / (3 * np.pi)
    var_y, var_z = R * R * (0.5 - 4 / np.pi ** 2), h * h / 8
    tilt = np.degrees(0.5 * np.arctan2(2 * cov_yz, var_y - var_z))
    truth = {"Annulus circumference (3D)": length, "Annulus area (2D)": np.pi * R * R, "Annulus area (3D)": area_3d,
             "A-P distance": 2 * R, "AL-PM distance": 2 * R, "Annulus height": h, "AHCWR": 100 * h / (2 * R),
             "Sphericity index (A-P / AL-PM)": 1.0, "Annulus height above": h / 2, "Annulus height below": h / 2,
             "Annulus bending angle (A-P)": 180 - 2 * tilt, "Annulus bending angle (AL-PM)": 180 + 2 * tilt,
             "Non-planar angle": np.degrees(2 * np.arctan2(R, h))}
    for m in HALVES:
        truth[f"{m}-X distance (2D)"] = R
        truth[f"{m}-X distance (3D)"] = np.hypot(R, h / 2)
        truth[f"Annulus area (2D, {m})"] = np.pi * R * R / 2
        truth[f"Annulus area (3D, {m})"] = area_3d / 2
    for m in QUADRANTS:
        truth[f"Annulus area (2D, {m})"] = np.pi * R * R / 4
        truth[f"Annulus area (3D, {m})"] = area_3d / 4
    assert set(truth) <= set(got)
    for key, want in truth.items():
        unit = UNITS[key]
        tol = 1.0 if unit == "deg" else (0.1 if unit == "mm" else 0.01 * abs(want) + 1e-9)
        assert abs(got[key] - want) <= max(tol, 0.01 * abs(want)), (key, got[key], want)


def _clip_polygon(poly, origin, normal):
    """Sutherland-Hodgman: the part of a 2-D polygon on the side ``normal`` points to."""
    out = []
    d = (poly - origin) @ normal
    for i in range(len(poly)):
        j = (i + 1) % len(poly)
        if d[i] >= 0:
            out.append(poly[i])
        if (d[i] >= 0) != (d[j] >= 0):
            out.append(poly[i] + d[i] / (d[i] - d[j]) * (poly[j] - poly[i]))
    return np.array(out)


def _shoelace(p):
    return 0.5 * abs(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))


def _direct_ring(ring, frame=None):
    """Annulus metrics computed directly on a ring: SVD plane, landmarks (the library's,
    checked elsewhere), polygon clipping, per-half plane fits."""
    even = resample_closed(ring, 720)
    c = even.mean(axis=0)
    _, _, vt = np.linalg.svd(even - c)
    n = vt[2]
    if frame is not None and n @ frame[:, 2] > 0:
        n = -n
    h = (even - c) @ n
    marks = annulus_landmarks(ring, frame)
    e1 = np.cross(n, [1.0, 0, 0]) if abs(n[0]) < 0.9 else np.cross(n, [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    flat = lambda p: np.array([(p - c) @ e1, (p - c) @ e2])  # noqa: E731
    A, P, AL, PM = (flat(marks[k]) for k in HALVES)
    # X: where A-P and AL-PM cross
    s = np.linalg.solve(np.array([P - A, AL - PM]).T, AL - A)
    X = A + s[0] * (P - A)
    perp = lambda v: np.array([-v[1], v[0]])  # noqa: E731
    to_a = perp(AL - PM) * np.sign(perp(AL - PM) @ (A - P))
    to_al = perp(A - P) * np.sign(perp(A - P) @ (AL - PM))
    poly = np.array([flat(p) for p in even])
    side = {"A": to_a, "P": -to_a, "AL": to_al, "PM": -to_al}
    out = {"Annulus height above": h.max(), "Annulus height below": -h.min(),
           "Sphericity index (A-P / AL-PM)": np.linalg.norm(A - P) / np.linalg.norm(AL - PM) if frame is None else
           np.linalg.norm(marks["A"] - marks["P"]) / np.linalg.norm(marks["AL"] - marks["PM"]),
           "Annulus area (2D)": _shoelace(poly)}
    for k in HALVES:
        out[f"Annulus area (2D, {k})"] = _shoelace(_clip_polygon(poly, X, side[k]))
        out[f"{k}-X distance (2D)"] = np.linalg.norm(flat(marks[k]) - X)
    for k in QUADRANTS:
        out[f"Annulus area (2D, {k})"] = _shoelace(_clip_polygon(_clip_polygon(poly, X, side[k[0]]), X, side[k[1:]]))
    return out


@pytest.mark.parametrize("name", ["normal_1", "hcm_d"])
def test_kaiser_rings_against_direct_computation(name):
    ring = markups.read_curve(_kaiser(name, "mitral_annulus_ring"))
    got = ring_measurements(ring)
    want = _direct_ring(ring)
    for key, v in want.items():
        assert abs(got[key] - v) <= max(0.01 * abs(v), 0.1 if "distance" in key or "height" in key else 0.5), \
            (key, got[key], v)
    # halves and quadrants tile the annulus
    assert sum(got[f"Annulus area (2D, {k})"] for k in QUADRANTS) == pytest.approx(got["Annulus area (2D)"], rel=2e-3)
    for mode in ("2D", "3D"):
        assert got[f"Annulus area ({mode}, A)"] + got[f"Annulus area ({mode}, P)"] == \
            pytest.approx(got[f"Annulus area ({mode})"], rel=2e-3)
    if name == "normal_1":  # planar: flat angles
        assert abs(got["Annulus bending angle (A-P)"] - 180) < 0.5 and abs(got["Non-planar angle"] - 180) < 0.5
        assert got["Annulus area (3D, A)"] == pytest.approx(got["Annulus area (2D, A)"], rel=1e-3)
    print(f"\n{name}:", {k: round(v, 2) for k, v in got.items()})


@pytest.mark.parametrize("shape", ["default", "asymmetric", "high_saddle"])
def test_closed_family_rings_against_direct_computation(shape):
    """The D-shaped saddle rings of the closed family, in their valve frame, against the
    direct computation."""
    tr = make_closed_phantom(FAMILY[shape], n_s=6, n_t=12, transform="random", seed=2).truth
    ring = tr.annulus_ring(3000)
    got = ring_measurements(ring, tr.frame)
    for key, v in _direct_ring(ring, tr.frame).items():
        assert abs(got[key] - v) <= max(0.01 * abs(v), 0.1), (key, got[key], v)
    assert got["Annulus bending angle (A-P)"] < 180 < got["Annulus bending angle (AL-PM)"]
    assert got["Non-planar angle"] < 180


def test_kaiser_papillary_tips():
    for name in ("normal_1", "hcm_d"):
        ring = markups.read_curve(_kaiser(name, "mitral_annulus_ring"))
        tips = markups.read_points(_kaiser(name, "papillary_tips"))
        assert len(tips) == 8
        marks = annulus_landmarks(ring)
        got = papillary_measurements(tips, ring, landmarks=marks)
        groups = group_points(tips, marks)
        assert set(groups) == {"AL", "PM"}
        # direct: the two clusters of four tips, each muscle's tip their mean
        pts = np.array(list(tips.values()))
        lab = np.linalg.norm(pts - groups["AL"]["tip"], axis=1) < np.linalg.norm(pts - groups["PM"]["tip"], axis=1)
        assert lab.sum() == 4
        al, pm = pts[lab].mean(axis=0), pts[~lab].mean(axis=0)
        assert got["antero-lateral-postero-medial tip distance"] == pytest.approx(np.linalg.norm(al - pm), abs=1e-9)
        c = resample_closed(ring, 720).mean(axis=0)
        _, _, vt = np.linalg.svd(resample_closed(ring, 720) - c)
        depth = abs((al - c) @ vt[2])
        assert got["antero-lateral tip depth below annulus plane"] == pytest.approx(depth, abs=1e-6)
        assert 15 < got["antero-lateral tip depth below annulus plane"] < 40
        assert got["antero-lateral tip-AL distance"] == pytest.approx(np.linalg.norm(al - marks["AL"]), abs=1e-9)
        print(f"\n{name}:", {k: round(v, 2) for k, v in got.items()})
    # SlicerHeart's papillary lines: base, tip, chord insertion
    n = np.array([0.0, 0.0, -1.0])
    ring = _saddle_ring(15.0, 0.0)
    pts = {"AL base": [-10.0, 0.0, -40.0], "AL tip": [-10.0, 0.0, -25.0], "AL chord": [-10.0, 5.0, -20.0],
           "PM base": [10.0, 0.0, -40.0], "PM tip": [10.0, 0.0, -28.0]}
    got = papillary_measurements(pts, ring, frame=np.eye(3))
    assert got["antero-lateral muscle length"] == pytest.approx(15.0)
    assert got["antero-lateral chordal length"] == pytest.approx(np.hypot(5, 5))
    d = np.array([0.0, 5.0, 5.0]) / np.hypot(5, 5)
    assert got["antero-lateral muscle angle (tip-chord to annulus-plane)"] == \
        pytest.approx(np.degrees(np.arccos(n @ d)) - 90)
    assert got["antero-lateral-postero-medial distance"] == pytest.approx(20.0)
    assert got["postero-medial tip depth below annulus plane"] == pytest.approx(28.0)


# ------------------------------------------------------------------ markups
def test_markups_round_trip_and_coordinate_systems(tmp_path):
    ring = _saddle_ring(14.0, 3.0, 90) + np.array([10.0, -20.0, 30.0])
    p = markups.write_curve(tmp_path / "annulus.mrk.json", ring)
    doc = json.loads(p.read_text(encoding="utf-8"))
    assert doc["markups"][0]["type"] == "ClosedCurve" and doc["markups"][0]["coordinateSystem"] == "LPS"
    assert np.allclose(markups.read_curve(p), ring)
    # RAS as Slicer writes by default: x and y flip
    doc["markups"][0]["coordinateSystem"] = "RAS"
    for cp in doc["markups"][0]["controlPoints"]:
        cp["position"] = [-cp["position"][0], -cp["position"][1], cp["position"][2]]
    (tmp_path / "ras.mrk.json").write_text(json.dumps(doc), encoding="utf-8")
    assert np.allclose(markups.read_curve(tmp_path / "ras.mrk.json"), ring)
    # Slicer's control-point table (label, r, a, s) and plain rows
    rows = "label,r,a,s,defined\n" + "".join(f"p{i},{-x},{-y},{z},1\n" for i, (x, y, z) in enumerate(ring))
    (tmp_path / "t.csv").write_text(rows, encoding="utf-8")
    assert np.allclose(markups.read_curve(tmp_path / "t.csv"), ring)
    (tmp_path / "plain.csv").write_text("".join(f"{x},{y},{z}\n" for x, y, z in ring), encoding="utf-8")
    assert np.allclose(markups.read_curve(tmp_path / "plain.csv"), ring)
    pts = {"AL tip": np.array([1.0, 2, 3]), "PM tip": np.array([4.0, 5, 6])}
    back = markups.read_points(markups.write_points(tmp_path / "pm.mrk.json", pts))
    assert set(back) == set(pts) and all(np.allclose(back[k], pts[k]) for k in pts)
    # Slicer's legacy point list, RAS by its header
    (tmp_path / "p.fcsv").write_text("# Markups fiducial file version = 4.11\n# CoordinateSystem = RAS\n"
                                     "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"
                                     "n_0,1.5,2.5,3.5,0,0,0,1,1,1,0,AL tip,,\nn_1,-4,5,6,0,0,0,1,1,1,0,PM tip,,\n", encoding="utf-8")
    fcsv = markups.read_points(tmp_path / "p.fcsv")
    assert np.allclose(fcsv["AL tip"], [-1.5, -2.5, 3.5]) and np.allclose(fcsv["PM tip"], [4.0, -5.0, 6.0])
    for bad, match in (("x,y\n1,2\n", "no x,y,z"), ("1,2,3\n4,x,6\n", "three numbers")):
        (tmp_path / "bad.csv").write_text(bad, encoding="utf-8")
        with pytest.raises(mg.InputError, match=match):
            markups.read_curve(tmp_path / "bad.csv")
    with pytest.raises(mg.InputError, match="no file"):
        markups.read_curve(tmp_path / "missing.mrk.json")
    # saved by a spreadsheet program as "CSV UTF-8" (a byte-order mark before the header) and
    # a .mrk.json with one: read as they are; a file in another encoding: refused, with what to do
    (tmp_path / "sheet.csv").write_text("# annulus, 0.5\u00b0 steps\nx,y,z\n" + "".join(f"{x},{y},{z}\n" for x, y, z in ring),
                                        encoding="utf-8-sig")
    assert np.allclose(markups.read_curve(tmp_path / "sheet.csv"), ring)
    (tmp_path / "bom.mrk.json").write_text(p.read_text(encoding="utf-8"), encoding="utf-8-sig")
    assert np.allclose(markups.read_curve(tmp_path / "bom.mrk.json"), ring)
    (tmp_path / "cp1252.csv").write_bytes((tmp_path / "sheet.csv").read_text(encoding="utf-8-sig").encode("cp1252"))
    with pytest.raises(mg.InputError, match="not UTF-8 text .*save it as UTF-8"):
        markups.read_curve(tmp_path / "cp1252.csv")


# ------------------------------------------------------------------ closed family, truth geometry
def _truth_sides(leaf, n_s=110, n_t=140):
    """The truth leaflet's sides and mid-sheet as chart-grid meshes (rows annulus to free edge)."""
    s, t = np.linspace(0, 1, n_s), np.linspace(0, 1, n_t)
    S, T = np.meshgrid(s, t, indexing="ij")
    f = grid_faces(n_s, n_t)
    out = {side: Mesh(fn(S, T).reshape(-1, 3), f) for side, fn in
           (("atrial", leaf.atrial), ("ventricular", leaf.ventricular), ("medial", leaf.mid_sheet))}
    out["medial"].point_data["thickness"] = leaf.thickness(S, T).ravel()
    return out, (n_s, n_t)


def _chart_sample(leaf, side, k=300):
    """Midpoint-rule samples of a truth side over the chart: (S, T, points, d/ds, d/dt)."""
    c = (np.arange(k) + 0.5) / k
    S, T = np.meshgrid(c, c, indexing="ij")
    h = 1e-5
    surf = getattr(leaf, side)
    return S, T, surf(S, T), (surf(S + h, T) - surf(S - h, T)) / (2 * h), (surf(S, T + h) - surf(S, T - h)) / (2 * h)


def _even(curve, step):
    """A polyline resampled at points ``step`` mm apart along it."""
    d = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))]
    u = np.linspace(0.0, d[-1], max(2, int(np.ceil(d[-1] / step)) + 1))
    return np.stack([np.interp(u, d, curve[:, k]) for k in range(3)], 1)


def _base_line_off(band, base):
    """Each point of a found base line (0.05 mm apart) to the band's true top (mm)."""
    return cKDTree(_even(band["base"], 0.01)).query(_even(base, 0.05))[0]


def _height_stats(h):
    """SlicerHeart's coaptation height statistics of heights ``h`` (mm), by the table's names."""
    return {"mean": h.mean(), "max": h.max(), "min": h.min(), **{f"{p}th percentile": np.percentile(h, p)
                                                                for p in (10, 25, 50, 75, 90)}}


def _band_truth(leaf, n=2000, t=None):
    """The coaptation band on the truth atrial side: base line (band top), margin line
    (free edge), SlicerHeart heights (from points evenly spaced along the base line to the
    closest point of the margin line), area, and the base line's points ("base", at the
    chart t); over chart t (one run, sorted), else all of it."""
    t = np.linspace(0, 1, n) if t is None else np.asarray(t, float)
    base, margin = leaf.atrial(leaf.band_start(t), t), leaf.atrial(np.ones(len(t)), t)
    length = lambda c: np.linalg.norm(np.diff(c, axis=0), axis=1).sum()  # noqa: E731
    heights = cKDTree(_even(margin, 0.01)).query(_even(base, 0.02))[0]
    S, T, _, Ps, Pt = _chart_sample(leaf, "atrial")
    band = (S >= leaf.band_start(T[0])[None, :]) & (T >= t[0]) & (T <= t[-1])
    area = np.where(band, np.linalg.norm(np.cross(Ps, Pt), axis=-1), 0.0).mean()
    return {"base line length": length(base), "margin line length": length(margin), "heights": heights,
            "area (3D)": area, "base": base}


def test_tenting_and_billow_against_the_flat_phantom():
    """Flat annulus (z = 0 in the valve frame): tenting / billow volume = the integral of
    the atrial sides' depth below / height above it over their plan (chart quadrature on
    the construction); heights from the construction: the coaptation band's top at the
    centre lies coaptation_depth_mm below the annulus (found as the deepest point of the
    coaptation base line, itself found from where the sides touch), the billow's top the
    atrial side's highest point."""
    shape = FAMILY["flat_saddle"]
    ph = make_closed_phantom(shape, n_s=60, n_t=120, transform="random", seed=4)
    tr = ph.truth
    # the notch where the leaflets meet: the coaptation base line, found from the sides
    sides, grids, lines = {}, {}, {}
    for name, leaf in tr.leaflets.items():
        sides[name], grids[name] = _truth_sides(leaf, 80, 100)
    coaptation_measurements(sides, grids, tr.neighbours, 0.05, lines)
    notch = np.vstack([line.notch for line in lines.values()])
    got = tenting_measurements(tr.annulus_ring(720), ph.leaflets, tr.frame, notch_points=notch)
    want = {}
    for name, leaf in tr.leaflets.items():
        S, T, P, Ps, Pt = _chart_sample(leaf, "atrial")
        z = tr.to_valve(P)[..., 2]
        dz_s, dz_t = Ps @ tr.frame, Pt @ tr.frame
        plan = np.abs(dz_s[..., 0] * dz_t[..., 1] - dz_s[..., 1] * dz_t[..., 0])
        body = S < leaf.band_start(T[0])[None, :]  # the band is vertical: no plan area
        want[f"Tenting volume - {name}"] = np.where(body, np.clip(-z, 0, None) * plan, 0.0).mean()
        want[f"Billow volume - {name}"] = np.where(body, np.clip(z, 0, None) * plan, 0.0).mean()
        want["Billow height"] = max(want.get("Billow height", 0.0), float(z[body].max()))
    want["Tenting volume"] = sum(want[f"Tenting volume - {n}"] for n in tr.names)
    want["Billow volume"] = sum(want[f"Billow volume - {n}"] for n in tr.names)
    want["Tenting height"] = shape.coaptation_depth_mm
    print("\nflat phantom:", {k: (round(got[k], 3), round(v, 3)) for k, v in want.items()})
    for key, v in want.items():
        if key.endswith(" height"):
            assert abs(got[key] - v) < 0.1, (key, got[key], v)
        elif " - " in key:  # which leaflet's blanket a grid cell is under, near where they meet
            assert abs(got[key] / v - 1) < 0.02, (key, got[key], v)
        else:
            assert abs(got[key] / v - 1) < 0.015, (key, got[key], v)


def _columns(js, base_z, margin_z, at_rim, step=0.25):
    """Touching columns as `coaptation._contact_columns` lists them (column, base point,
    margin point, gap, direction, across, at_rim, parting rate): column j at x = j * step
    mm, in the x-z plane."""
    return [(int(j), np.array([j * step, 0.0, bz]), np.array([j * step, 0.0, mz]), 0.0,
             np.array([0.0, 0.0, -1.0]), False, bool(r), 0.4)
            for j, bz, mz, r in zip(js, base_z, margin_z, at_rim, strict=True)]


def _lines_of(run):
    """A run's base and margin points ((K, 3) each), as `coaptation_pair` hands them on."""
    return np.array([f[1] for f in run]), np.array([f[2] for f in run])


def _carried_on(run, base, margin, rim, thick, **at_kw):
    """`coaptation._to_commissures` at the ends `coaptation._at_commissures` finds at a
    commissure (``at_kw``: its feature_mm, open_ends), as `coaptation_pair` calls them."""
    from MitralGeomLib.coaptation import _at_commissures, _to_commissures

    return _to_commissures(run, base, margin, rim, thick, _at_commissures(run, rim, thick, **at_kw))


def _flat_run(js):
    """A level contact over columns ``js`` (`_columns`), its base at z = 0, its margin at
    z = -2 on the rim."""
    return _columns(js, np.zeros(len(js)), np.full(len(js), -2.0), np.ones(len(js)))


def test_coaptation_lines_carried_on_to_the_commissures():
    """Lines ending by a chart's edge run on straight (on a straight band), less their
    unsure ends, to the plane through the corner; lines ending away from it are left as
    found; a contact stopping short of the rim keeps its margin; breaks join only where the
    bases stay within a thickness."""
    from MitralGeomLib.coaptation import _column_runs, _straight_on

    # a straight line whose last millimetre rises: dropped, the rest carried on to x = 12
    x = np.linspace(0.0, 10.0, 101)
    line = np.stack([x, 0 * x, np.where(x > 9.0, 0.5 * (x - 9.0), 0.0)], 1)
    got, added = _straight_on(line, np.array([12.0, 3.0, -1.0]), 1.5, 3.0)
    # (1.5 mm dropped along its 10.12 mm leaves it to x = 8.62: the last sample kept at 8.6)
    assert np.allclose(got[-1], [12.0, 0.0, 0.0]) and added == pytest.approx(3.4, abs=1e-9)
    assert np.abs(got[:, 2]).max() < 1e-12  # the risen end is gone
    same, none = _straight_on(line, np.array([5.0, 0.0, 0.0]), 0.0, 3.0)  # already past the plane
    assert same is line and none == 0.0

    # a chart 30 mm wide (121 columns, the rim at z = -3), leaflets 1 mm thick; the contact
    # over columns 2-118 (0.5 mm from each corner), its partings rising over the last 1.5 mm
    thick, js = 1.0, np.arange(2, 119)
    rim = np.stack([np.linspace(0.0, 30.0, 121), np.zeros(121), np.full(121, -3.0)], 1)
    x = 0.25 * js
    rise = np.clip(1.5 - np.minimum(x - 0.5, 29.5 - x), 0.0, None)
    short_by_the_end = np.ones(len(js), bool)
    short_by_the_end[-12:] = False  # the last 3 mm stop short of the rim
    for at_rim, trimmed in ((np.ones(len(js), bool), 0), (np.zeros(len(js), bool), 0), (short_by_the_end, 9)):
        run = _columns(js, rise, np.full(len(js), -2.0), at_rim)
        base, margin = _lines_of(run)
        b, m, carried, ends = _carried_on(run, base, margin, rim, thick)
        assert ends == ((True, True), (True, True))
        for got_line, z in ((b, 0.0), (m, -2.0)):
            assert got_line[0, 0] == pytest.approx(0.0) and got_line[-1, 0] == pytest.approx(30.0)
            assert np.allclose(got_line[:, 2], z)  # the risen partings are gone, and only they
        # two thicknesses of line dropped (the risen 1.5 mm are 2.1 mm of it): on from x = 2 and 28
        assert carried == pytest.approx(4.0, abs=1e-9)
        # the margin keeps its columns but those within two thicknesses of an end short of the rim
        assert len(m) == len(margin) - trimmed + 2
    # among columns reaching the rim, those within two thicknesses of an end that stop short
    # of it are dropped too (a margin zigzagging between the rim and the last touching row)
    zigzag = np.ones(len(js), bool)
    zigzag[[-2, -4, -7, 1, 3]] = False  # 0.25-1.5 mm from the ends
    zigzag[60] = False  # mid-chart: kept
    run = _columns(js, rise, np.where(zigzag, -2.0, -1.5), zigzag)  # those stop 0.5 mm higher
    base, margin = _lines_of(run)
    _, m, _, _ = _carried_on(run, base, margin, rim, thick)
    assert len(m) == len(margin) - 5 + 2 and np.sum(m[:, 2] == -1.5) == 1  # only the mid-chart one
    # a run ending 1.5 mm (one and a half thicknesses) from the chart's first column: carried on
    run = _flat_run(js[4:])
    base, margin = _lines_of(run)
    b, m, _, ends = _carried_on(run, base, margin, rim, thick)
    assert b[0, 0] == pytest.approx(0.0) and m[0, 0] == pytest.approx(0.0) and ends[0] == (True, True)
    # ... but not where another run lies between it and that column (`coaptation_pair`)
    b, m, _, ends = _carried_on(run, base, margin, rim, thick, open_ends=(False, True))
    assert np.allclose(b[0], base[0]) and np.allclose(m[0], margin[0])
    assert ends == ((False, False), (True, True))
    # a run ending 3.5 mm (three and a half thicknesses) from the chart's first column: left
    # as found there
    run = _flat_run(js[12:])
    base, margin = _lines_of(run)
    b, m, _, ends = _carried_on(run, base, margin, rim, thick)
    assert np.allclose(b[0], base[0]) and np.allclose(m[0], margin[0]) and b[-1, 0] == pytest.approx(30.0)
    assert ends[0] == (False, False) and ends[1] == (True, True)
    # a model resolving 1.5 mm features is unsure of its sides one feature further in: a run
    # ending 3 mm from that column carried on there, one ending 4.5 mm not
    for first, carried_on in ((10, True), (16, False)):
        run = _flat_run(js[first:])
        base, margin = _lines_of(run)
        b, m, _, ends = _carried_on(run, base, margin, rim, thick, feature_mm=1.5)
        assert ends[0] == (carried_on, carried_on) and ends[1] == (True, True)
        assert (b[0, 0] == pytest.approx(0.0)) if carried_on else np.allclose(b[0], base[0])
    # a missing column (bases 0.5 mm apart) joins; five missing (1.5 mm) split
    found = [f for f in _columns(js, 0 * js, 0 * js - 2.0, np.ones(len(js))) if f[0] not in (40, 80, 81, 82, 83, 84)]
    runs = _column_runs(found, thick)
    assert [(found[r[0]][0], found[r[-1]][0]) for r in runs] == [(2, 79), (85, 118)]


def _on_cylinder(radius: float, angles: np.ndarray, z: float) -> np.ndarray:
    """Points on the vertical cylinder of ``radius`` (mm) through the origin, tangent to
    the x axis there, at ``angles`` (rad) round it and height ``z``."""
    return np.stack([radius * np.sin(angles), radius * (1.0 - np.cos(angles)), np.full(len(angles), z)], 1)


def test_base_line_carried_on_along_a_curving_band():
    """Where the free edge curves towards the commissure the base line is carried on along
    the band, not off it on a straight line: a band on a cylinder of radius 10 mm, 2 mm
    high, its contact ending 0.5 mm from each corner; the base line carried on keeps to the
    cylinder and 2 mm above the margin, up to the plane the straight line stops at."""
    from MitralGeomLib.coaptation import _along_the_band, _straight_on

    R, thick = 10.0, 1.0
    angle = np.linspace(0.0, 3.0, 121)  # 30 mm of free edge, columns 0.25 mm apart
    rim, js = _on_cylinder(R, angle, -3.0), np.arange(2, 119)
    run = [(int(j), b, m, 0.0, np.array([0.0, 0.0, -1.0]), False, True)
           for j, b, m in zip(js, _on_cylinder(R, angle[js], 0.0), _on_cylinder(R, angle[js], -2.0), strict=True)]
    base, margin = _lines_of(run)
    b, m, carried, ends = _carried_on(run, base, margin, rim, thick)
    assert ends == ((True, True), (True, True))
    # on the cylinder and level (the margin's own straight last 0.5 mm, and the base line's
    # last 0.1-0.2 mm beyond the margin's end, keep to their tangent planes: 0.06 mm out)
    off = np.abs(np.hypot(b[:, 0], b[:, 1] - R) - R)
    assert np.abs(b[:, 2]).max() < 1e-4 and off[np.abs(angle[60] - np.arctan2(b[:, 0], R - b[:, 1])) < 1.4].max() < 1e-3
    assert off.max() < 0.07
    heights = cKDTree(_even(m, 0.005)).query(_even(b, 0.1))[0]
    assert np.abs(heights - 2.0).max() < 0.01
    # a straight line from two thicknesses in would have left the band by 0.8 mm at the corner
    straight, _ = _straight_on(base, rim[-1], 2.0 * thick, 4.0 * thick)
    assert np.hypot(straight[-1, 0], straight[-1, 1] - R) - R > 0.5
    # ... and it stops at that line's plane, across its direction through the corner
    u = (straight[-1] - straight[-2]) / np.linalg.norm(straight[-1] - straight[-2])
    assert (b[-1] - straight[-1]) @ u == pytest.approx(0.0, abs=1e-9)
    # which, for a line following the band, lies by the corner: the carried length is that
    # of the arc from the last base point kept to the corner, at both ends
    kept = np.arctan2(straight[-2, 0], R - straight[-2, 1])
    assert carried == pytest.approx(2.0 * R * (angle[-1] - kept), abs=0.1)
    # on tighter bends too (the band turning 20-30 deg over the stretch carried on): on the
    # band, and up to that plane (running on only a thickness past it, the line had
    # stopped up to 1 mm short)
    for radius, thick_mm in ((8.0, 1.5), (6.0, 1.5), (8.0, 2.0)):
        a = np.linspace(0.0, 30.0 / radius, 121)
        margin = _on_cylinder(radius, a, -1.0)
        line, _ = _straight_on(_on_cylinder(radius, a, 0.0)[:117], margin[-1], 2.0 * thick_mm, 4.0 * thick_mm)
        got = _along_the_band(line, margin, np.array([0.0, 0.0, 1.0]), 0.1, thick_mm)
        u = (line[-1] - line[-2]) / np.linalg.norm(line[-1] - line[-2])
        assert len(got) > len(line) and (got[-1] - line[-1]) @ u == pytest.approx(0.0, abs=1e-9), radius
        assert abs(np.hypot(got[-1, 0], got[-1, 1] - radius) - radius) < 1e-3, radius
    # a free edge that curls back by the last base point kept (a loop 0.8 mm round there):
    # carried on straight, as before, not along the loop
    x, loop = np.arange(0.0, 22.01, 0.25), np.linspace(0.0, 2.0 * np.pi, 40)
    on_x = lambda xs: np.stack([xs, 0 * xs, 0 * xs], 1)  # noqa: E731
    curl = np.vstack([on_x(x[x < 19.0]), np.stack([np.full(40, 19.0), 0.8 * np.sin(loop), 0.8 * (1.0 - np.cos(loop))], 1),
                      on_x(x[x > 19.0])])
    line, _ = _straight_on(np.stack([x, 0 * x, np.full(len(x), 2.0)], 1), np.array([22.0, 0.0, 0.0]), 1.5, 6.0)
    assert _along_the_band(line, curl, np.array([0.0, 0.0, 1.0]), 0.1, 1.5) is line


def _chart_layout_sides(leaf, n_s=150, n_t=120, band_mm=1.0, thinned=()):
    """The truth leaflet's sides laid out as a chart model's (`ChartLeaflet.surfaces`):
    columns a band in from the commissural edges, rows from the annulus to 0.3 band above
    the free edge, then a rim row on the tip of the rounded free edge, resampled along it
    by arclength at the columns' fractions from corner to corner (as the model resamples
    its traced rim, so by the commissures a column meets the rim off to one side). The
    columns ``thinned`` (indices) a tenth as thick: their sides stand off a neighbour."""
    from MitralGeomLib.leaflet_rims import arclength, at_fractions
    from MitralGeomLib.leaflets import grid_sides

    dense = np.linspace(0.0, 1.0, 4001)
    along_edge = arclength(leaf.mid_sheet(np.ones_like(dense), dense))
    t = np.linspace(*np.interp([band_mm, along_edge[-1] - band_mm], along_edge, dense), n_t)
    s_col = np.linspace(0.5, 1.0, 2001)
    along_col = arclength(leaf.mid_sheet(s_col, np.full_like(s_col, 0.5)))
    S, T = np.meshgrid(np.linspace(0.0, np.interp(along_col[-1] - 0.3 * band_mm, along_col, s_col), n_s), t,
                       indexing="ij")
    ones = np.ones_like(dense)
    tip = leaf.mid_sheet(ones, dense) + 0.5 * leaf.thickness(ones, dense)[:, None] * \
        leaf._conormal(ones, dense, (0.0, 1.0), (-1.0, 0.0), 1e-4)
    mid = np.concatenate([leaf.mid_sheet(S, T), at_fractions(tip, np.linspace(0.0, 1.0, n_t))[None]])
    normal = leaf.normal(S, T)
    normal = np.concatenate([normal, normal[-1:]])
    thick = leaf.thickness(S, T)
    thick = np.concatenate([thick, thick[-1:]])
    thick[:, list(thinned)] *= 0.1
    rim = np.zeros(thick.shape, np.int8)
    rim[-1] = 1
    return grid_sides(mid, normal, thick, {"rim": rim}), (n_s + 1, n_t)


@pytest.mark.parametrize("shape", ["default", "flat_saddle", "billowing"])
def test_coaptation_on_exact_sides_in_a_chart_models_layout(shape):
    """The measurement alone, without a model's error: the construction's exact sides laid
    out as a chart model's (`_chart_layout_sides`), at the contact tolerance an analysis
    would use. Lines within 2% (measured -1.2 to +0.6%), the area within 2.5% (-1.2 /
    -1.9%; it includes the band the lines are carried on over), heights (mean, max,
    25th-90th percentiles) within 0.08 mm (measured within 0.06). The lowest heights lie
    in the last two millimetres by each commissure, a band beyond the chart's columns,
    where the lines are carried on while the band narrows: min and 10th percentile
    within 0.3 mm (measured +0.08 to +0.23, too high; +0.13 to +0.23 while the base line
    was carried on straight, leaving the band where the free edge curves towards the
    commissure, `coaptation._along_the_band`). Before the margin was taken square
    to the column and the rim (`coaptation._rim_margins`) and the columns ran to it, the
    heights were 0.1-0.25 mm high and the area 3-4% large on these sides.

    The billowing shape (5 mm of billow) bends its body over the crest on top of the
    fold, so along the column the gap grows a little slower than the square law the
    parting is extrapolated with (`coaptation._parting`; the square root of the gap is
    concave there, not straight): the bases come out low by about 0.2 mm and the heights
    with them (measured: mean -0.18, 25th-90th percentiles and max -0.20 to -0.22 mm, the
    area -7.1%); within 0.25 mm and 8% here. A fit of that curvature (a quadratic in the
    square root) gets these sides within 0.06 mm, but on the ten analysed closed
    phantoms, whose crest the model rounds, it puts the mean heights 0.04-0.21 mm high
    (the straight fit: -0.02 to +0.12), so it is not used."""
    from MitralGeomLib.coaptation import contact_tolerance

    tr = make_closed_phantom(FAMILY[shape], n_s=60, n_t=120, n_cap=8).truth
    surfaces, grids = {}, {}
    for name, leaf in tr.leaflets.items():
        surfaces[name], grids[name] = _chart_layout_sides(leaf)
    tol = contact_tolerance(float(np.median(surfaces["anterior"]["medial"].point_data["thickness"])))
    got = coaptation_measurements(surfaces, grids, tr.neighbours, tol)
    pre = "Coaptation anterior - posterior"
    band = _band_truth(tr.leaflets["anterior"], t=tr.contact_columns("anterior", "posterior", tol))
    h = band["heights"]
    stats = _height_stats(h)
    print(f"\n{shape}, exact sides (model / truth):", {k: (round(got[f"{pre} height ({k})"], 3), round(v, 3))
                                                    for k, v in stats.items()},
          {k: (round(got[f"{pre} {k}"], 2), round(band[k], 2)) for k in ("base line length", "margin line length",
                                                                          "area (3D)")})
    billow = shape == "billowing"
    for key, bound in (("base line length", 0.02), ("margin line length", 0.02),
                       ("area (3D)", 0.08 if billow else 0.025)):
        assert abs(got[f"{pre} {key}"] / band[key] - 1) < bound, key
    for key, v in stats.items():
        bound = 0.3 if key in ("min", "10th percentile") else 0.25 if billow else 0.08
        assert abs(got[f"{pre} height ({key})"] - v) < bound, key
    if billow:  # low, as said: the bias has a sign
        assert all(got[f"{pre} height ({k})"] < stats[k] - 0.1 for k in ("mean", "max", "50th percentile"))


def test_lines_not_carried_on_across_a_contact_nearer_the_commissure():
    """Exact sides with the anterior leaflet's columns 1.0-2.6 mm from its chart's first
    column standing off the posterior: the contact splits there, a short run by the
    commissure and the main run beyond the break, its end within two thicknesses and one
    feature of the chart's edge. The main run is carried on at its other end only: across
    the short run its lines would run over that run's (`coaptation._to_commissures`)."""
    from MitralGeomLib.coaptation import _free_edge_rim, contact_tolerance
    from MitralGeomLib.leaflet_rims import arclength

    tr = make_closed_phantom(FAMILY["default"], n_s=60, n_t=120, n_cap=8).truth
    surfaces, grids = {}, {}
    for name, leaf in tr.leaflets.items():
        surfaces[name], grids[name] = _chart_layout_sides(leaf, thinned=range(4, 11) if name == "anterior" else ())
    tol = contact_tolerance(float(np.median(surfaces["anterior"]["medial"].point_data["thickness"])))
    lines = {}
    got = coaptation_measurements(surfaces, grids, tr.neighbours, tol, lines, feature_mm=1.5)
    runs = lines[("anterior", "posterior")].base_runs
    rim = _free_edge_rim(surfaces["anterior"], grids["anterior"])
    assert len(runs) == 2
    short, main = runs
    print(f"\nshort run {arclength(short)[-1]:.2f} mm, main {arclength(main)[-1]:.2f} mm; main's ends from the "
          f"corners: {np.linalg.norm(main[0] - rim[0]):.2f}, {np.linalg.norm(main[-1] - rim[-1]):.2f} mm")
    assert np.linalg.norm(short[0] - rim[0]) < np.linalg.norm(main[0] - rim[0])  # the short run by the first corner
    # not carried on towards the first corner: it starts past the break, beyond the short run
    assert np.linalg.norm(main[0] - rim[0]) > 2.5
    assert np.linalg.norm(main[0] - short[-1]) > 1.0
    # carried on at the other end
    assert got["Coaptation anterior - posterior base line extrapolated length"] > 1.0


def test_parting_rate_and_the_base_lines_uncertainty():
    """Along a column the gap keeps a floor over the contact and grows as (rate x distance)^2
    above where the sheets part: `_parting` puts the base there and measures the rate. An
    error e of the gap above the contact (the crest modelled e too far out, or in) moves
    the base by up to sqrt(e) / rate, the bound `height_uncertainty` states (measured 0.16
    to 0.60 of it). A column whose rate cannot be fitted has its base at the contact's first
    row: as far from the parting as the gap takes to close to the tolerance."""
    from MitralGeomLib.coaptation import _parting, height_uncertainty

    ell = np.arange(0.0, 12.0001, 0.125)  # mm along the column, annulus to free edge
    base, rate, floor, tol = 6.0, 0.4, 0.02, 0.33
    d = np.clip(base - ell, 0.0, None)
    k1 = len(ell) - 1

    def parting(gap):  # the contact: the rows within the tolerance, as `_contact_columns` finds it
        return _parting(ell, gap, int(np.argmax(gap <= tol)), k1, tol, 0.5)

    start, got_rate = parting(floor + (rate * d) ** 2)
    assert abs(start - base) < 0.01 and abs(got_rate - rate) < 0.005
    # errors up to a sixth of the tolerance (the tolerance is at least twice the sides' 95th
    # percentile error); at a third of it (0.1 mm here) the base moved 1.2 times the bound
    for e in (0.01, 0.03, 0.05):
        # one side off by e, or the two by e / 2 each: the gap's error is their sum
        for sides in ((e, 0.0), (0.5 * e, 0.5 * e)):
            assert height_uncertainty(*sides, np.full(5, rate), np.full(5, floor), tol) == \
                pytest.approx(np.sqrt(e) / rate)
        bound = np.sqrt(e) / rate
        for sign in (1.0, -1.0):
            gap = floor + np.where(d > 0, np.clip((rate * d) ** 2 + sign * e, 0.0, None), 0.0)
            moved = parting(gap)[0] - base
            # within the bound, and not far inside it (the bound is the scale of the shift)
            assert 0.15 * bound < abs(moved) <= bound, (e, sign, moved, bound)
    # a gap that jumps past the fitted range (no rows to fit): the base is the contact's
    # first row, the rate unknown; and one that does not close towards the contact
    assert np.isnan(parting(np.where(d > 0.2, 1.0, floor))[1])
    assert np.isnan(parting(np.where(d > 0, floor + 0.45 - 0.01 * d, floor))[1])
    # by the median fitted rate, such a column's base may lie as far off as the gap takes to
    # close from the tolerance to its floor: the median over the columns says so where most
    # are such
    floors = np.full(5, floor)
    got = height_uncertainty(0.02, 0.02, np.array([0.4, 0.5, np.nan, np.nan, np.nan]), floors, tol)
    assert got == pytest.approx(np.sqrt(tol - floor + 0.04) / 0.45)
    assert height_uncertainty(0.02, 0.02, np.array([0.4, 0.4, 0.4, np.nan, np.nan]), floors, tol) == \
        pytest.approx(np.sqrt(0.04) / 0.4)
    # no column fitted: not known
    assert np.isnan(height_uncertainty(0.02, 0.02, np.full(5, np.nan), floors, tol))


def test_rim_margins_square_to_the_column_and_the_rim():
    """The margin half a thickness up the column from the free edge's tip and half a
    thickness across, whatever the side's own rim row says: its normal tilted along the
    column (as the chart's is where its fields meet the free edge), a column meeting the
    rim obliquely, a side on either hand."""
    from MitralGeomLib.coaptation import _rim_margins

    # a vertical sheet in the plane y = 0, its free edge (the tip) along z = -5 and the
    # chart's last row half a millimetre above it; the leaflet 1.2 mm thick
    x = np.linspace(0.0, 10.0, 41)
    tip = np.stack([x, 0 * x, np.full_like(x, -5.0)], 1)
    last = tip + [0.0, 0.0, 0.5]
    last[:, 0] += np.linspace(0.0, 0.3, 41)  # columns meeting the rim obliquely (up to 31 deg)
    medial = np.stack([last + [0.0, 0.0, 1.0], last, tip])
    thick = np.full(41, 1.2)
    tilt = np.radians(np.linspace(0.0, 40.0, 41))  # the side's rim row along a tilted normal
    for hand in (1.0, -1.0):
        side_rim = tip + 0.6 * np.stack([0 * x, hand * np.cos(tilt), np.sin(tilt)], 1)
        got = _rim_margins(medial, side_rim, thick)
        assert np.allclose(got, tip + [0.0, 0.6 * hand, 0.6], atol=1e-9)


def test_coaptation_against_the_band_of_the_construction():
    """The leaflets' truth sides: coaptation from where they touch against the band the
    construction hangs from the contact curve (top edge = base line, free edge = margin)."""
    ph = make_closed_phantom(FAMILY["default"], transform="random", seed=5)
    tr = ph.truth
    surfaces, grids = {}, {}
    for name, leaf in tr.leaflets.items():
        surfaces[name], grids[name] = _truth_sides(leaf)
    got = coaptation_measurements(surfaces, grids, tr.neighbours, tolerance_mm=0.05)
    want = _band_truth(tr.leaflets["anterior"])
    pre = "Coaptation anterior - posterior"
    print("\ncoaptation:", {k[len(pre) + 1:]: round(v, 3) for k, v in got.items()},
          {k: (round(v, 3) if np.isscalar(v) else round(float(np.mean(v)), 3)) for k, v in want.items()})
    for key in ("base line length", "margin line length"):
        assert abs(got[f"{pre} {key}"] / want[key] - 1) < 0.01, key
    h = want["heights"]
    for stat in ("min", "mean", "max"):
        assert abs(got[f"{pre} height ({stat})"] - getattr(np, stat)(h)) < 0.1, stat
    for pc in (10, 25, 50, 75, 90):
        print(f"  {pc}th percentile: {got[f'{pre} height ({pc}th percentile)']:.3f} / {np.percentile(h, pc):.3f}")
        assert abs(got[f"{pre} height ({pc}th percentile)"] - np.percentile(h, pc)) < 0.1, pc
    assert abs(got[f"{pre} area (3D)"] / want["area (3D)"] - 1) < 0.01


# ------------------------------------------------------------------ analysed phantoms
@pytest.fixture(scope="module")
def open_valve():
    ph = mg.make_phantom()
    model = mg.analyze(ph.mesh)
    return ph, model, model.measurements()


def _rim_length(curve):
    return np.linalg.norm(np.diff(np.vstack([curve, curve[:1]]), axis=0), axis=1).sum()


def test_open_phantom_leaflet_quantities(open_valve):
    """The whole open phantom, analysed: leaflet area, volume, thickness estimate, A2 / P2
    lengths, ring quantities and scallops against the phantom's own definition."""
    ph, model, got = open_valve
    tr, sq = ph.truth, ph.truth.superquadric
    med = tr.surface("medial", 200, 720)
    w = np.linspace(-np.pi, np.pi, 4000, endpoint=False)
    t_ann, t_free = tr.thickness(tr.eta_annulus(w), w), tr.thickness(tr.eta_free_edge(w), w)
    # the model's medial surface runs to the tips of the rounded rims, half a thickness
    # beyond the truth mid-sheet's edges
    area = med.area() + 0.5 * t_ann.mean() * _rim_length(tr.rim_curve("annulus", 4000)) + \
        0.5 * t_free.mean() * _rim_length(tr.rim_curve("free_edge", 4000))
    volume = ph.mesh.signed_volume()  # the phantom leaflet solid
    want = {"Leaflet area - all (3D)": (area, 0.01), "Leaflet volume - all": (volume, 0.02),
            "Leaflet thickness estimate - all": (volume / area, 0.02)}
    marks = annulus_landmarks(tr.rim_curve("annulus", 4000), sq.rotation)
    for mark, part in (("A", "A2"), ("P", "P2")):
        om = sq.project(marks[mark][None]).omega[0]
        s = np.linspace(0, 1, 400)
        eta = tr.eta_free_edge(om) + s * (tr.eta_annulus(om) - tr.eta_free_edge(om))
        pts = tr.surface_point("medial", eta, np.full_like(eta, om))
        tips = 0.5 * (tr.thickness(tr.eta_annulus(om), om) + tr.thickness(tr.eta_free_edge(om), om))
        want[f"Leaflet length ({part}) - all"] = (np.linalg.norm(np.diff(pts, axis=0), axis=1).sum() + tips, 0.01)
    ref = tr.measurements()
    for key in ("Annulus circumference (3D)", "A-P distance", "AL-PM distance", "Annulus area (2D)"):
        want[key] = (ref[key], 0.02)
    print("\nopen phantom:", {k: (round(got[k], 3), round(v, 3)) for k, (v, _) in want.items()})
    for key, (v, rel) in want.items():
        assert abs(got[key] / v - 1) < rel, (key, got[key], v)
    # scallops: the phantom's lobes lie between the indentations of its free edge
    # (scallops = 6: at omega = +-pi/3, +-2pi/3); they end at the commissures, our AL / PM
    # landmarks on the truth ring in its own frame (its axes turn 1.6 deg from the
    # phantom's, as its rim's thickness terms make it a little asymmetric)
    from MitralGeomLib.measures import ring_valve_frame
    from MitralGeomLib.valve_measures import scallop_split

    assert scallop_split(model)[1] == "indentations"
    ring_t = tr.rim_curve("annulus", 4000)
    commissures = annulus_landmarks(ring_t, ring_valve_frame(ring_t, below=tr.rim_curve("free_edge", 2000),
                                                             anterior=marks["A"][None]))
    w_pm, w_al = (sq.project(commissures[k][None]).omega[0] for k in ("PM", "AL"))
    w_al = w_al % (2 * np.pi)  # near pi, either side
    om = med.point_data["omega"]
    om = np.where(om < w_al - 2 * np.pi, om + 2 * np.pi, om)
    cuts = np.array([w_al - 2 * np.pi, -2 * np.pi / 3, -np.pi / 3, w_pm, np.pi / 3, 2 * np.pi / 3, w_al])
    vert_lab = np.array([3, 4, 5, 2, 1, 0])[np.clip(np.searchsorted(cuts, om) - 1, 0, 5)]
    areas = med.vertex_areas()
    # truth thickness along the medial normal
    normals = med.vertex_normals()
    cos = np.abs(np.einsum("ij,ij->i", normals, sq.normal(med.point_data["eta"], med.point_data["omega"])))
    thick = tr.thickness(med.point_data["eta"], med.point_data["omega"]) * cos
    def label_of(omega):
        omega = np.where(omega < w_al - 2 * np.pi, omega + 2 * np.pi, omega)
        return np.array([3, 4, 5, 2, 1, 0])[np.clip(np.searchsorted(cuts, omega) - 1, 0, 5)]

    # each scallop's share of the rims, half a thickness wide, as for the whole leaflet
    rim_area = np.zeros(6)
    w = np.linspace(-np.pi, np.pi, 4001)
    for which, eta in (("annulus", tr.eta_annulus), ("free_edge", tr.eta_free_edge)):
        c = tr.rim_curve(which, 4000)
        c = np.vstack([c, c[:1]])
        seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
        mid = 0.5 * (w[1:] + w[:-1])
        np.add.at(rim_area, label_of(mid), 0.5 * tr.thickness(eta(mid), mid) * seg)
    for k, s in enumerate(("A1", "A2", "A3", "P1", "P2", "P3")):
        area_k = areas[vert_lab == k].sum() + rim_area[k]
        mean_t = np.average(thick[vert_lab == k], weights=areas[vert_lab == k])
        print(f"  {s}: area {got[f'Scallop {s} area (3D)']:.2f} / {area_k:.2f}, "
              f"thickness {got[f'Scallop {s} thickness (mean)']:.3f} / {mean_t:.3f}")
        assert abs(got[f"Scallop {s} area (3D)"] / area_k - 1) < 0.03, s  # measured within 2.3%
        assert abs(got[f"Scallop {s} thickness (mean)"] - mean_t) < 0.02, s
        assert got[f"Scallop {s} thickness (min)"] <= got[f"Scallop {s} thickness (mean)"]
        assert got[f"Scallop {s} length"] > 5


@pytest.fixture(scope="module")
def closed_valve():
    ph = make_closed_phantom(FAMILY["flat_saddle"])
    model = mg.analyze(ph.leaflets, CHART)
    return ph, model, model.measurements()


def test_closed_phantom_analysed(closed_valve):
    """The flat-saddle closed phantom, analysed leaflet by leaflet: leaflet, tenting and
    coaptation quantities against the construction (the tolerances are the model's own
    error, see the printout; on the truth geometry the same code meets 1% / 0.1 mm, see the
    tests above)."""
    ph, model, got = closed_valve
    tr = ph.truth
    fine = make_closed_phantom(FAMILY["flat_saddle"], n_s=80, n_t=160, n_cap=8)
    rows = {}
    for name, leaf in tr.leaflets.items():
        S, T, P, Ps, Pt = _chart_sample(leaf, "mid_sheet")
        volume = fine.leaflets[name].signed_volume()
        rows[f"Leaflet volume - {name}"] = (volume, 0.01)
        rows[f"Leaflet thickness estimate - {name}"] = (volume / got[f"Leaflet area - {name} (3D)"], 0.01)
        s = np.linspace(0, 1, 400)
        mid = np.linalg.norm(np.diff(leaf.mid_sheet(s, np.full_like(s, 0.5)), axis=0), axis=1).sum()
        tips = 0.5 * (leaf.thickness(0.0, 0.5) + leaf.thickness(1.0, 0.5))
        rows[f"Leaflet length ({'A2' if name == 'anterior' else 'P2'}) - {name}"] = (mid + tips, 0.01)
    band = _band_truth(tr.leaflets["anterior"])
    pre = "Coaptation anterior - posterior"
    # at the default chart resolution and this coarse input (rows 1 mm apart) the crest the
    # leaflets part over is smeared: measured base line -0.7%, mean height -0.2%, the
    # largest -5% (see the fine test below)
    rows[f"{pre} base line length"] = (band["base line length"], 0.02)
    rows[f"{pre} height (mean)"] = (float(np.mean(band["heights"])), 0.06)
    rows[f"{pre} height (max)"] = (float(np.max(band["heights"])), 0.08)
    print("\nclosed phantom (model / truth):", {k: (round(got[k], 3), round(v, 3)) for k, (v, _) in rows.items()})
    for key, (v, rel) in rows.items():
        assert abs(got[key] / v - 1) < rel, (key, got[key], v)
    # the notch from the coaptation base line, on this coarse input: measured 0.16 mm deep
    # (0.08-0.12 mm on finer input at default settings)
    assert abs(got["Tenting height"] - _truth_tenting(ph)["Tenting height"]) < 0.25
    _check_tenting_and_billow(model, got, ph)
    for key in (f"{pre} area (3D)", f"{pre} margin line length"):
        assert got[key] > 0, key
    # halves and quadrants tile the annulus; per-leaflet volumes add up
    assert sum(got[f"Annulus area (3D, {k})"] for k in QUADRANTS) == pytest.approx(got["Annulus area (3D)"], rel=2e-3)
    assert got["Tenting volume - anterior"] + got["Tenting volume - posterior"] == pytest.approx(got["Tenting volume"])


def _truth_tenting(ph, n=400):
    """Tenting and billow of the construction itself: its leaflet solids against its
    annulus ring as the package traces it (`tip_ring`, the rims' tips, half a thickness
    outside the mid-sheet's edge: the ring the ring quantities are checked against too),
    the notch at the top of its coaptation band (the base line)."""
    tr = ph.truth
    t = np.linspace(0, 1, n)
    notch = np.vstack([leaf.atrial(leaf.band_start(t), t) for leaf in tr.leaflets.values()])
    return tenting_measurements(tr.tip_ring(), ph.leaflets, tr.frame, notch_points=notch)


#: The model's annulus ring lies within this height (mm, mean along the valve axis) of the
#: truth's (measured 0.005-0.015 mm on fine input, 0.016-0.019 mm at FE resolution), and its
#: atrial sides within a third of it (their mean height error over the orifice, measured
#: 0.003-0.005 mm). A volume against the annulus surface is known to 1% plus that height
#: times the orifice's area.
RING_HEIGHT_MM = 0.025
SIDES_HEIGHT_MM = 0.007


def _ring_height_error(model, truth, tip_ring=None) -> float:
    """Mean height (mm, along the truth valve axis) of the model's annulus ring above the
    truth's tip ring (``tip_ring``, else `tip_ring()`) at its nearest points."""
    ring, _ = model.annulus_ring()
    tip = resample_closed(truth.tip_ring() if tip_ring is None else tip_ring, 7200)
    nearest = tip[cKDTree(tip).query(ring)[1]]
    return float(np.mean(truth.to_valve(ring)[:, 2] - truth.to_valve(nearest)[:, 2]))


def _check_tenting_and_billow(model, got, ph):
    """Tenting / billow volumes (all and per leaflet) and the billow height through the
    analysed model against the construction's (`_truth_tenting`).

    A volume between the leaflets and the annulus surface moves by the area of the orifice
    times any mean height error of either: 0.01 mm is 6.5 mm^3, 3% of the default shape's
    tenting volume. So the model's atrial sides are measured against the truth ring too,
    and held within 1% plus SIDES_HEIGHT_MM over the orifice; through the model's own ring,
    whose mean height error is asserted, within 1% plus RING_HEIGHT_MM. The billow height
    within 0.1 mm. Returns {quantity: (error through the model, error on the truth ring)}."""
    tr = ph.truth
    truth = _truth_tenting(ph)
    surf = model.surfaces()
    tip_ring = tr.tip_ring()
    on_truth_ring = tenting_measurements(tip_ring, {n: surf[f"{n}/atrial"] for n in tr.names}, tr.frame)
    dz = _ring_height_error(model, tr, tip_ring)
    assert abs(dz) < RING_HEIGHT_MM, dz
    area = got["Annulus area (2D)"]
    errors = {}
    for key, v in truth.items():
        if "volume" not in key and key != "Billow height":
            continue
        errors[key] = (round(got[key] - v, 3), round(on_truth_ring[key] - v, 3))
        if "volume" in key:
            assert abs(on_truth_ring[key] - v) < 0.01 * v + SIDES_HEIGHT_MM * area, (key, on_truth_ring[key], v)
            assert abs(got[key] - v) < 0.01 * v + RING_HEIGHT_MM * area, (key, got[key], v)
        else:
            assert abs(got[key] - v) < 0.1, (key, got[key], v)
    print(f"  ring height error {dz:+.4f} mm, orifice {area:.0f} mm^2; errors (model, on the truth ring):", errors)
    return errors


#: The chart resolves half-wavelengths of 0.75 mm (the default 1.5 mm smears the crest the
#: leaflets part over, about a thickness round, by about a millimetre and moves the base
#: line by 0.2-0.3 mm); the phantom's input mesh is fine enough for it (rows 0.4 mm apart).
FINE_CHART = mg.Settings(leaflet_model="chart", chart_feature_mm=0.75)


#: Where two closed shapes are outside `test_closed_family_analysed_coaptation_and_tenting`'s
#: limits, and by how much (mm, or a fraction for the area); see its docstring.
FAMILY_TAILS = {
    "billowing": {"height (75th percentile)": 0.2, "margin line length": 0.015},
    "short_coaptation": {"height (mean)": 0.15, "area (3D)": 0.11},
}


@pytest.mark.parametrize("shape", ["default", "asymmetric", "flat_saddle", "billowing", "short_coaptation"])
def test_closed_family_analysed_coaptation_and_tenting(shape):
    """Closed phantoms analysed leaflet by leaflet: coaptation found from where the
    modelled sides touch, and tenting, against the construction's own band and notch.

    Base and margin lines within 1% (measured -0.8 to +0.5%; before the lines were
    carried on to the commissures, `coaptation._to_commissures`, the base line was 3-6%
    short). Heights (mean, max, 50th-90th percentiles) and the tenting height within 1%
    or 0.12 mm (measured within 0.09 mm). Within about three millimetres of each
    commissure the modelled mid-sheet leans, the sides keep 0.02-0.08 mm apart over the
    contact and the partings sit 0.1-0.2 mm high (the leaflets part at a grazing angle
    there, so hundredths of a millimetre in the sides move a parting by tenths), and the
    last two millimetres are carried on while the band narrows, which alone puts the
    lowest heights 0.08-0.23 mm high on exact sides
    (`test_coaptation_on_exact_sides_in_a_chart_models_layout`). So: 25th percentile
    within 0.2 mm (measured +0.07 to +0.11), min and 10th percentile within 0.35 mm (+0.07
    to +0.29, always too high), the area within 5% (+1.9 to +4.3%). Until the thickness
    was bounded by the side-to-side distance there (`leaflets._fit_leaflet`: the offsets
    along the leaning normal ran up to 0.4 mm thin at the corners), min and 10th
    percentile were +0.27 to +0.40 mm and the 25th percentile +0.14 to +0.18. Until the
    mid-sheet stopped pairing round the free edge's rounding and the margin was taken
    square to the column and the rim (`coaptation._rim_margins`), those errors were offset
    by others: the area came out within 1% and min and 10th percentile within 0.17 mm
    here, while on exact sides the heights were 0.1-0.25 mm high and the area 3-4% large.

    Two of the ten closed shapes go past those limits (`FAMILY_TAILS`). Billowing (5 mm):
    the heights from the 50th percentile up come out low (measured 50th -0.08, 75th -0.14,
    90th -0.11, max -0.09 mm), the parting's square-law fit putting the base low on that
    crest (as on its exact sides); its margin line within 1.5% (-0.4% here, +1.3% on a
    fresh install's newer wheels: there the contact of one column just past the two
    thicknesses by the commissure that `coaptation._to_commissures` leaves out stops 0.5 mm
    short of the rim, a spike in the line). A band only 2.5 mm high (short coaptation): the
    mean +0.11 mm and the area +9.7%, the commissural stretches being a larger part of it.
    Measured through all ten: lines -0.8 to +0.9%, mean heights -0.02 to +0.11 mm, min -0.04
    to +0.23, 10th percentile +0.17 to +0.29, 25th +0.05 to +0.18 mm, area +1.4 to +9.7%
    (min +0.00 to +0.28, 10th percentile +0.21 to +0.30 while the base line was carried on
    straight to the commissures).
    """
    ph = make_closed_phantom(FAMILY[shape], n_s=60, n_t=120, n_cap=8)
    model = mg.analyze(ph.leaflets, FINE_CHART)
    got = model.measurements()
    tr = ph.truth
    pre = "Coaptation anterior - posterior"
    band = _band_truth(tr.leaflets["anterior"])
    h = band["heights"]
    want = {f"{pre} height (mean)": (h.mean(), 0.12), f"{pre} height (max)": (h.max(), 0.12),
            "Tenting height": (_truth_tenting(ph)["Tenting height"], 0.12),
            **{f"{pre} height ({pc}th percentile)": (np.percentile(h, pc), 0.12) for pc in (50, 75, 90)},
            f"{pre} height (25th percentile)": (np.percentile(h, 25), 0.2),
            f"{pre} height (10th percentile)": (np.percentile(h, 10), 0.35), f"{pre} height (min)": (h.min(), 0.35)}
    print(f"\n{shape} (model / truth):", {k.replace(pre, ""): (round(got[k], 3), round(v, 3)) for k, (v, _) in want.items()},
          {k: (round(got[f"{pre} {k}"], 2), round(band[k], 2)) for k in ("base line length", "margin line length")})
    tails = FAMILY_TAILS.get(shape, {})
    for key, (v, tol) in want.items():
        tol = tails.get(key.replace(f"{pre} ", ""), tol)
        assert abs(got[key] - v) <= max(tol, 0.01 * abs(v)), (key, got[key], v)
    for key, bound in (("base line length", 0.01), ("margin line length", 0.01), ("area (3D)", 0.05)):
        bound = tails.get(key, bound)
        assert abs(got[f"{pre} {key}"] / band[key] - 1) < bound, (key, got[f"{pre} {key}"], band[key])
    # the heights from the 25th percentile up within the stated uncertainty, which stays
    # small on these clean meshes (the sides 0.007 mm from the input: measured 0.24-0.45
    # mm through the ten shapes). Not the lowest: they lie on the stretches carried on to
    # the commissures, off by the extrapolation (above), not by the sides' error (on the
    # flat saddle the min +0.29 mm against 0.27 stated)
    within = got[f"{pre} height uncertainty"]
    assert within < 0.5 and all(abs(got[k] - v) <= within for k, (v, _) in want.items()
                                 if " height (" in k and "(min)" not in k and "(10th" not in k)
    assert abs(got["Tenting height"] - want["Tenting height"][0]) <= got["Tenting height uncertainty"] == within
    # the area within the base line's uncertainty times its length (at most 0.52 of it:
    # the short band's +9.7%)
    assert abs(got[f"{pre} area (3D)"] - band["area (3D)"]) <= got[f"{pre} area uncertainty"]
    assert not any("not resolved" in n for n in coaptation_notes(got))
    # carried on at both commissures, each from two thicknesses in (the leaflets are about
    # 1 mm thick) past the contact's last 0.25-0.75 mm short of the chart's edge: measured
    # 3.0-5.1 mm (4.8-5.4 before the thickness was bounded by the side-to-side distance;
    # the contact now reaches nearer the chart's edge)
    carried = got[f"{pre} base line extrapolated length"]
    print(f"  base line extrapolated: {carried:.2f} mm")
    assert 2.5 < carried < 6.0
    _check_tenting_and_billow(model, got, ph)
    # contact within the model's own error: the sides it finds touching are that close
    p95 = max(q["reconstruction_p95_mm"] for q in model.quality.values())
    assert got["Coaptation contact tolerance"] < 0.5 and got[f"{pre} leaflet distance (median)"] < p95
    assert got[f"{pre} leaflet distance (min)"] <= got[f"{pre} leaflet distance (median)"]


def test_report_notes_on_the_coaptation_rows():
    """The report's sentences from the table's coaptation rows: leaflets that do not touch;
    heights whose uncertainty is as large as their mean (not resolved) or not known; none
    where the heights are resolved, and none from rows of other quantities."""
    pre = "Coaptation anterior - posterior"
    touching = {"Coaptation contact tolerance": 0.33, f"{pre} leaflet distance (min)": 0.0, f"{pre} area (3D)": 70.0,
                f"{pre} height (mean)": 2.5, "Tenting height": 6.0, "Tenting height uncertainty": 9.0}
    assert coaptation_notes({**touching, f"{pre} height uncertainty": 0.6}) == []
    notes = coaptation_notes({**touching, f"{pre} height uncertainty": 2.5})
    assert len(notes) == 1
    assert notes[0].startswith("anterior - posterior: the coaptation heights and area are not resolved")
    assert "2.50 mm off" in notes[0]
    notes = coaptation_notes({**touching, f"{pre} height uncertainty": float("nan")})
    assert len(notes) == 1 and "is not known" in notes[0]
    apart = {"Coaptation contact tolerance": 0.33, f"{pre} leaflet distance (min)": 1.2}
    notes = coaptation_notes(apart)
    assert len(notes) == 1 and notes[0].startswith("anterior - posterior: the leaflets do not touch. They come 1.20 mm")


#: Closed shapes at default settings from meshes as they come: (shape, triangles a leaflet,
#: vertex noise mm, seed of the noise and the random rigid motion).
AS_THEY_COME = {"FE resolution, 0.05 mm noise": ("default", 5000, 0.05, 7),
                "fine, 0.1 mm noise": ("high_saddle", 8000, 0.1, 11),
                "coarse, faceted": ("short_coaptation", 2000, 0.0, 3),
                "coarse, large valve": ("large", 2000, 0.0, 3)}


@pytest.mark.parametrize("case", sorted(AS_THEY_COME))
def test_coaptation_heights_within_their_stated_uncertainty(case):
    """Default settings (a 1.5 mm smallest feature) on meshes with noise or coarse facets:
    the model's crest is rounder and its sides lie 0.03-0.10 mm from the input, and the
    leaflets part at a grazing angle, so the base line moves by tenths of a millimetre
    (measured through the ten two-leaflet shapes, each at FE resolution with 0.05 mm
    noise, finer with 0.1 mm and coarse, faceted: mean heights -0.10 to +0.40 mm, single
    statistics up to 1.06 mm off). "... height uncertainty" (`coaptation.height_uncertainty`:
    the sides' error carried through the square law the gap opens by) says how far: every
    height statistic (at most 0.84 of it) and the base line's median distance from the
    band's true top within it. It grows with the model's error: measured 0.5-1.9 mm on
    these thirty, 0.24-0.45 on the clean fine meshes."""
    from MitralGeomLib.phantom_closed import resolution_for
    from MitralGeomLib.valve_measures import valve_coaptation

    shape, triangles, noise, seed = AS_THEY_COME[case]
    ph = make_closed_phantom(FAMILY[shape], noise_mm=noise, transform="random", seed=seed,
                             **resolution_for(triangles))
    model = mg.analyze(ph.leaflets, CHART)
    got, (_, lines) = model.measurements(), valve_coaptation(model)
    pre = "Coaptation anterior - posterior"
    band = _band_truth(ph.truth.leaflets["anterior"])
    errors = {k: got[f"{pre} height ({k})"] - v for k, v in _height_stats(band["heights"]).items()}
    off = _base_line_off(band, lines[("anterior", "posterior")].base)
    within = got[f"{pre} height uncertainty"]
    print(f"\n{case}: uncertainty {within:.3f} mm; errors", {k: round(v, 3) for k, v in errors.items()},
          f"base line off the band's top: median {np.median(off):.3f} mm")
    assert all(abs(e) <= within for e in errors.values()), (within, errors)
    assert np.median(off) <= within
    # the tenting height is the notch's depth, a base point: as uncertain (measured through
    # the thirty: errors -0.45 to +0.49 mm, at most 0.81 of it)
    tenting = got["Tenting height"] - _truth_tenting(ph)["Tenting height"]
    print(f"  tenting height error {tenting:+.3f} mm")
    assert got["Tenting height uncertainty"] == within and abs(tenting) <= within
    # not a blanket bound: larger than on the clean fine meshes (at most 0.45 mm there)
    assert within > 0.5
    # the lines reach the commissures: carried on from within two thicknesses and one of
    # the model's features (1.5 mm) of the chart's edges (the FE mesh's contact ends 2.0 mm
    # from one; carried on only from within two thicknesses, its lines were 6.5-6.9% short).
    # The margin follows the rim (measured -0.6 to +0.5% here); the base line wanders with
    # the model's error and comes out long on coarse facets (+1.4 to +8.4% here)
    ratio = {k: got[f"{pre} {k}"] / band[k] - 1 for k in ("base line length", "margin line length")}
    print("  lines against the band's:", {k: round(v, 3) for k, v in ratio.items()})
    assert abs(ratio["margin line length"]) < 0.02 and -0.02 < ratio["base line length"] < 0.1
    # the area, a band between the lines, within the base line's uncertainty times its
    # length (through the thirty: always too large, +1.0 to +15.0 mm^2, at most 0.39 of it)
    area_within = got[f"{pre} area uncertainty"]
    assert area_within == pytest.approx(within * got[f"{pre} base line length"])
    assert abs(got[f"{pre} area (3D)"] - band["area (3D)"]) <= area_within


@pytest.mark.parametrize("shape", ["partly_open", "open"])
def test_leaflets_standing_apart_report_no_coaptation(shape, tmp_path, clean_closed):
    """Closed-valve phantoms whose leaflets stand apart (closure 0.5 and 0: at least 0.75 /
    1.5 mm between them, more than a third of their thickness): no coaptation is reported,
    and the pair's closest distance is, against the phantom's own leaflets' (measured
    -0.05 mm on both). Before, leaflets that came within a leaflet thickness but nowhere
    within the model's own tolerance were taken to touch within a thickness: the partly
    open valve reported 27 mm^2 of coaptation, 1.9 mm high on average, where the truth has
    none."""
    from MitralGeomLib.closest import SurfaceLocator
    from MitralGeomLib.report import write_report

    ph, model = clean_closed(shape)
    assert not len(ph.truth.contact_columns("anterior", "posterior", 1.0))
    got = model.measurements()
    pre = "Coaptation anterior - posterior"
    closest = SurfaceLocator(ph.leaflets["posterior"]).query(ph.leaflets["anterior"].points).distance.min()
    assert closest == pytest.approx(2 * (1 - FAMILY[shape].closure) * FAMILY[shape].open_gap_mm, abs=0.01)
    print(f"\n{shape}: closest {got[f'{pre} leaflet distance (min)']:.3f} / {closest:.3f} mm")
    assert {k for k in got if k.startswith("Coaptation")} == {"Coaptation contact tolerance",
                                                              f"{pre} leaflet distance (min)"}
    assert abs(got[f"{pre} leaflet distance (min)"] - closest) < 0.1
    assert got[f"{pre} leaflet distance (min)"] > got["Coaptation contact tolerance"]
    if shape == "partly_open":
        files = write_report(model, tmp_path)
        page = (tmp_path / "report.html").read_text(encoding="utf-8")
        assert "anterior - posterior: the leaflets do not touch. They come 0." in page
        # the coaptation figure says so and shows where they come closest
        facts = read_png(tmp_path / "coaptation.png")[0]
        assert tmp_path / "coaptation.png" in files
        assert facts["title"].startswith(f"the leaflets do not touch: {got[f'{pre} leaflet distance (min)']:.2f} mm")
        assert all("closest approach" in p["legend"] and "coaptation base line" not in p["legend"]
                   for p in facts["panels"])


def test_a_central_coaptation_gap_is_not_bridged(tmp_path):
    """The default closed phantom with a central coaptation gap: the bands 0.6 mm apart
    over the middle half (between a third of a thickness, the model's contact tolerance,
    and a thickness), touching over the commissural fifths. Where the leaflets touch
    within the model's tolerance somewhere along a column, a thickness bridges a
    segmentation's slit (the 3-D TEE sample's end-on free edges); a gap they nowhere close
    is no contact. Before, the whole line was taken to touch within a thickness: 78.6
    mm^2 of coaptation and a 27.8 mm base line, as on the closed valve. The contact found
    presses together over a millimetre on average, no slit's graze: the model's own
    tolerance is used (within a thickness the area was 12.0 mm^2, the lowest height 0.94
    mm). Measured: the base line along the commissural stretches only, 6.8 mm of the 9.2
    mm where the construction's bands come within the model's tolerance (too short to be
    carried on to the commissures, `coaptation._to_commissures`), the area 9.3 mm^2
    against 8.1, the lowest height 0.35 mm against 0.50. By the gap the model rounds the
    contact's side, which runs down the band: its columns enter the contact from the side
    and are left off the base line (`coaptation._off_the_side`), so it stops where the
    leaflets begin to part, about a millimetre before the bands stand the tolerance apart
    (the line 7.5 mm before, running down the side: the largest height 2.06 mm against
    1.44, now 1.55; the mean 1.01 against 0.85, now 0.92). Each run's commissural end lies
    in the two thicknesses and one feature by the chart's edge that the model is unsure
    of, and, the run being too short to carry on, is used as found: there one run's
    heights dip to 0.35 mm and rise again to 1.05, where the other's fall to 0.50 (before
    the thickness was bounded by the side-to-side distance, `leaflets._fit_leaflet`, they
    were 0.78 and 0.57 mm)."""
    from dataclasses import replace

    from MitralGeomLib.coaptation import contact_tolerance
    from MitralGeomLib.valve_measures import valve_coaptation

    shape = replace(FAMILY["default"], central_gap_mm=0.6)
    ph = make_closed_phantom(shape, n_s=60, n_t=120, n_cap=8)
    tr = ph.truth
    gap_t = np.linspace(0.3, 0.7, 200)  # the gap's full width, from the construction
    assert np.all(tr.coaptation_height("anterior", gap_t) == 0)
    model = mg.analyze(ph.leaflets, CHART)
    got = model.measurements()
    pre = "Coaptation anterior - posterior"
    _, lines = valve_coaptation(model)
    base = lines[("anterior", "posterior")].base
    # where along the construction's contact curve each base point lies (chart t of the
    # nearest band-top point)
    t = np.linspace(0.0, 1.0, 4001)
    top = tr.leaflets["anterior"].atrial(tr.leaflets["anterior"].band_start(t), t)
    at = t[cKDTree(top).query(base)[1]]
    p95 = max(q["reconstruction_p95_mm"] for q in model.quality.values())
    thickness = float(np.median(model.surfaces()["medial"].point_data["thickness"]))
    touching = tr.contact_columns("anterior", "posterior", contact_tolerance(thickness, p95))
    band = _band_truth(tr.leaflets["anterior"], t=touching[touching < 0.5])
    print(f"\ncentral gap: base line {got[f'{pre} base line length']:.2f} mm (touching within the model's "
          f"tolerance: {2 * band['base line length']:.2f}), area {got[f'{pre} area (3D)']:.1f} mm^2 "
          f"({2 * band['area (3D)']:.1f})")
    assert not np.any((at > 0.3) & (at < 0.7)), "the base line bridges the central gap"
    assert 0.7 < got[f"{pre} base line length"] / (2 * band["base line length"]) < 1.0
    assert abs(got[f"{pre} height (max)"] - band["heights"].max()) < 0.2
    assert abs(got[f"{pre} height (mean)"] - band["heights"].mean()) < 0.1
    assert got["Coaptation contact tolerance"] == pytest.approx(contact_tolerance(thickness, p95))
    assert got[f"{pre} area (3D)"] / (2 * band["area (3D)"]) < 1.25
    assert abs(got[f"{pre} height (min)"] - band["heights"].min()) < 0.2
    # the report's coaptation figure: the line in its two runs, one legend entry each
    from MitralGeomLib.report import coaptation_figure, pyplot

    facts = read_png(coaptation_figure(pyplot(), model, tmp_path))[0]
    assert f"base line {got[f'{pre} base line length']:.1f} mm" in facts["title"]
    assert f"(heights to ±{got[f'{pre} height uncertainty']:.2f} mm)" in facts["title"]
    assert f"area {got[f'{pre} area (3D)']:.1f} mm^2 (±{got[f'{pre} area uncertainty']:.0f} mm^2)" in facts["title"]
    plan = facts["panels"][0]
    assert plan["title"] == "seen from the atrium" and plan["xlabel"] == "valve frame x (mm)"
    assert plan["legend"].count("coaptation base line") == 1 and "notch (tenting height)" in plan["legend"]
    assert len(lines[("anterior", "posterior")].base_runs) == 2


@pytest.mark.parametrize("mesh, length_mm", [("fine", 5.0), ("as_they_come", 8.0)])
def test_lines_stop_at_a_commissural_gap(mesh, length_mm):
    """The default closed phantom with a gap at one commissure: the bands 1 mm apart over
    its last 5 or 8 mm (longer than the two thicknesses and one feature by the chart's
    edge within which a contact is carried on to a commissure; a shorter gap is bridged,
    as said in `coaptation._to_commissures`). The lines run to the commissure at the other
    end only, and at the gap stop where the leaflets begin to part side by side.

    Before the columns entering the contact from the side were left off the base line at
    such an end (`coaptation._off_the_side`; they were at a three-leaflet valve's centre
    only), the base line ran down the contact's side: on the fine mesh (5 / 8 mm gaps)
    7.2 / 20.6% long, on the mesh as it comes 8.2 / 14.6%; its gap end 1.9-3.1 mm from the
    construction's, the mean heights up to 0.24 mm low. Measured now (the same four): the
    base line -4.0 / -4.0% and -2.2 / -3.8% (it stops at the model's rounding of the
    contact's side, 0.8-1.0 mm before the bands stand the model's tolerance apart), the
    margin +0.3 / +0.6% and +1.8 / +2.1%, the mean heights +0.05 / -0.02 and +0.14 / +0.07
    mm (within the stated uncertainty, 0.32 and 0.63 mm), carried on 2.8 and 2.7 mm at the
    other commissure. Tested here: fine with 5 mm, as it comes with 8 mm."""
    from dataclasses import replace

    from MitralGeomLib.phantom_closed import resolution_for
    from MitralGeomLib.valve_measures import valve_coaptation

    shape = replace(FAMILY["default"], commissural_gap_mm=1.0, commissural_gap_length_mm=length_mm)
    if mesh == "fine":
        ph, settings = make_closed_phantom(shape, n_s=60, n_t=120, n_cap=8), FINE_CHART
    else:
        _, triangles, noise, seed = AS_THEY_COME["FE resolution, 0.05 mm noise"]
        ph = make_closed_phantom(shape, noise_mm=noise, transform="random", seed=seed, **resolution_for(triangles))
        settings = CHART
    model = mg.analyze(ph.leaflets, settings)
    got = model.measurements()
    pre = "Coaptation anterior - posterior"
    base = valve_coaptation(model)[1][("anterior", "posterior")].base
    touching = ph.truth.contact_columns("anterior", "posterior", got["Coaptation contact tolerance"])
    band = _band_truth(ph.truth.leaflets["anterior"], t=touching)
    ratio = {k: got[f"{pre} {k}"] / band[k] - 1 for k in ("base line length", "margin line length")}
    # each end of the construction's base line: how far the modelled line's nearest end lies
    ends = [float(np.linalg.norm(base[[0, -1]] - e, axis=1).min()) for e in band["base"][[0, -1]]]
    mean = got[f"{pre} height (mean)"] - band["heights"].mean()
    carried = got[f"{pre} base line extrapolated length"]
    print(f"\n{mesh}, {length_mm} mm gap: lines {ratio}, ends off {ends} mm, mean height {mean:+.3f} mm, "
          f"carried on {carried:.2f} mm")
    assert -0.06 < ratio["base line length"] < 0.03 and abs(ratio["margin line length"]) < 0.03
    assert max(ends) < 1.2
    assert abs(mean) < 0.1
    # carried on at one commissure only (at both it would be about 5.5 mm): the base line's
    # last two thicknesses (about 1 mm each) dropped and run on to the chart's corner
    assert 2.0 < carried < 4.0


def test_three_leaflet_phantom_analysed_tenting():
    """The three-leaflet closed phantom analysed leaflet by leaflet (default settings):
    tenting and billow volumes, per leaflet too, and the billow height against the
    construction (`_check_tenting_and_billow`; measured: billow height within 0.005 mm,
    volumes within 1%, per leaflet 4.5%, the ring's height error 0.011 mm). The truth's tenting height,
    checked here against a direct computation: each leaflet's band hangs from its arms of
    the Y, rounded into its own sector at the centre, its top deepest there; so the
    height is the band tops' largest depth below the annulus surface, 6.18 mm. The model's
    is not reported for three leaflets, nor the pairs' coaptation (see `valve_measures`)."""
    from MitralGeomLib.coaptation import highest_at
    from MitralGeomLib.measures import minimal_surface

    shape = FAMILY["three_leaflet"]
    ph = make_closed_phantom(shape, n_s=60, n_t=120, n_cap=8)
    tr = ph.truth
    # the deepest band top, from the construction, against the annulus surface the table uses
    t = np.linspace(0, 1, 4001)
    tops = tr.to_valve(np.vstack([leaf.atrial(leaf.band_start(t), t) for leaf in tr.leaflets.values()]))
    assert tops[:, 2].min() == pytest.approx(-shape.coaptation_depth_mm, abs=0.01)
    disc, tris = minimal_surface(resample_closed(tr.to_valve(tr.tip_ring()), 180))
    depth = float(np.nanmax(highest_at(disc[tris], tops[:, :2], 0.25)[0] - tops[:, 2]))
    truth = _truth_tenting(ph)
    assert truth["Tenting height"] == pytest.approx(depth, abs=0.01)
    model = mg.analyze(ph.leaflets, CHART)
    got = model.measurements()
    print("\nthree leaflets (model / truth):", {k: (round(got.get(k, np.nan), 3), round(v, 3)) for k, v in truth.items()})
    _check_tenting_and_billow(model, got, ph)
    names = tuple(tr.leaflets)
    for kind in ("Tenting", "Billow"):
        assert sum(got[f"{kind} volume - {n}"] for n in names) == pytest.approx(got[f"{kind} volume"])
    # not yet right for three leaflets: left out rather than reported wrong (the tenting
    # height's notch comes from the coaptation base lines)
    assert not [k for k in got if k.startswith("Coaptation") or k == "Tenting height"]
    # ... but measured all the same, each pair against the construction's contact at the
    # same tolerance (`ClosedValveTruth.contact_columns`). Measured: base lines -8.3 / -9.0
    # / -11.0%, margins -1.4 / -2.6 / -2.2%, mean heights within 0.24 mm; the largest
    # heights 0.6-1.0 mm low, where the three meet (see `valve_measures`). Before, the
    # septal - posterior base line climbed the commissural edges meeting end-on at the high
    # commissure to the annulus (its chart's free edge ran on up them): 59% long, its
    # margin 24%; and the anterior - septal base line dived down the side of the contact at
    # the centre: 6% long here, 31% at a finer chart.
    from MitralGeomLib.valve_measures import leaflet_coaptation

    # (the rim turns by 34 deg at the high commissure: found as a corner since 30 deg
    # counts, `leaflet_rims.commissural_corners`)
    assert all(len(e) > 5 for leaf in model.leaflets.values() for e in leaf.commissural_edges)
    # what the table would say were it given (`valve_measurements` stops at two leaflets)
    coapt, _ = leaflet_coaptation(model, float(np.median(model.surfaces()["medial"].point_data["thickness"])))
    tol = coapt["Coaptation contact tolerance"]
    for a, b in [("anterior", "septal"), ("anterior", "posterior"), ("septal", "posterior")]:
        pre = f"Coaptation {a} - {b}"
        want = _band_truth(tr.leaflets[a], t=tr.contact_columns(a, b, tol))
        print(pre, {k: (round(coapt[f"{pre} {k}"], 2), round(want[k], 2)) for k in ("base line length",
                                                                                    "margin line length")},
              {s: (round(coapt[f"{pre} height ({s})"], 2), round(float(getattr(np, s)(want["heights"])), 2))
               for s in ("mean", "max")})
        for key, bound in (("base line length", 0.2), ("margin line length", 0.1)):
            assert abs(coapt[f"{pre} {key}"] / want[key] - 1) < bound, (key, coapt[f"{pre} {key}"], want[key])
        assert abs(coapt[f"{pre} height (mean)"] - want["heights"].mean()) < 0.3


@pytest.mark.parametrize("shape", ["default", "flat_saddle"])
def test_label_map_route_tenting_and_billow_heights(shape):
    """Closed phantoms voxelised at 0.5 mm, surfaces from the label maps: the billow height
    within half a voxel of the construction's (measured +0.05 / +0.02 mm), the tenting
    height within 1.6 voxels (measured -0.29 / +0.76 mm), the coaptation as below. The leaflets' surfaces keep a
    slit about a voxel wide between them: a free edge's rim seen down it set the tenting
    height at 11.7 mm, and single misplaced columns' partings at 7.6 mm; they are no longer
    the notch. What is left is where the coaptation base is found: the leaflets part at a
    grazing angle (the gap grows as the square of the distance over about 8 mm), so the
    label surfaces' voxel-scale error moves it: measured, along 19-28% of the base line
    more than 0.5 mm above or below the band's top, by up to 1.1 mm (where it dips, the
    sides keep 0.1-0.2 mm apart below the band's top: the label surfaces in places, the
    model elsewhere, so the gap rises through the contact). The tenting height's
    notch is the deepest of the base points whose columns part over the crest, less
    single-column spikes (`coaptation._despiked`), so it can sit as deep as those stretches."""
    from MitralGeomLib import imaging
    from MitralGeomLib.leaflet_rims import arclength
    from MitralGeomLib.phantom_closed import closed_phantom_labelmap
    from MitralGeomLib.valve_measures import valve_coaptation

    ph = make_closed_phantom(FAMILY[shape])
    image, labels = closed_phantom_labelmap(ph, spacing=0.5)
    model = mg.analyze(imaging.label_surfaces(image, labels), CHART)
    got = model.measurements()
    truth = _truth_tenting(ph)
    print("\nlabel maps (model / truth):", {k: (round(got[k], 3), round(truth[k], 3))
                                            for k in ("Tenting height", "Billow height")})
    for key, bound in (("Tenting height", 0.8), ("Billow height", 0.25)):
        assert abs(got[key] - truth[key]) < bound, (key, got[key], truth[key])
    # the coaptation, same limits: mean height within half a voxel (measured +0.23 / +0.04
    # mm: carried on to the commissures, the base line keeps the rise it has by them on
    # these surfaces), the base line's length within 15% (+10.3 / +3.2%; each
    # column's base is found on its own, and the line is smoothed over half a thickness:
    # it was +23%)
    pre = "Coaptation anterior - posterior"
    band = _band_truth(ph.truth.leaflets["anterior"])
    assert abs(got[f"{pre} height (mean)"] - band["heights"].mean()) < 0.25
    assert abs(got[f"{pre} base line length"] / band["base line length"] - 1) < 0.15
    # the base line against the band's top, height for height (along the valve axis, at
    # the band top's nearest point in plan): README's "good to about a millimetre locally"
    _, lines = valve_coaptation(model)
    base = ph.truth.to_valve(lines[("anterior", "posterior")].base)
    top = ph.truth.to_valve(band["base"])
    dz = base[:, 2] - top[cKDTree(top[:, :2]).query(base[:, :2])[1], 2]
    step = np.diff(arclength(base))
    off = step[np.abs(dz[1:]) > 0.5].sum() / step.sum()
    print(f"  base line against the band's top: {dz.min():+.2f} to {dz.max():+.2f} mm, "
          f"more than 0.5 mm off along {100 * off:.0f}% of it")
    assert np.abs(dz).max() < 1.5 and off < 0.4
    # the stated uncertainty is the model's against its input (here the label surfaces, the
    # model 0.04 mm from them: 0.71 / 0.62 mm), not the voxels' against the valve: it holds
    # the mean height and the base line's median distance from the band's top (0.22 / 0.21
    # mm), while single statistics go past it (the flat saddle's max height -0.92 mm)
    within = got[f"{pre} height uncertainty"]
    base_off = np.median(_base_line_off(band, lines[("anterior", "posterior")].base))
    print(f"  height uncertainty {within:.2f} mm; base line off the band's top: median {base_off:.2f} mm")
    assert abs(got[f"{pre} height (mean)"] - band["heights"].mean()) <= within and base_off <= within


@pytest.mark.parametrize("shape", ["flat_saddle", "default"])
def test_ring_height_and_volumes_at_fe_resolution(shape):
    """Closed phantoms at FE resolution (~5k triangles a leaflet: columns 1 mm apart, four
    segments round the rounded edge): the annulus ring's mean height error within
    RING_HEIGHT_MM (measured 0.015-0.018 mm; it was 0.12 mm while the tip fit skipped points
    with fewer than ten cap vertices near, and the sheet normal there was tilted 5 deg),
    and so tenting / billow volumes within the bounds of `_check_tenting_and_billow`
    (measured within 1.4%; they were 8-17% off)."""
    from MitralGeomLib.phantom_closed import resolution_for

    ph = make_closed_phantom(FAMILY[shape], **resolution_for(5000))
    model = mg.analyze(ph.leaflets, CHART)
    _check_tenting_and_billow(model, model.measurements(), ph)


def test_billowing_phantom_analysed_tenting_and_billow(clean_closed):
    """The billowing closed phantom (billow_mm = 5: the bodies bulge 5.6 mm above the annulus), default
    settings: billow height, tenting and billow volumes against the construction
    (`_check_tenting_and_billow`; measured: height within 0.005 mm, billow volume within
    0.3%, tenting +4.3%, the ring's height error 0.0003 mm)."""
    ph, model = clean_closed("billowing")
    got = model.measurements()
    _check_tenting_and_billow(model, got, ph)
    assert got["Billow height"] > 4.0


def test_given_annulus_from_a_slicerheart_markups_file(closed_valve, tmp_path):
    """A SlicerHeart-style annulus (closed curve, RAS, .mrk.json) written, read back and
    used as the ring: the ring metrics are those of that curve, and the table says how far
    it lies from ours; the model saves and loads it (and papillary tips) with itself."""
    ph, model, ours = closed_valve
    ring = ph.truth.annulus_ring(120)
    doc = {"@schema": markups.SCHEMA, "markups": [{
        "type": "ClosedCurve", "name": "Annulus", "coordinateSystem": "RAS", "coordinateUnits": "mm",
        "controlPoints": [{"id": str(i + 1), "label": f"Annulus-{i + 1}", "position": [-x, -y, z],
                           "positionStatus": "defined"} for i, (x, y, z) in enumerate(ring)]}]}
    path = tmp_path / "MitralAnnulus.mrk.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    given = markups.read_curve(path)
    assert np.allclose(given, ring)
    model.given_annulus = given
    model.papillary_tips = {"AL tip": np.array([-8.0, 0.0, -25.0]), "PM tip": np.array([8.0, 0.0, -25.0])}
    try:
        got = model.measurements()
        # the phantom's own ring (2000 points, its own frame): the table's values are the given curve's
        truth = ph.truth.ring_measurements()
        for key in ("Annulus circumference (3D)", "A-P distance", "AL-PM distance", "Annulus area (3D, A)",
                    "Sphericity index (A-P / AL-PM)"):
            assert got[key] == pytest.approx(truth[key], rel=0.01), key
        assert got["Annulus bending angle (A-P)"] == pytest.approx(truth["Annulus bending angle (A-P)"], abs=1.0)
        # ours is traced on the rim tips, half a thickness outside the mid-sheet's ring
        assert 0.05 < got["Annulus given - ours mean distance"] < 0.6
        assert "antero-lateral-postero-medial tip distance" in got
        model.save(tmp_path / "model")
        again = mg.ValveModel.load(tmp_path / "model")
        assert np.allclose(again.given_annulus, given)
        assert set(again.papillary_tips) == {"AL tip", "PM tip"}
    finally:
        model.given_annulus = None
        model.papillary_tips = None


def test_every_metric_has_a_unit_and_the_report_shows_scallops(closed_valve, tmp_path):
    from MitralGeomLib.mesh import to_vtk
    from MitralGeomLib.report import write_report
    from MitralGeomLib.valve_measures import add_scallop_arrays, scallop_array

    _, model, got = closed_valve
    for key in got:
        assert model.units(key) or key in ("Sphericity index (A-P / AL-PM)",), key
    assert model.units("Annulus bending angle (A-P)") == "deg" and model.units("Tenting volume") == "mm*mm*mm"
    assert unit_of("Scallop P2 area (3D)") == "mm*mm" and unit_of("Coaptation a - b height (min)") == "mm"
    out = tmp_path / "results" / "report"  # made where it does not exist yet
    files = write_report(model, out)
    assert (out / "scallops.png") in files and (out / "coaptation.png") in files
    assert "thirds of the angle" in (out / "report.html").read_text(encoding="utf-8")
    # the scallop array on the medial surfaces reaches Slicer as point data
    surf = add_scallop_arrays(model, model.surfaces())
    for name, first in (("anterior", 0), ("posterior", 3)):
        assert set(np.unique(surf[f"{name}/medial"].point_data["scallop"])) == {first, first + 1, first + 2}
    med = surf["medial"]
    assert set(np.unique(med.point_data["scallop"])) == {0.0, 1.0, 2.0, 3.0, 4.0, 5.0}
    assert np.array_equal(med.point_data["scallop"], scallop_array(model, med))
    poly = to_vtk(med)
    assert poly.GetPointData().GetArray("scallop") is not None


def test_mvtool_sample_every_quantity_physiological(tee_sample):
    """The shipped closed 3-D TEE valve: every quantity present, finite, in range."""
    _, model = tee_sample("008_00_gt")
    got = model.measurements()
    pre = "Coaptation anterior - posterior"
    ranges = {
        "Sphericity index (A-P / AL-PM)": (0.6, 1.1), "Annulus circumference (3D)": (90, 180),
        "Annulus height": (0, 15), "Annulus height above": (0, 10), "Annulus height below": (0, 10),
        "Annulus bending angle (A-P)": (120, 180), "Annulus bending angle (AL-PM)": (180, 240),
        "Non-planar angle": (120, 180), "Tenting height": (0, 15), "Tenting volume": (0, 10000),
        "Billow height": (0, 10), "Billow volume": (0, 5000),
        "Leaflet thickness estimate - anterior": (0.5, 4.0), "Leaflet thickness estimate - posterior": (0.5, 4.0),
        "Leaflet length (A2) - anterior": (15, 40), "Leaflet length (P2) - posterior": (8, 30),
        # The segmentation leaves 1-2.5 mm of background between the leaflets' free edges
        # over half the coaptation line (they meet end-on): within twice the model's p95
        # error they touch along 18 mm of it; within one leaflet thickness, from where they
        # come within the model's tolerance, along 34 of the 40 mm it did without that.
        **{f"{pre} height ({s})": (0, 15) for s in ("min", "mean", "max")},
        **{f"{pre} height ({pc}th percentile)": (0, 15) for pc in (10, 25, 50, 75, 90)},
        f"{pre} base line length": (20, 100), f"{pre} margin line length": (20, 100),
        f"{pre} area (3D)": (1, 1000), "Coaptation contact tolerance": (0.1, 3),
        f"{pre} leaflet distance (median)": (0, 3), f"{pre} leaflet distance (min)": (0, 3),
        **{f"Scallop {s} area (3D)": (20, 1500) for s in ("A1", "A2", "A3", "P1", "P2", "P3")},
        **{f"Scallop {s} thickness (mean)": (0.5, 4.0) for s in ("A1", "A2", "A3", "P1", "P2", "P3")},
        **{f"{k}-X distance (3D)": (5, 40) for k in HALVES},
        **{f"Annulus area (3D, {k})": (100, 1500) for k in HALVES},
    }
    print("\nmvtool:", {k: round(got[k], 2) for k in ranges if k in got})
    for key, (lo, hi) in ranges.items():
        assert key in got, key
        assert np.isfinite(got[key]) and lo <= got[key] <= hi, (key, got[key])
    assert all(np.isfinite(v) for v in got.values())
    # the leaflets close along most of the way from commissure to commissure; the sides
    # kept apart where they touch by less than the tolerance used
    assert got[f"{pre} base line length"] > 0.6 * got["AL-PM distance"], (got[f"{pre} base line length"],
                                                                         got["AL-PM distance"])
    assert got[f"{pre} leaflet distance (min)"] <= got[f"{pre} leaflet distance (median)"] < \
        got["Coaptation contact tolerance"]
    assert got[f"{pre} height (min)"] <= got[f"{pre} height (mean)"] <= got[f"{pre} height (max)"]
    # The model's sides lie 0.14-0.17 mm from the label surfaces and the contact is taken
    # within a thickness (the slit the segmentation leaves): the base line may lie 2.6 mm
    # off, more than the mean height (0.57 mm). The report says the heights are not
    # resolved (on the closed phantoms' fine meshes, where they are, it does not)
    assert got[f"{pre} height uncertainty"] > got[f"{pre} height (mean)"]
    # and the area (a band that much along the base line) not either
    assert got[f"{pre} area uncertainty"] == pytest.approx(got[f"{pre} height uncertainty"]
                                                           * got[f"{pre} base line length"])
    assert got[f"{pre} area uncertainty"] > got[f"{pre} area (3D)"]
    assert any(n.startswith("anterior - posterior: the coaptation heights and area are not resolved")
               for n in coaptation_notes(got))


@pytest.mark.parametrize("sample", ["008_00_gt", "008_00_pred"])
def test_coaptation_lines_on_the_3d_tee_samples_run_unbroken(sample, tee_sample):
    """On a real valve's modelled sides (the shipped 3-D TEE label maps, manual and a
    neural network's) the base line carried on to the commissures follows the free edge
    without jumps: no step along it longer than 0.5 mm (its found points lie up to 0.28 mm
    apart). Found by closest points on the margin, the carried stretch jumped 1.8 mm
    where the network's free edge curls; carried on straight, it was one step of 3.6 mm."""
    from MitralGeomLib.valve_measures import valve_coaptation

    _, model = tee_sample(sample)
    rows, lines = valve_coaptation(model)
    assert rows["Coaptation anterior - posterior base line extrapolated length"] > 0.5  # carried on somewhere
    for run in lines[("anterior", "posterior")].base_runs:
        steps = np.linalg.norm(np.diff(run, axis=0), axis=1)
        assert steps.max() < 0.5, (len(run), steps.max())


def test_cli_analyze_takes_annulus_and_papillary_files(closed_valve, tmp_path, monkeypatch):
    """--annulus / --papillary reach analyze and the saved model (the analysis itself and
    the report are stood in for: both are tested above)."""
    import MitralGeomLib.model as model_module
    import MitralGeomLib.report as report_module
    from MitralGeomLib.cli import main
    from MitralGeomLib.mesh import write_mesh

    ph, model, _ = closed_valve
    seen = {}

    def analyze(meshes, settings=None, progress=None, annulus_curve=None, **kw):
        seen.update(meshes=sorted(meshes), annulus=annulus_curve)
        model.given_annulus = annulus_curve
        return model

    monkeypatch.setattr(model_module, "analyze", analyze)
    monkeypatch.setattr(report_module, "write_report", lambda m, d: [])
    args = ["analyze", "--out", str(tmp_path / "out")]
    for name, mesh in ph.leaflets.items():
        write_mesh(mesh, tmp_path / f"{name}.vtp")
        args += ["--leaflet", f"{name}={tmp_path / f'{name}.vtp'}"]
    ring = ph.truth.annulus_ring(90)
    markups.write_curve(tmp_path / "annulus.mrk.json", ring)
    (tmp_path / "tips.csv").write_text("x,y,z\n-8,0,-25\n-9,1,-25\n8,0,-26\n9,-1,-25\n", encoding="utf-8")
    try:
        code = main(args + ["--annulus", str(tmp_path / "annulus.mrk.json"),
                            "--papillary", str(tmp_path / "tips.csv"), "--accept-poor-fit"])
        assert code == 0
        assert seen["meshes"] == ["anterior", "posterior"] and np.allclose(seen["annulus"], ring)
        again = mg.ValveModel.load(tmp_path / "out")
        assert np.allclose(again.given_annulus, ring) and len(again.papillary_tips) == 4
    finally:
        model.given_annulus = None
        model.papillary_tips = None
