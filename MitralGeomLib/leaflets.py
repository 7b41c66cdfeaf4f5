"""Leaflets given apart (closed and partly open valves): each leaflet over a chart of its own.

For each leaflet (a closed thin solid):

1. its two sides and its rim loop from its own sheet normals (`sheet.leaflet_sides`), the
   rim moved to the tip of the rounded edge around it (as the whole-valve route does, so
   a valve given whole or apart has one annulus);
2. at valve level, the valve axis from the leaflets' sides: the atrial sides of all
   leaflets together span the annulus, so their vector area (the integral of the normal)
   lies along the valve axis whatever the leaflets' folds; which side of each leaflet is
   atrial is the choice whose sum lies nearest the normal of the rims' best-fit plane;
3. each rim loop split into the annulus arc and the free edge by anatomy: seen along the
   axis, the annulus is the valve's outer boundary. Per direction about the axis the
   outermost rim point of any leaflet is on the annulus; a leaflet's annulus arc is the
   longest run of its rim lying on that envelope, its ends the commissures, and the atrium
   is the side of the ring away from the free edges. The rest of the rim turns, at its
   sharpest corners, from the commissural edges onto the free edge proper;
4. a chart (s, t) of the atrial side less a band along the rim (where the sides curl into
   the rounded edge and no longer pair across the leaflet): s = 0 annulus, 1 free edge,
   t = 0 / 1 the commissural edges; a mean-value harmonic map onto the square with a
   monotone boundary map, so one-to-one by construction (`chart.harmonic_chart`);
5. the mid-sheet sampled side to side (each atrial vertex and its closest point on the
   ventricular side: their midpoint) and fitted over the chart as `chart.ChartField`s of
   its coordinates in the valve frame; the thickness from each side's offset from that
   smooth mid-sheet along its normal (a closest-point distance between two rough sides
   runs thin), modelled as its logarithm so that it stays positive;
6. a self-check (`quality`): reconstructed sides against the input, folded chart
   triangles, thickness against rays cast through the input along the medial normal,
   negative thickness, free edges above the annulus, commissures that do not meet.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .chart import ChartField, ChartFitter, chart_orders, covered_orders, folded_fraction, harmonic_chart
from .closest import SurfaceLocator
from .errors import InputError, MeshError
from .measures import best_fit_plane, join_arcs, polyline_length
from .mesh import Mesh
from .partition import ATRIAL, VENTRICULAR, fit_cap_tips, smooth_curve
from .sheet import LeafletSides, leaflet_sides
from .superquadric import grid_faces

log = logging.getLogger(__name__)

KIND = "chart-leaflet"
MEDIAL = ("x", "y", "z")

#: Self-check bounds: above them `ValveModel.warnings` says so and the CLI exits 3.
QUALITY_BOUNDS = {"reconstruction_mean_mm": 0.5, "reconstruction_p95_mm": 1.5, "folded_fraction": 0.01,
                  "thickness_check_relative": 0.15, "negative_thickness_fraction": 0.01,
                  "free_edge_height_mm": 2.0, "overlap_fraction": 0.01}


@dataclass
class ValveAxes:
    """Valve frame of leaflets given apart: origin on the ring, columns x, y, z (z atrial)."""

    origin: np.ndarray
    rotation: np.ndarray

    def to_local(self, points):
        return (np.asarray(points, float) - self.origin) @ self.rotation

    def to_input(self, local):
        return np.asarray(local, float) @ self.rotation.T + self.origin


@dataclass
class ChartLeaflet:
    """One leaflet modelled over its own chart (see the module docstring).

    medial : {"x", "y", "z"} ChartFields of the mid-sheet in valve-frame coordinates (mm)
    log_thickness : ChartField of the natural log of the thickness (log mm): positive by
        construction wherever the chart is evaluated, also where it extrapolates
    axes : ValveAxes of the valve
    normal_sign : +1 / -1, makes d(medial)/ds x d(medial)/dt point to the atrium
    """

    name: str
    medial: dict
    log_thickness: ChartField
    axes: ValveAxes
    normal_sign: float
    annulus_curve: np.ndarray
    free_edge_curve: np.ndarray
    commissures: np.ndarray
    kind: str = KIND
    partition: LeafletSides | None = None
    measurements: dict = field(default_factory=dict)
    attributes: dict = field(default_factory=dict)
    landmarks: dict = field(default_factory=dict)
    quality: dict = field(default_factory=dict)
    report: dict = field(default_factory=dict)

    # ----------------------------------------------------------- evaluation
    def _fields(self, level):
        from .model import _level  # one level-of-detail rule for both routes

        medial = {k: f.with_cosine(_level(f.cosine, level)) for k, f in self.medial.items()}
        if self.log_thickness is None:  # while the model is being fitted
            return medial, None
        return medial, self.log_thickness.with_cosine(_level(self.log_thickness.cosine, level))

    def mid_sheet(self, s, t, level=None, h: float = 1e-4):
        """Medial points (input coordinates), unit normals towards the atrium, thickness."""
        medial, thick = self._fields(level)
        s, t = np.asarray(s, float).ravel(), np.asarray(t, float).ravel()

        def at(ss, tt):
            return np.stack([medial[k].evaluate(ss, tt) for k in MEDIAL], 1)

        local = at(s, t)
        # one-sided at the chart's edges: the fields are fitted inside the square
        ds = at(np.clip(s + h, 0, 1), t) - at(np.clip(s - h, 0, 1), t)
        dt = at(s, np.clip(t + h, 0, 1)) - at(s, np.clip(t - h, 0, 1))
        n = np.cross(ds, dt) * self.normal_sign
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        R = self.axes.rotation
        return self.axes.to_input(local), n @ R.T, None if thick is None else np.exp(thick.evaluate(s, t))

    def medial_grid(self, level=None, n_s: int = 40, n_t: int = 120):
        """The mid-sheet on an n_s x n_t chart grid with the rims as an extra first and last
        row: (points, normals, thickness, s, t, rim) arrays of shape (n_s + 2, n_t, ...).

        The chart stops a band short of the rims (see the module docstring); the rim rows
        join it to the annulus and free-edge curves, with the thickness and normal of the
        row next to them, so shells and FE node sets reach the rims.
        """
        s = np.linspace(0.0, 1.0, n_s)
        t = np.linspace(0.0, 1.0, n_t)
        S, T = np.meshgrid(s, t, indexing="ij")
        m, n, thick = self.mid_sheet(S.ravel(), T.ravel(), level)
        m, n, thick = m.reshape(n_s, n_t, 3), n.reshape(n_s, n_t, 3), thick.reshape(n_s, n_t)
        rims = [_at_fractions(c, t)[None] for c in (self.annulus_curve, self.free_edge_curve)]
        points = np.concatenate([rims[0], m, rims[1]])
        normals = np.concatenate([n[:1], n, n[-1:]])
        thickness = np.concatenate([thick[:1], thick, thick[-1:]])
        S = np.concatenate([S[:1], S, S[-1:]])
        T = np.concatenate([T[:1], T, T[-1:]])
        rim = np.zeros(S.shape, np.int8)
        rim[0], rim[-1] = 1, 1
        return points, normals, thickness, S, T, rim

    def surfaces(self, level=None, n_s: int = 40, n_t: int = 120) -> dict:
        """{"atrial", "ventricular", "medial"} meshes on an n_s x n_t chart grid plus the rim
        rows (`medial_grid`), input coordinates; point data ``s``, ``t``, ``rim`` (1 on the
        rim rows), and on the medial ``thickness`` (mm)."""
        m, n, thick, S, T, rim = (a.reshape(-1, *a.shape[2:]) for a in self.medial_grid(level, n_s, n_t))
        faces = grid_faces(n_s + 2, n_t)
        out = {}
        for name, sign in (("atrial", 0.5), ("ventricular", -0.5), ("medial", 0.0)):
            pts = m + sign * thick[:, None] * n
            mesh = Mesh(pts, faces)
            # outward: the atrial side along +n, the ventricular along -n, the medial with +n
            probe = np.einsum("ij,ij->i", mesh.face_normals(), n[faces[:, 0]])
            if (probe.mean() < 0) != (sign < 0):
                mesh = Mesh(pts, faces[:, ::-1].copy())
            mesh.point_data.update({"s": S, "t": T, "rim": rim})
            out[name] = mesh
        out["medial"].point_data["thickness"] = thick
        return out

    def solid(self, level=None, n_s: int = 40, n_t: int = 120) -> Mesh:
        """Both sides joined along their edges into one closed solid."""
        surf = self.surfaces(level, n_s, n_t)
        a, v = surf["atrial"], surf["ventricular"]
        n = a.n_points
        idx = np.arange(n).reshape(n_s + 2, n_t)
        ring = np.concatenate([idx[0, :], idx[1:, -1], idx[-1, -2::-1], idx[-2:0:-1, 0]])
        nxt = np.roll(ring, -1)
        strip = np.concatenate([np.stack([ring, nxt, nxt + n], 1), np.stack([ring, nxt + n, ring + n], 1)])
        faces = np.vstack([a.faces, v.faces + n, strip])
        solid = Mesh(np.vstack([a.points, v.points]), faces)
        if solid.signed_volume() < 0:
            solid = Mesh(solid.points, np.vstack([a.faces, v.faces + n, strip[:, ::-1]]))
        return solid

    def leaflet_length(self, t=None, n_s: int = 80) -> float:
        """Length (mm) along the mid-sheet from the annulus to the free edge, at chart
        position ``t`` (0.5: the leaflet's middle, A2 / P2 on a mitral valve) or the mean
        over t in [0.1, 0.9]."""
        m = self.medial_grid(None, n_s, 81)[0]
        lengths = np.linalg.norm(np.diff(m, axis=0), axis=-1).sum(axis=0)
        g = np.linspace(0, 1, 81)
        return float(np.interp(t, g, lengths)) if t is not None else float(lengths[(g >= 0.1) & (g <= 0.9)].mean())

    # ------------------------------------------------------------- saving
    def document(self) -> dict:
        return {"kind": self.kind, "normal_sign": float(self.normal_sign),
                "axes": {"origin": self.axes.origin.tolist(), "rotation": self.axes.rotation.tolist()},
                "orders": {k: [f.cosine.K, f.cosine.L] for k, f in self.fields().items()},
                "measurements": self.measurements, "quality": self.quality, "attributes": [],
                "landmarks": {}}

    def fields(self) -> dict:
        return {**{f"medial_{k}": f for k, f in self.medial.items()}, "log_thickness": self.log_thickness}

    def arrays(self, prefix: str) -> dict:
        out = {f"{prefix}/{k}": f.coefficient_array() for k, f in self.fields().items()}
        out[f"{prefix}/annulus_curve"] = self.annulus_curve
        out[f"{prefix}/free_edge_curve"] = self.free_edge_curve
        out[f"{prefix}/commissures"] = self.commissures
        return out

    @classmethod
    def from_saved(cls, name: str, doc: dict, arrays, prefix: str) -> "ChartLeaflet":
        fields_ = {k: ChartField.from_array(arrays[f"{prefix}/{k}"], *doc["orders"][k]) for k in doc["orders"]}
        axes = ValveAxes(np.array(doc["axes"]["origin"]), np.array(doc["axes"]["rotation"]))
        return cls(name, {k: fields_[f"medial_{k}"] for k in MEDIAL}, fields_["log_thickness"], axes,
                   doc["normal_sign"], arrays[f"{prefix}/annulus_curve"], arrays[f"{prefix}/free_edge_curve"],
                   arrays[f"{prefix}/commissures"], measurements=doc.get("measurements", {}),
                   quality=doc.get("quality", {}))


# ============================================================== valve level
def _rim_curve(sides: LeafletSides) -> np.ndarray:
    """The rim loop moved onto the tip of the leaflet's rounded edge, evenly resampled."""
    mesh = sides.mesh
    # 720 points: a rim of 100 mm every 0.14 mm, finer than the noise the tip fit averages
    loop = smooth_curve(mesh.points[sides.rim], closed=True, harmonics=64, n=720)
    vertex_normal = np.zeros((mesh.n_points, 3))
    for k in range(3):
        np.add.at(vertex_normal, mesh.faces[:, k], sides.sheet_normal)
    tree_all = cKDTree(mesh.points)
    normal = vertex_normal[tree_all.query(loop)[1]]
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    dots = np.abs(np.einsum("ij,ij->i", mesh.face_normals(), sides.sheet_normal))
    cap = np.unique(mesh.faces[dots < 0.8].ravel())
    if len(cap) < 10:
        return loop
    # the rim runs along the leaflet's edge: "outwards" is away from the leaflet's body
    centre = mesh.points.mean(axis=0)
    tangent = np.gradient(loop, axis=0)
    out_dir = np.cross(tangent, normal)
    out_dir /= np.maximum(np.linalg.norm(out_dir, axis=1, keepdims=True), 1e-300)
    body = tree_all.query_ball_point(loop, 3.0 * sides.thickness_mm)
    for k, idx in enumerate(body):
        inner = mesh.points[idx].mean(axis=0) if len(idx) else centre
        if (loop[k] - inner) @ out_dir[k] < 0:
            out_dir[k] *= -1
    window = max(1.5 * sides.thickness_mm, 4.0 * float(np.mean(np.linalg.norm(np.diff(loop, axis=0), axis=1))))
    tips = fit_cap_tips(loop, normal, out_dir, mesh.points[cap], cKDTree(mesh.points[cap]), window, len(loop))
    return smooth_curve(tips, closed=True, harmonics=64)


def _at_fractions(curve: np.ndarray, fractions) -> np.ndarray:
    """Points of an open curve at the given fractions of its arc length."""
    f = _arclength(curve)
    f = f / max(f[-1], 1e-12)
    return np.stack([np.interp(fractions, f, curve[:, k]) for k in range(3)], 1)


def smooth_arc(curve: np.ndarray, sigma_mm: float) -> np.ndarray:
    """An open curve resampled evenly and Gaussian-smoothed along its arc length, its ends
    kept (odd reflection about them), so that the jitter of a rim traced on mesh
    triangles does not add to its length."""
    from scipy.ndimage import gaussian_filter1d

    curve = np.asarray(curve, float)
    d = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))]
    if len(curve) < 5 or d[-1] <= 0:
        return curve
    step = min(0.25 * sigma_mm, d[-1] / 8)
    n = max(8, int(np.ceil(d[-1] / step)) + 1)
    u = np.linspace(0, d[-1], n)
    even = np.stack([np.interp(u, d, curve[:, k]) for k in range(3)], 1)
    pad = min(n - 1, int(np.ceil(4 * sigma_mm / step)))
    head = 2 * even[0] - even[1:pad + 1][::-1]
    tail = 2 * even[-1] - even[-pad - 1:-1][::-1]
    smooth = gaussian_filter1d(np.vstack([head, even, tail]), sigma_mm / step, axis=0, mode="nearest")
    return smooth[pad:pad + n]


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, length) of the circular runs of True in ``mask``."""
    n = len(mask)
    if mask.all():
        return [(0, n)]
    if not mask.any():
        return []
    first = int(np.argmin(mask))  # a False: runs start after it
    rolled = np.roll(mask, -first).astype(np.int8)
    edges = np.diff(np.r_[0, rolled, 0])
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [((s + first) % n, e - s) for s, e in zip(starts, ends)]


def _close_gaps(mask: np.ndarray, max_gap: int, allowed: np.ndarray) -> np.ndarray:
    """Fill circular runs of False no longer than ``max_gap`` that lie wholly where
    ``allowed`` (a rim that wanders off the envelope and back, not one that leaves it)."""
    out = mask.copy()
    for start, length in _runs(~mask):
        idx = (start + np.arange(length)) % len(mask)
        if length <= max_gap and length < len(mask) and allowed[idx].all():
            out[idx] = True
    return out


def split_rims(curves: dict, axis: np.ndarray, tolerance_mm: float, bins: int = 180, arc_sigma_mm: float = 0.75,
               gap_mm: float = 5.0):
    """Annulus arc / free edge of each leaflet's rim loop from the valve's outer envelope.

    The envelope is taken about ``axis`` through the rim points' centre, then about the
    normal and centroid of the ring it gives, until they settle. Returns ({name: (annulus
    (K, 3) commissure to commissure, free edge (K, 3) from the same first commissure to the
    second)}, centre, axis, joined ring or None).
    """
    pts = np.vstack(list(curves.values()))
    centre = pts.mean(axis=0)
    for _ in range(3):
        e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axis, e1)

        def cyl(p):
            d = p - centre
            return np.arctan2(d @ e2, d @ e1), np.hypot(d @ e1, d @ e2), d @ axis

        phi, r, h = cyl(pts)
        b = ((phi + np.pi) / (2 * np.pi) * bins).astype(int) % bins
        R = np.full(bins, np.nan)
        H = np.full(bins, np.nan)
        order = np.lexsort((r, b))
        last = np.r_[np.flatnonzero(np.diff(b[order])), len(order) - 1]
        R[b[order][last]] = r[order][last]
        H[b[order][last]] = h[order][last]
        have = np.flatnonzero(np.isfinite(R))
        grid = np.arange(bins)
        R = np.interp(grid, have, R[have], period=bins)
        H = np.interp(grid, have, H[have], period=bins)
        arcs = {}
        for name, c in curves.items():
            ph, rr, hh = cyl(c)
            bb = ((ph + np.pi) / (2 * np.pi) * bins).astype(int) % bins
            off = np.hypot(R[bb] - rr, H[bb] - hh)
            on = _close_gaps(off <= tolerance_mm, max(2, int(gap_mm * len(c) / max(polyline_length(c), 1e-9))),
                             off <= 3.0 * tolerance_mm)
            runs = _runs(on)
            if not runs:
                raise MeshError(f"no part of leaflet {name!r}'s rim lies on the valve's outer boundary: it does "
                                "not reach the annulus. Are the leaflets of one valve, placed together?")
            start, length = max(runs, key=lambda r_: r_[1])
            n = len(c)
            if length >= n - 2:
                raise MeshError(f"leaflet {name!r}'s whole rim lies on the valve's outer boundary, so its annulus "
                                "and free edge cannot be told apart (a leaflet alone, or leaflets far apart?).")
            ann_idx = (start + np.arange(length)) % n
            free_idx = (start + length + np.arange(n - length)) % n
            arcs[name] = (straighten_ends(smooth_arc(c[ann_idx], arc_sigma_mm), 2 * arc_sigma_mm, 4 * arc_sigma_mm),
                          smooth_arc(c[np.r_[ann_idx[-1], free_idx, ann_idx[0]]][::-1], arc_sigma_mm))
        # reorder the free edge from the annulus arc's first end to its last
        for name, (ann, fre) in arcs.items():
            if np.linalg.norm(fre[0] - ann[0]) > np.linalg.norm(fre[-1] - ann[0]):
                arcs[name] = (ann, fre[::-1])
        ring = join_arcs([a for a, _ in arcs.values()], max_gap_fraction=0.25)
        plane_pts = ring if ring is not None else np.vstack([a for a, _ in arcs.values()])
        new_centre, normal = best_fit_plane(plane_pts)
        normal = normal if normal @ axis >= 0 else -normal
        if np.linalg.norm(new_centre - centre) < 1e-3 and np.arccos(min(1.0, normal @ axis)) < 1e-3:
            break
        centre, axis = new_centre, normal
    return arcs, centre, axis, ring


def _overlaps(meshes: dict, thickness: dict, locators: dict, sample: int = 2000) -> dict:
    """Per leaflet, the fraction of its surface lying inside another leaflet by more than a
    quarter of that one's thickness: leaflets of one valve touch (the coaptation) but do
    not pass through each other."""
    rng = np.random.default_rng(0)
    out = {}
    normals = {n: m.face_normals() for n, m in meshes.items()}
    for name, mesh in meshes.items():
        pts = mesh.points[rng.choice(mesh.n_points, min(sample, mesh.n_points), replace=False)]
        inside = np.zeros(len(pts), bool)
        for other in meshes:
            if other == name:
                continue
            q = locators[other].query(pts)
            depth = -np.einsum("ij,ij->i", pts - q.points, normals[other][q.face])
            inside |= depth > 0.25 * thickness[other]
        out[name] = float(inside.mean())
    return out


def meet_at_commissures(leaflets: dict, reach_mm: float) -> None:
    """Cut neighbouring annulus arcs where they pass each other at a commissure.

    Traced on the tips of the leaflets' rounded edges, two neighbouring arcs run a little
    past each other round the commissure; joined as they are, the ring would double back
    there. Within ``reach_mm`` of each pair of facing ends, both arcs are cut at their
    closest pair of points (arcs that stop short of each other are left as they are).
    """
    names = list(leaflets)
    for a_name in names:
        for a_end in (0, -1):
            arc_a = leaflets[a_name].annulus_curve
            best = None
            for b_name in names:
                if b_name == a_name:
                    continue
                for b_end in (0, -1):
                    d = float(np.linalg.norm(arc_a[a_end] - leaflets[b_name].annulus_curve[b_end]))
                    if best is None or d < best[0]:
                        best = (d, b_name, b_end)
            if best is None or best[0] > reach_mm:
                continue
            _, b_name, b_end = best
            arc_b = leaflets[b_name].annulus_curve
            ia = np.flatnonzero(np.linalg.norm(arc_a - arc_a[a_end], axis=1) <= reach_mm)
            ib = np.flatnonzero(np.linalg.norm(arc_b - arc_b[b_end], axis=1) <= reach_mm)
            d = np.linalg.norm(arc_a[ia][:, None] - arc_b[ib][None], axis=2)
            i, j = np.unravel_index(np.argmin(d), d.shape)
            ka, kb = ia[i], ib[j]
            leaflets[a_name].annulus_curve = arc_a[:ka + 1] if a_end == -1 else arc_a[ka:]
            leaflets[b_name].annulus_curve = arc_b[:kb + 1] if b_end == -1 else arc_b[kb:]
    for leaf in leaflets.values():
        leaf.commissures = np.stack([leaf.annulus_curve[0], leaf.annulus_curve[-1]])


def _valve_axis(sides: dict, rims: np.ndarray) -> np.ndarray:
    """Unit valve axis (sign not yet known) from the leaflets' side vector areas.

    The atrial sides of all leaflets together span the annulus, so their vector areas add
    up along the axis, while the parts that face each other across the coaptation cancel.
    Which of each leaflet's two sides is atrial is not known yet: of the sign choices, the
    one whose sum lies closest to the normal of the rims' best-fit plane (annulus and free
    edges: a flat ring with the free edges hanging below it) is taken.
    """
    vecs = [s.vector_area(ATRIAL) for s in sides.values()]
    _, normal = best_fit_plane(rims)
    best, best_cos = None, -1.0
    for mask in range(2 ** (len(vecs) - 1)):
        total = sum(v * (-1.0 if (mask >> i) & 1 else 1.0) for i, v in enumerate(vecs))
        size = float(np.linalg.norm(total))
        if size > 0 and abs(total @ normal) / size > best_cos:
            best, best_cos = total / size, abs(total @ normal) / size
    if best is None:
        raise MeshError("the leaflets' sides have no common direction: they cannot be placed as one valve.")
    return best


def analyze_leaflets(meshes: dict, settings, report=None, stage_reports: dict | None = None) -> tuple[dict, dict]:
    """Model every leaflet of ``meshes`` over its own chart; returns (leaflets, valve info).

    ``settings`` is the `model.Settings`; ``report(fraction, message)`` the progress.
    """
    report = report or (lambda fraction, message="": None)
    stage_reports = stage_reports if stage_reports is not None else {}
    if len(meshes) < 2:
        raise InputError("leaflets given apart need at least two leaflets of one valve (one leaflet alone "
                         "has no neighbours to place its annulus and commissures); give all leaflets, or "
                         "analyse it with Settings(leaflet_model='superquadric').")
    sides = {}
    for name, m in meshes.items():
        report(0.05, f"sides of {name}")
        try:
            sides[name] = leaflet_sides(m, rim_cos=settings.rim_cos)
        except MeshError as exc:
            raise MeshError(f"leaflet {name!r}: {exc}") from exc
        stage_reports[f"sides/{name}"] = sides[name].report
    report(0.15, "rims")
    curves = {name: _rim_curve(s) for name, s in sides.items()}
    axis = _valve_axis(sides, np.vstack(list(curves.values())))
    thickness = float(np.median([s.thickness_mm for s in sides.values()]))
    size = float(np.linalg.norm(np.ptp(np.vstack([m.points for m in meshes.values()]), axis=0)))
    tolerance = max(thickness, 0.01 * size)
    # rims traced on voxel-stepped or noisy surfaces wander by about a thickness
    arcs, centre, axis, ring = split_rims(curves, axis, tolerance, arc_sigma_mm=max(0.75, thickness))
    if settings.atrial_direction is None:
        # the atrium lies on the ring's side away from the free edges (they hang into the ventricle)
        free_mean = np.mean(np.vstack([f for _, f in arcs.values()]), axis=0)
        if (free_mean - centre) @ axis > 0:
            axis = -axis
    else:
        axis = axis if axis @ np.asarray(settings.atrial_direction, float) >= 0 else -axis
    # each leaflet's atrial side is the one facing along the axis
    for name, s in sides.items():
        if s.vector_area(ATRIAL) @ axis < 0:
            s.flip()
    # valve frame: z atrial, y towards the anterior leaflet (or Settings.anterior_point), x = y cross z
    anterior = "anterior" if "anterior" in meshes else max(sides, key=lambda n: sides[n].side(ATRIAL)[0].area())
    ant_centre = (np.asarray(settings.anterior_point, float) if settings.anterior_point is not None
                  else arcs[anterior][0].mean(axis=0)) - centre
    y = ant_centre - (ant_centre @ axis) * axis
    y /= np.linalg.norm(y)
    axes = ValveAxes(centre, np.stack([np.cross(y, axis), y, axis], 1))
    valve = {"axes": axes, "ring": ring, "rim_tolerance_mm": tolerance, "anterior": anterior}

    # one locator per input surface, for its self-check and the other leaflets' overlap check
    locators = {n: SurfaceLocator(m) for n, m in meshes.items()}
    leaflets = {}
    for i, (name, s) in enumerate(sides.items()):
        report(0.2 + 0.6 * i / len(sides), f"chart and fields of {name}")
        leaflets[name] = _fit_leaflet(name, s, arcs[name], axes, settings, stage_reports, locators[name])
        # A free edge hangs below the annulus (into the ventricle), or by a little above it
        # where a leaflet prolapses; far above it, the leaflet is upside down or not of
        # this valve.
        leaflets[name].quality["free_edge_height_mm"] = float(np.mean(axes.to_local(leaflets[name].free_edge_curve)[:, 2]))
    meet_at_commissures(leaflets, reach_mm=max(3.0, 3.0 * thickness))
    for name, fraction in _overlaps(meshes, {n: s.thickness_mm for n, s in sides.items()}, locators).items():
        leaflets[name].quality["overlap_fraction"] = fraction
    # Neighbouring leaflets meet at the commissures: each end of an annulus arc lies by
    # the nearest end of another leaflet's arc.
    ends = {n: l.commissures for n, l in leaflets.items()}
    for name, leaf in leaflets.items():
        others = np.vstack([e for n, e in ends.items() if n != name])
        leaf.quality["commissure_gap_mm"] = float(np.linalg.norm(leaf.commissures[:, None] - others[None], axis=2)
                                                  .min(axis=1).max())
        leaf.quality["commissure_gap_bound_mm"] = 2.0 + 3.0 * thickness
    return leaflets, valve


def _arclength(c: np.ndarray) -> np.ndarray:
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))]


def commissural_corners(free: np.ndarray, window_mm: float = 1.5, min_turn_deg: float = 35.0,
                        reach: float = 0.35) -> tuple[int, int]:
    """Where a leaflet's rim, after the annulus, turns from its commissural edges onto the
    free edge proper: the sharpest turn within the first and last ``reach`` of the arc
    (indices into ``free``; 0 / len-1 when the rim turns less than ``min_turn_deg``,
    i.e. there is no commissural edge to speak of)."""
    d = _arclength(free)
    total = d[-1]
    if total <= 4 * window_mm:
        return 0, len(free) - 1
    prev = np.searchsorted(d, d - window_mm).clip(0, len(free) - 1)
    nxt = np.searchsorted(d, d + window_mm).clip(0, len(free) - 1)
    a = free - free[prev]
    b = free[nxt] - free
    cos = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    turn = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    turn[(d < window_mm) | (d > total - window_mm)] = 0.0

    def sharpest(sel, default):
        idx = np.flatnonzero(sel)
        if len(idx) == 0:
            return default
        k = idx[np.argmax(turn[idx])]
        return int(k) if turn[k] >= min_turn_deg else default

    return sharpest(d <= reach * total, 0), sharpest(d >= (1 - reach) * total, len(free) - 1)


def _without_pinches(side: Mesh) -> Mesh:
    """The largest piece of the side less the triangles at vertices where its boundary
    touches itself, so its outer boundary is one simple loop."""
    def largest(mesh):
        comp = mesh.face_components()
        return mesh.submesh(comp == np.argmax(np.bincount(comp, weights=mesh.face_areas())))[0]

    side = largest(side)
    for _ in range(10):
        he = side.half_edges()
        b = he.directed[he.use_count() == 1]
        pinch = np.flatnonzero(np.bincount(b[:, 0], minlength=side.n_points) > 1)
        if len(pinch) == 0:
            break
        side = largest(side.submesh(~np.isin(side.faces, pinch).any(axis=1))[0])
    return side


def _chart_of_side(side: Mesh, annulus: np.ndarray, free: np.ndarray, corners=None):
    """(s, t) of every vertex of one side, whose outer boundary goes round the square once.

    The rim is four arcs: the annulus (s = 0, t from 0 to 1), the commissural edge at the
    second commissure (t = 1), the free edge proper (s = 1) and the commissural edge at
    the first (t = 0), split at ``corners`` (indices into ``free``, from
    `commissural_corners`). Round the side's outer boundary loop, each vertex takes the
    rim position tau in [0, 4) of its nearest rim point (a unit per arc, by arc length);
    tau is made non-decreasing along the loop (the boundary of a side trimmed off its rim
    may jitter back a little), and mapped onto the square's edges. A monotone boundary map
    onto a convex polygon with positive weights is an embedding: the chart cannot fold.
    Returns (uv, the side's mesh: `_without_pinches` of it).
    """
    side = _without_pinches(side)
    loops = side.boundary_loops()
    if not loops:
        raise MeshError("a leaflet side has no boundary: its two sides were not told apart.")
    loop = max(loops, key=lambda l: polyline_length(side.points[l]))

    def frac(c):
        d = _arclength(c)
        return d / max(d[-1], 1e-12)

    i1, i2 = corners if corners is not None else (0, len(free) - 1)
    pieces = [annulus, free[i2:][::-1], free[i1:i2 + 1][::-1], free[:i1 + 1][::-1]]
    rim = np.vstack([p for p in pieces if len(p) > 1])
    tau = np.concatenate([k + frac(p) for k, p in enumerate(pieces) if len(p) > 1])
    _, nearest = cKDTree(rim).query(side.points[loop])
    tau_loop = tau[nearest]
    # run the loop the way tau grows, from the vertex nearest the first commissure
    step = np.angle(np.exp(1j * np.pi / 2 * np.diff(np.r_[tau_loop, tau_loop[:1]])))
    if step.sum() < 0:
        loop, tau_loop = loop[::-1], tau_loop[::-1]
    start = int(np.argmin(np.minimum(tau_loop, 4.0 - tau_loop)))
    loop, tau_loop = np.roll(loop, -start), np.roll(tau_loop, -start)
    jumps = np.diff(tau_loop)
    unwrapped = tau_loop - 4.0 * np.r_[0, np.cumsum(jumps > 2.0)] + 4.0 * np.r_[0, np.cumsum(jumps < -2.0)]
    unwrapped -= 4.0 * np.floor(unwrapped[0] / 4.0 + 0.5)
    mono = np.clip(np.maximum.accumulate(unwrapped), 0.0, 4.0)
    # Each arc of the square is the run of loop vertices nearest that arc of the rim;
    # along it the vertices are spread by the loop's own arc length (nearest rim points
    # bunch where the trimmed boundary is not parallel to the rim).
    piece = np.minimum(np.floor(mono), 3).astype(int)
    seg = np.linalg.norm(side.points[np.roll(loop, -1)] - side.points[loop], axis=1)
    along = np.r_[0.0, np.cumsum(seg)]  # along[i]: from the loop's start to vertex i; along[-1] the whole loop
    uv = np.empty((len(loop), 2))
    edges = ((lambda x: 0 * x, lambda x: x), (lambda x: x, lambda x: 1 + 0 * x),
             (lambda x: 1 + 0 * x, lambda x: 1 - x), (lambda x: 1 - x, lambda x: 0 * x))
    for k, (s_of, t_of) in enumerate(edges):
        idx = np.flatnonzero(piece == k)
        if len(idx) == 0:
            continue
        later = np.flatnonzero(piece > k)
        end = along[later[0]] if len(later) else along[-1]
        x = (along[idx] - along[idx[0]]) / max(end - along[idx[0]], 1e-12)
        uv[idx] = np.stack([s_of(x), t_of(x)], 1)
    return harmonic_chart(side, loop, uv), side


def _gaps(s, t, grid: int = 48):
    """(s, t) of the cells of a grid over the chart with no sample near (holes, corners)."""
    g = (np.arange(grid) + 0.5) / grid
    S, T = np.meshgrid(g, g, indexing="ij")
    cells = np.stack([S.ravel(), T.ravel()], 1)
    d, _ = cKDTree(np.stack([s, t], 1)).query(cells)
    empty = d > 1.5 / grid
    return cells[empty, 0], cells[empty, 1]


def _fit_leaflet(name, sides: LeafletSides, arcs, axes: ValveAxes, settings, stage_reports,
                 input_locator: SurfaceLocator) -> ChartLeaflet:
    annulus, free = arcs
    atrial_full, _ = sides.side(ATRIAL)
    ventricular, _ = sides.side(VENTRICULAR)
    # The chart covers the atrial side less a band along the rim: there the two sides
    # curl round into the rounded edge and no longer pair across the leaflet, so the
    # model's surfaces stop where its samples stop instead of extrapolating (the rims
    # themselves are the annulus / free-edge curves).
    band = max(settings.rim_band_mm, 1.0 * sides.thickness_mm)
    away = cKDTree(np.vstack([annulus, free])).query(atrial_full.points)[0] > band
    inner = np.all(away[atrial_full.faces], axis=1)
    if inner.sum() < 32:
        raise MeshError(f"leaflet {name!r} has almost nothing more than {band:.2f} mm from its rim; "
                        "give a finer mesh.")
    atrial, _ = atrial_full.submesh(inner)
    corners = commissural_corners(free, window_mm=max(1.5, 2.0 * band))
    uv, atrial = _chart_of_side(atrial, annulus, free, corners)
    areas = atrial.face_areas()
    folded = folded_fraction(atrial.faces, uv, areas)
    # medial samples: atrial vertices paired with the ventricular side
    idx = np.arange(atrial.n_points)
    rng = np.random.default_rng(settings.seed)
    max_samples = 20000
    if len(idx) > max_samples:
        idx = np.sort(rng.choice(idx, max_samples, replace=False))
    if len(idx) < 64:
        raise MeshError(f"leaflet {name!r} has only {len(idx)} vertices away from its rim; give a finer mesh.")
    p = atrial.points[idx]
    locator = SurfaceLocator(ventricular)
    q = locator.query(p)
    thick = q.distance
    med = 0.5 * (p + q.points)
    keep = thick < 4.0 * np.median(thick)  # a ventricular hole would pair across the leaflet
    idx, p, med, thick = idx[keep], p[keep], med[keep], thick[keep]
    weights = atrial.vertex_areas()[idx]
    s_, t_ = uv[idx, 0], uv[idx, 1]
    width = 0.5 * (polyline_length(annulus, closed=False) + polyline_length(free, closed=False))
    area = float(areas.sum())
    spacing = np.sqrt(area / max(atrial.n_points, 1))
    K, L = settings.K, settings.L
    if K is None or L is None:
        k_auto, l_auto = chart_orders(len(idx), area / max(width, 1e-9), width, spacing,
                                      feature_mm=settings.chart_feature_mm)
        k_auto, l_auto = covered_orders(s_, t_, min(k_auto, 16), min(l_auto, 32), min_per_cell=1, max_empty=0.05)
        K = k_auto if K is None else K
        L = l_auto if L is None else L
    local = axes.to_local(med)
    spec = settings.spectral_settings(K, L)
    # FISTA's support is settled long before 1e-6; the debiasing least squares on it then
    # gives the same fields (measured on the closed-valve family) at a third of the cost
    spec.tol = max(spec.tol, 1e-5)
    atrial_fitter = ChartFitter(s_, t_, weights, K, L, spec, _gaps)
    medial = {k: atrial_fitter.fit(local[:, j]) for j, k in enumerate(MEDIAL)}
    leaf = ChartLeaflet(name, medial, None, axes, 1.0, annulus, free[corners[0]:corners[1] + 1],
                        np.stack([annulus[0], annulus[-1]]))
    # orient the medial normal towards the atrial side
    m, n, _ = leaf.mid_sheet(s_, t_)
    if np.mean(np.einsum("ij,ij->i", p - m, n)) < 0:
        leaf.normal_sign = -1.0
        n = -n
    # Thickness, second pass: each side's offset from the smooth mid-sheet along its
    # normal. A closest-point distance between two rough (noisy, voxel-stepped) sides
    # picks the nearest bump and so runs thin; offsets along a smooth normal average the
    # roughness out. The ventricular offsets are fitted as a field, the thickness at each
    # atrial sample is its offset less that field, and its logarithm is modelled.
    offset_a = np.einsum("ij,ij->i", p - m, n)
    v_idx = np.arange(ventricular.n_points)
    if len(v_idx) > max_samples:
        v_idx = np.sort(rng.choice(v_idx, max_samples, replace=False))
    vp = ventricular.points[v_idx]
    foot = SurfaceLocator(atrial).query(vp)
    v_uv = np.einsum("ij,ijk->ik", foot.barycentric, uv[atrial.faces[foot.face]])
    inside = (foot.distance < 1.5 * np.median(thick)) & np.all((v_uv > 0) & (v_uv < 1), axis=1)
    if inside.sum() < 64:
        raise MeshError(f"leaflet {name!r}: only {int(inside.sum())} vertices of its ventricular side lie across "
                        "the leaflet from its atrial side; is it a thin leaflet with two sides?")
    mv, nv, _ = leaf.mid_sheet(v_uv[inside, 0], v_uv[inside, 1])
    offset_v = np.einsum("ij,ij->i", vp[inside] - mv, nv)
    v_weights = ventricular.vertex_areas()[v_idx][inside]
    ventricular_offset = ChartFitter(v_uv[inside, 0], v_uv[inside, 1], v_weights, K, L, spec, _gaps).fit(offset_v)
    across = offset_a - ventricular_offset.evaluate(s_, t_)
    # a side pair closer than a tenth of the leaflet's thickness is a defect of the input
    floor = 0.1 * float(np.median(across))
    if floor <= 0:
        raise MeshError(f"leaflet {name!r}: its sides do not lie either side of its mid-sheet; is it a thin "
                        "leaflet with two sides?")
    leaf.log_thickness = atrial_fitter.fit(np.log(np.maximum(across, floor)))
    leaf.partition = sides
    leaf.report = {"orders": [int(K), int(L)], "samples": int(len(idx)), "chart_folded_fraction": folded,
                   "rim_band_mm": band, "commissural_edges_mm": [float(_arclength(free[:corners[0] + 1])[-1]),
                                                                 float(_arclength(free[corners[1]:])[-1])]}
    stage_reports[f"chart/{name}"] = leaf.report
    leaf.quality = leaflet_quality(leaf, sides.mesh, folded, settings, locator=input_locator)
    return leaf


def straighten_ends(arc: np.ndarray, end_mm: float, fit_mm: float) -> np.ndarray:
    """Replace the last ``end_mm`` at each end of an arc by the quadratic that fits the
    ``fit_mm`` before it, extrapolated: where a rim turns a corner (an annulus arc into
    its commissural edge) the traced curve rounds it off, which would pull the
    commissures inwards."""
    arc = np.asarray(arc, float).copy()
    d = _arclength(arc)
    if d[-1] < 3 * (end_mm + fit_mm):
        return arc
    for flip in (False, True):
        u = d[-1] - d[::-1] if flip else d
        a = arc[::-1] if flip else arc
        fit = (u >= end_mm) & (u <= end_mm + fit_mm)
        coef = np.polynomial.polynomial.polyfit(u[fit], a[fit], 2)
        head = u < end_mm
        a[head] = np.polynomial.polynomial.polyval(u[head], coef).T
        arc = a[::-1] if flip else a
    return arc


def _ray_thickness(mesh: Mesh, points, normals, reach):
    """Thickness by rays: the distance between the first hits of the input surface along
    +normal and -normal from each medial point (NaN where a ray misses)."""
    from vtkmodules.vtkCommonCore import vtkPoints
    from vtkmodules.vtkFiltersFlowPaths import vtkModifiedBSPTree

    from .mesh import to_vtk

    # only the triangles the rays can reach, so the check costs little on a fine mesh
    near = np.isfinite(cKDTree(points).query(mesh.face_centroids(), distance_upper_bound=float(np.max(reach)) + 1.0)[0])
    tree = vtkModifiedBSPTree()
    tree.SetDataSet(to_vtk(mesh.submesh(near)[0]))
    tree.BuildLocator()
    out = np.full(len(points), np.nan)
    hits = vtkPoints()
    for k, (p, n, r) in enumerate(zip(points, normals, reach)):
        ends = []
        for sign in (1.0, -1.0):
            hits.Reset()
            tree.IntersectWithLine(p, p + sign * r * n, 1e-9, hits, None)
            if hits.GetNumberOfPoints() == 0:
                break
            ends.append(np.array(hits.GetPoint(0)))
        if len(ends) == 2:
            out[k] = float(np.linalg.norm(ends[0] - ends[1]))
    return out


def leaflet_quality(leaf: ChartLeaflet, mesh: Mesh, folded: float, settings, n_check: int = 300,
                    locator: SurfaceLocator | None = None) -> dict:
    """Self-check of one leaflet's model against its input surface (mm)."""
    surf = leaf.surfaces(None, 40, 80)
    locator = locator or SurfaceLocator(mesh)
    # the chart's own surfaces (the rim rows stand a rounded edge in for a shell's end)
    d = np.concatenate([locator.query(surf[side].points[surf[side].point_data["rim"] == 0]).distance
                        for side in ("atrial", "ventricular")])
    rng = np.random.default_rng(0)
    s = rng.uniform(0.1, 0.9, n_check)
    t = rng.uniform(0.1, 0.9, n_check)
    m, n, thick = leaf.mid_sheet(s, t)
    ray = _ray_thickness(mesh, m, n, np.maximum(3.0 * np.abs(thick), 1.0))
    ok = np.isfinite(ray)
    diff = thick[ok] - ray[ok]
    return {"reconstruction_mean_mm": float(d.mean()), "reconstruction_p95_mm": float(np.percentile(d, 95)),
            "reconstruction_max_mm": float(d.max()), "folded_fraction": float(folded),
            "thickness_check_median_mm": float(np.median(diff)) if ok.any() else float("nan"),
            "thickness_check_p95_mm": float(np.percentile(np.abs(diff), 95)) if ok.any() else float("nan"),
            "thickness_check_rays": int(ok.sum()), "thickness_median_mm": float(np.median(thick)),
            "negative_thickness_fraction": float(np.mean(surf["medial"].point_data["thickness"] <= 0))}


def quality_warnings(name: str, q: dict) -> list[str]:
    """Sentences for every self-check of one leaflet that is out of bounds."""
    out = []
    b = QUALITY_BOUNDS
    if q.get("reconstruction_mean_mm", 0) > b["reconstruction_mean_mm"]:
        out.append(f"{name}: the reconstructed surfaces lie {q['reconstruction_mean_mm']:.2f} mm (mean) from the "
                   f"input (bound {b['reconstruction_mean_mm']} mm): the model does not follow this leaflet.")
    if q.get("reconstruction_p95_mm", 0) > b["reconstruction_p95_mm"]:
        out.append(f"{name}: 5% of the reconstructed surface lies more than {q['reconstruction_p95_mm']:.2f} mm from "
                   f"the input (bound {b['reconstruction_p95_mm']} mm).")
    if q.get("folded_fraction", 0) > b["folded_fraction"]:
        out.append(f"{name}: {q['folded_fraction']:.1%} of the leaflet folds over in its domain "
                   f"(bound {b['folded_fraction']:.0%}): its parametrisation is not one-to-one.")
    med = q.get("thickness_check_median_mm")
    if med is not None and np.isfinite(med) and \
            abs(med) > b["thickness_check_relative"] * max(q.get("thickness_median_mm", 0), 0.05):
        out.append(f"{name}: the model's thickness differs by {med:+.2f} mm (median) from rays cast through the "
                   f"input (bound {b['thickness_check_relative']:.0%} of {q['thickness_median_mm']:.2f} mm).")
    if q.get("free_edge_height_mm", -np.inf) > b["free_edge_height_mm"]:
        out.append(f"{name}: its free edge lies {q['free_edge_height_mm']:.1f} mm above the annulus, on the atrial "
                   f"side (bound {b['free_edge_height_mm']} mm): a leaflet upside down or not of this valve, or a "
                   "severe prolapse; check the segments.")
    if q.get("commissure_gap_mm", 0) > q.get("commissure_gap_bound_mm", np.inf):
        out.append(f"{name}: one end of its annulus arc lies {q['commissure_gap_mm']:.1f} mm from every other "
                   f"leaflet's (bound {q['commissure_gap_bound_mm']:.1f} mm: 2 mm and three thicknesses): the "
                   "leaflets do not meet at a commissure. Are they of one valve, and all given?")
    if q.get("overlap_fraction", 0) > b["overlap_fraction"]:
        out.append(f"{name}: {q['overlap_fraction']:.1%} of it lies inside another leaflet (bound "
                   f"{b['overlap_fraction']:.0%}): leaflets of one valve touch but do not pass through each other. "
                   "Check the segments (one segmented into the other, or placed wrongly).")
    if q.get("thickness_check_rays", 1) == 0:
        out.append(f"{name}: no ray through the model's mid-sheet hit both sides of the input: thickness unchecked.")
    if q.get("negative_thickness_fraction", 0) > b["negative_thickness_fraction"]:
        out.append(f"{name}: {q['negative_thickness_fraction']:.2%} of the thickness field is <= 0 "
                   f"(bound {b['negative_thickness_fraction']:.1%}).")
    return out
