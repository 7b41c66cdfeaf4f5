"""Rims of leaflets given apart: each leaflet's rim loop on the tip of its rounded edge,
split into its annulus arc and free edge (by the valve's outer envelope, or along a given
annulus curve), the arcs met at the commissures and joined into the valve's annulus ring.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from .errors import InputError, MeshError
from .measures import best_fit_plane, join_arcs, polyline_length, resample_closed
from .rims import fit_cap_tips, smooth_curve
from .sheet import LeafletSides

if TYPE_CHECKING:
    from .leaflets import ValveAxes


def rim_curve(sides: LeafletSides) -> np.ndarray:
    """The rim loop moved onto the tip of the leaflet's rounded edge, evenly resampled."""
    mesh = sides.mesh
    # 720 points: a rim of 100 mm every 0.14 mm, finer than the noise the tip fit averages
    loop = smooth_curve(mesh.points[sides.rim], closed=True, harmonics=64, n=720)
    normal = _edge_normals(sides, loop)
    dots = np.abs(np.einsum("ij,ij->i", mesh.face_normals(), sides.sheet_normal))
    cap = np.unique(mesh.faces[dots < 0.8].ravel())
    if len(cap) < 10:
        return loop
    # the rim runs along the leaflet's edge: "outwards" is away from the leaflet's body
    centre = mesh.points.mean(axis=0)
    tangent = np.gradient(loop, axis=0)
    out_dir = np.cross(tangent, normal)
    out_dir /= np.maximum(np.linalg.norm(out_dir, axis=1, keepdims=True), 1e-300)
    # the body's local centre from a subsample: only the side of the rim it lies on matters
    sub = mesh.points[::max(1, mesh.n_points // 20000)]
    body = cKDTree(sub).query_ball_point(loop, 3.0 * sides.thickness_mm)
    for k, idx in enumerate(body):
        inner = sub[idx].mean(axis=0) if len(idx) else centre
        if (loop[k] - inner) @ out_dir[k] < 0:
            out_dir[k] *= -1
    window = max(1.5 * sides.thickness_mm, 4.0 * float(np.mean(np.linalg.norm(np.diff(loop, axis=0), axis=1))))
    tips = fit_cap_tips(loop, normal, out_dir, mesh.points[cap], cKDTree(mesh.points[cap]), window, len(loop),
                        cap_radius_mm=0.5 * sides.thickness_mm)
    return smooth_curve(tips, closed=True, harmonics=64)


#: Cosine of the largest angle between the two sides' normals next to a rim point for their
#: mean to be used: beyond it (a leaflet's corner, a cut across it) the sides there are
#: not parallel, and their mean is no normal of the sheet.
MAX_TILT_COS = float(np.cos(np.radians(60.0)))


def _edge_normals(sides: LeafletSides, loop: np.ndarray) -> np.ndarray:
    """The sheet's unit normal (towards the atrial side) at each rim point, from the two
    sides' own triangles next to the rim: per side the mean of its outward normals (the
    ventricular ones turned over), weighted by area and closeness (Gaussian, half a
    thickness wide), then the two sides' alike.

    The tip of the rounded edge is the cap's extreme across the rim, square to this
    normal: a normal tilted by a few degrees slides the tip round the cap by half the
    thickness times the tilt. The sheet normal estimate (`sheet.sheet_normals`) averages
    over a few thicknesses, so where the leaflet curves towards its edge it is tilted
    there (5 deg median on FE-resolution phantoms, putting their annulus 0.04 mm high;
    1 deg from the sides). Where a side has no triangle near, or the two sides' normals
    differ by over 60 deg (`MAX_TILT_COS`), the sheet normal is kept.
    """
    from .sheet import ATRIAL, VENTRICULAR

    mesh = sides.mesh
    vertex_normal = mesh.vertex_sums(sides.sheet_normal)
    fallback = vertex_normal[cKDTree(mesh.points).query(loop)[1]]
    fallback /= np.maximum(np.linalg.norm(fallback, axis=1, keepdims=True), 1e-300)
    cross = mesh.face_cross()
    unit = cross / np.maximum(np.linalg.norm(cross, axis=1), 1e-300)[:, None]
    centroids = mesh.face_centroids()
    width = sides.thickness_mm
    per_side = []
    for label, sign in ((ATRIAL, 1.0), (VENTRICULAR, -1.0)):
        # the side proper: a cap's triangles face across the rim
        sel = (sides.labels == label) & (sign * np.einsum("ij,ij->i", unit, sides.sheet_normal) > 0.8)
        if not sel.any():
            return fallback
        centres, signed = centroids[sel], sign * cross[sel]
        # the (rim point, triangle) pairs within reach, a stretch of the rim at a time: a
        # fine mesh has thousands of triangles by each rim point, too many for a loop over
        # the points, and all 720 points' pairs at once would take 100 MB a side
        tree, n = cKDTree(centres), np.zeros((len(loop), 3))
        for part in np.array_split(np.arange(len(loop)), 8):
            pairs = cKDTree(loop[part]).sparse_distance_matrix(tree, 2.0 * width, output_type="ndarray")
            weight = np.exp(-0.5 * pairs["v"] ** 2 / (0.5 * width) ** 2)
            for c in range(3):
                n[part, c] = np.bincount(pairs["i"], weight * signed[pairs["j"], c], minlength=len(part))
        per_side.append(n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300))
    # each side alike: the nearer side's triangles must not outweigh the other's
    both = per_side[0] + per_side[1]
    ok = (np.linalg.norm(per_side[0], axis=1) > 0.5) & (np.linalg.norm(per_side[1], axis=1) > 0.5) & \
        (np.einsum("ij,ij->i", per_side[0], per_side[1]) > MAX_TILT_COS) & (np.einsum("ij,ij->i", both, fallback) > 0)
    out = fallback.copy()
    out[ok] = both[ok] / np.linalg.norm(both[ok], axis=1, keepdims=True)
    return out


def at_fractions(curve: np.ndarray, fractions) -> np.ndarray:
    """Points of an open curve at the given fractions of its arc length."""
    f = arclength(curve)
    f = f / max(f[-1], 1e-12)
    return np.stack([np.interp(fractions, f, curve[:, k]) for k in range(3)], 1)


def arclength(c: np.ndarray) -> np.ndarray:
    """Cumulative arc length (mm) along an open polyline, from 0 at its first point."""
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))]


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


def straighten_ends(arc: np.ndarray, end_mm: float, fit_mm: float) -> np.ndarray:
    """Replace the last ``end_mm`` at each end of an arc by the quadratic that fits the
    ``fit_mm`` before it, extrapolated: where a rim turns a corner (an annulus arc into
    its commissural edge) the traced curve rounds it off, which would pull the
    commissures inwards."""
    arc = np.asarray(arc, float).copy()
    d = arclength(arc)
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
    return [((s + first) % n, e - s) for s, e in zip(starts, ends, strict=True)]


def _close_gaps(mask: np.ndarray, max_gap: int, allowed: np.ndarray) -> np.ndarray:
    """Fill circular runs of False no longer than ``max_gap`` that lie wholly where
    ``allowed`` (a rim that wanders off the envelope and back, not one that leaves it)."""
    out = mask.copy()
    for start, length in _runs(~mask):
        idx = (start + np.arange(length)) % len(mask)
        if length <= max_gap and length < len(mask) and allowed[idx].all():
            out[idx] = True
    return out


def _near(off: np.ndarray, rim: np.ndarray, tolerance_mm: float, gap_mm: float) -> np.ndarray:
    """Rim points within ``tolerance_mm`` of the annulus (offsets ``off``), gaps up to
    ``gap_mm`` closed where the rim stays within three tolerances."""
    max_gap = max(2, int(gap_mm * len(rim) / max(polyline_length(rim), 1e-9)))
    return _close_gaps(off <= tolerance_mm, max_gap, off <= 3.0 * tolerance_mm)


def _turning_deg(curve: np.ndarray, d: np.ndarray, at: np.ndarray, window_mm: float) -> np.ndarray:
    """How far (deg) the polyline ``curve`` (arc length ``d``, mm) turns at the points
    ``at``: the angle between the chords to them from ``window_mm`` before and on to
    ``window_mm`` after."""
    prev = np.searchsorted(d, d[at] - window_mm).clip(0, len(curve) - 1)
    nxt = np.searchsorted(d, d[at] + window_mm).clip(0, len(curve) - 1)
    a, b = curve[at] - curve[prev], curve[nxt] - curve[at]
    cos = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _trimmed_at_corners(rim: np.ndarray, start: int, length: int, window_mm: float,
                        min_turn_deg: float = 35.0) -> tuple[int, int]:
    """The run ``start, length`` of the closed rim loop ``rim`` cut back, at either end, to
    the rim's sharpest turn within two windows of that end (when it turns by more than
    ``min_turn_deg`` over ``window_mm`` either side).

    The commissure is where the annulus turns into the commissural edge: a corner of the
    leaflet's rim. Points within a tolerance of the annulus run on a little way round that
    corner, and an arc that ends past it pulls the commissure off the annulus.
    """
    n = len(rim)
    loop = np.vstack([rim, rim, rim])  # the middle copy, with room to look past either end
    d = arclength(loop)
    run = start + n + np.arange(length)
    turn = _turning_deg(loop, d, run, window_mm)
    along = d[run] - d[run[0]]
    head = np.flatnonzero(along <= 2.0 * window_mm)
    tail = np.flatnonzero(along >= along[-1] - 2.0 * window_mm)
    first, last = 0, length - 1
    if len(head) and turn[head].max() >= min_turn_deg:
        first = int(head[np.argmax(turn[head])])
    if len(tail) and turn[tail].max() >= min_turn_deg:
        last = int(tail[np.argmax(turn[tail])])
    if last - first + 1 < length // 2:  # not corners of an annulus arc: leave the run as it is
        return start, length
    return (start + first) % n, last - first + 1


def _arcs_of(name: str, rim: np.ndarray, on: np.ndarray, arc_sigma_mm: float, annulus: str,
             at_corners: bool = False):
    """(annulus arc, free edge) of one leaflet's rim loop, the annulus being the longest
    run of ``on`` (rim points on the ``annulus``, words for messages), cut back to the
    rim's corners when ``at_corners`` (`_trimmed_at_corners`: for the final arcs only, as
    the envelope is settled on whole runs); both run from the same commissure (the
    annulus arc's first point)."""
    runs = _runs(on)
    if not runs:
        raise MeshError(f"no part of leaflet {name!r}'s rim lies on {annulus}: it does not reach the annulus. "
                        "Are the leaflets of one valve, placed together?")
    start, length = max(runs, key=lambda r_: r_[1])
    n = len(rim)
    if length >= n - 2:
        raise MeshError(f"leaflet {name!r}'s whole rim lies on {annulus}, so its annulus and free edge cannot "
                        "be told apart (a leaflet alone, or leaflets far apart?).")
    if at_corners:
        start, length = _trimmed_at_corners(rim, start, length, arc_sigma_mm)
    ann_idx = (start + np.arange(length)) % n
    free_idx = (start + length + np.arange(n - length)) % n
    ann = straighten_ends(smooth_arc(rim[ann_idx], arc_sigma_mm), 2 * arc_sigma_mm, 4 * arc_sigma_mm)
    fre = smooth_arc(rim[np.r_[ann_idx[-1], free_idx, ann_idx[0]]][::-1], arc_sigma_mm)
    if np.linalg.norm(fre[0] - ann[0]) > np.linalg.norm(fre[-1] - ann[0]):
        fre = fre[::-1]
    return ann, fre


def rims_from_ring(curves: dict, ring: np.ndarray, tolerance_mm: float, settle_mm: float,
                   arc_sigma_mm: float = 0.75, gap_mm: float = 5.0):
    """Annulus arc / free edge of each leaflet's rim loop from a given annulus curve.

    A leaflet's annulus arc is first the longest run of its rim within ``tolerance_mm`` of
    the ring (`_near`). A ring traced by hand lies off the rim by about the same all along
    (e.g. on the hinge line), while the rim leaves it at the commissures: the arc is then
    the run within that typical offset (the run's median) plus twice ``settle_mm``, so it stops
    where the rim turns away instead of running on along the commissural edges. Returns
    the same as `split_rims`, the centre and axis being the ring's best-fit plane (sign
    not yet known).
    """
    ring = np.asarray(ring, float)
    dense = resample_closed(ring, max(720, 4 * len(ring)))
    tree = cKDTree(dense)
    arcs = {}
    for name, c in curves.items():
        off = tree.query(c)[0]
        where = f"the given annulus curve (within {tolerance_mm:.1f} mm)"
        first, _ = _arcs_of(name, c, _near(off, c, tolerance_mm, gap_mm), arc_sigma_mm, where)
        typical = float(np.median(tree.query(first)[0]))
        near = _near(off, c, min(tolerance_mm, typical + 2.0 * settle_mm), gap_mm)
        arcs[name] = _arcs_of(name, c, near, arc_sigma_mm, where, at_corners=True)
    centre, axis = best_fit_plane(ring)
    return arcs, centre, axis, dense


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

        def cyl(p, centre=centre, axis=axis, e1=e1, e2=e2):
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
        arcs, ons = {}, {}
        for name, c in curves.items():
            ph, rr, hh = cyl(c)
            bb = ((ph + np.pi) / (2 * np.pi) * bins).astype(int) % bins
            off = np.hypot(R[bb] - rr, H[bb] - hh)
            ons[name] = _near(off, c, tolerance_mm, gap_mm)
            arcs[name] = _arcs_of(name, c, ons[name], arc_sigma_mm, "the valve's outer boundary")
        ring = join_arcs([a for a, _ in arcs.values()], max_gap_fraction=0.25)
        plane_pts = ring if ring is not None else np.vstack([a for a, _ in arcs.values()])
        new_centre, normal = best_fit_plane(plane_pts)
        normal = normal if normal @ axis >= 0 else -normal
        if np.linalg.norm(new_centre - centre) < 1e-3 and np.arccos(min(1.0, normal @ axis)) < 1e-3:
            break
        centre, axis = new_centre, normal
    arcs = {name: _arcs_of(name, c, ons[name], arc_sigma_mm, "the valve's outer boundary", at_corners=True)
            for name, c in curves.items()}
    ring = join_arcs([a for a, _ in arcs.values()], max_gap_fraction=0.25)
    return arcs, centre, axis, ring


def _ring_series(phi: np.ndarray, harmonics: int) -> np.ndarray:
    return np.column_stack([np.ones_like(phi)] + [f(k * phi) for k in range(1, harmonics + 1) for f in (np.cos, np.sin)])


def join_ring(arcs, axes: ValveAxes, harmonics: int = 6, max_gap_fraction: float = 0.25) -> np.ndarray | None:
    """The annulus ring of leaflets given apart: their annulus arcs joined round the valve
    axis, or None when they do not close up (`measures.join_arcs`).

    The annulus is a smooth closed curve: its radius and height about the axis are fitted
    as Fourier series in the angle (``harmonics``). Where an arc's end dives inside that
    curve by more than three robust deviations of the fit (a rim turning into a
    commissural edge, or a leaflet cut apart short of its commissure), the end is not
    annulus and is dropped, and the curve refitted, until no end dives; the gaps between
    arcs are then filled with the fitted curve, corrected linearly to meet both ends. A
    straight chord would cut inside the ring and shorten the commissural diameter.
    """
    ring = join_arcs(arcs, max_gap_fraction=max_gap_fraction)
    if ring is None:
        return None
    # the arcs in ring order and direction, as join_arcs laid them
    tree = cKDTree(ring)
    placed = []
    for a in (np.asarray(a, float) for a in arcs):
        first, last = tree.query(a[[0, -1]])[1]
        placed.append((min(first, last), a if first <= last else a[::-1]))
    arcs = [a for _, a in sorted(placed, key=lambda x: x[0])]

    def polar(points):
        local = axes.to_local(points)
        return np.arctan2(local[:, 1], local[:, 0]), np.hypot(local[:, 0], local[:, 1]), local[:, 2]

    spans = [(0, len(a)) for a in arcs]
    for _ in range(6):
        phi, radius, height = (np.concatenate(x) for x in zip(*(polar(a[lo:hi]) for a, (lo, hi) in zip(arcs, spans, strict=True)), strict=True))
        keep = np.ones(len(phi), bool)
        for _ in range(3):  # robust: refit without the points far off the curve
            coef = np.linalg.lstsq(_ring_series(phi[keep], harmonics), np.column_stack([radius, height])[keep],
                                   rcond=None)[0]
            res = radius - _ring_series(phi, harmonics) @ coef[:, 0]
            scale = max(1.4826 * float(np.median(np.abs(res[keep] - np.median(res[keep])))), 0.02)
            keep = np.abs(res) <= 3.0 * scale
        new = []
        for a, (lo, hi) in zip(arcs, spans, strict=True):
            ph, r, _ = polar(a)
            inside = r - _ring_series(ph, harmonics) @ coef[:, 0] < -3.0 * scale
            limit = len(a) // 4
            while lo < limit and inside[lo]:
                lo += 1
            while hi > len(a) - limit and inside[hi - 1]:
                hi -= 1
            new.append((lo, hi))
        if new == spans:
            break
        spans = new
    trimmed = [a[lo:hi] for a, (lo, hi) in zip(arcs, spans, strict=True)]
    pieces = []
    for i, a in enumerate(trimmed):
        pieces.append(a)
        b = trimmed[(i + 1) % len(trimmed)]
        pa, ra, za = polar(a[-1:])
        pb, rb, zb = polar(b[:1])
        step = float(np.median(np.linalg.norm(np.diff(a, axis=0), axis=1)))
        n = int(np.ceil(np.linalg.norm(b[0] - a[-1]) / max(step, 1e-9)))
        if n < 2:
            continue
        span = np.angle(np.exp(1j * (pb[0] - pa[0])))  # the short way round
        f = np.linspace(0.0, 1.0, n + 1)[1:-1]
        ang = pa[0] + span * f
        fit = _ring_series(ang, harmonics) @ coef
        ends = _ring_series(np.array([pa[0], pa[0] + span]), harmonics) @ coef
        want = np.array([[ra[0], za[0]], [rb[0], zb[0]]])
        fit += (1 - f)[:, None] * (want[0] - ends[0]) + f[:, None] * (want[1] - ends[1])
        pieces.append(axes.to_input(np.column_stack([fit[:, 0] * np.cos(ang), fit[:, 0] * np.sin(ang), fit[:, 1]])))
    return np.vstack(pieces)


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


def commissural_corners(free: np.ndarray, window_mm: float = 1.5, min_turn_deg: float = 30.0,
                        reach: float = 0.35) -> tuple[int, int]:
    """Where a leaflet's rim, after the annulus, turns from its commissural edges onto the
    free edge proper: the sharpest turn within the first and last ``reach`` of the arc
    (indices into ``free``; 0 / len-1 when the rim turns less than ``min_turn_deg``,
    i.e. there is no commissural edge to speak of).

    The free edge may rise steeply towards a commissure high on the saddle, so the rim
    turns there by less than at a low one: 34 deg over 2 mm on the three-leaflet
    phantoms' high commissure, 38-58 deg at the others and on the 3-D TEE sample. Missed,
    the chart's free edge runs on up the commissural edge, and the commissural edges
    meeting end-on are taken for coaptation (a base line 39-86% long)."""
    d = arclength(free)
    total = d[-1]
    if total <= 4 * window_mm:
        return 0, len(free) - 1
    turn = _turning_deg(free, d, np.arange(len(free)), window_mm)
    turn[(d < window_mm) | (d > total - window_mm)] = 0.0

    def sharpest(sel, default):
        idx = np.flatnonzero(sel)
        if len(idx) == 0:
            return default
        k = idx[np.argmax(turn[idx])]
        return int(k) if turn[k] >= min_turn_deg else default

    return sharpest(d <= reach * total, 0), sharpest(d >= (1 - reach) * total, len(free) - 1)


def check_annulus_curve(curve, size_mm: float) -> np.ndarray:
    """A given annulus curve as an (n, 3) float array (mm), or InputError saying what is
    wrong with it; ``size_mm`` is the leaflets' extent (bounding-box diagonal)."""
    from .markups import MIN_CURVE_POINTS

    ring = np.asarray(curve, float)
    if ring.ndim != 2 or ring.shape[1] != 3 or len(ring) < MIN_CURVE_POINTS:
        raise InputError(f"the given annulus curve must be (n, 3) points with n >= {MIN_CURVE_POINTS} (got shape {ring.shape}).")
    if not np.isfinite(ring).all():
        raise InputError("the given annulus curve has NaN or infinite coordinates.")
    extent = float(np.linalg.norm(np.ptp(ring, axis=0)))
    if not 0.2 * size_mm <= extent <= 3.0 * size_mm:
        raise InputError(f"the given annulus curve spans {extent:.1f} mm, the leaflets {size_mm:.1f} mm: is it of "
                         "this valve, in the same units and coordinates (LPS mm)?")
    return ring
