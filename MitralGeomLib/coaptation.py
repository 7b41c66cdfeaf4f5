"""Closed-valve measurements: tenting and billow against the annulus surface, and the
coaptation of each pair of neighbouring leaflets, found from where their sides touch.

Tenting and billow follow SlicerHeart's mitral preset: the leaflets seen from the atrium
(a blanket dropped on them: per direction along the annulus plane normal the most atrial
leaflet point) against the annulus "soap bubble" (here the minimal surface of
`measures.minimal_surface`). "Tenting height" is the largest distance of the blanket below
that surface, "Billow height" the largest above it (0 when nothing lies above), measured
along the annulus plane normal; "Tenting volume" / "Billow volume" the volumes between the
two surfaces below / above it, and per leaflet ("Tenting volume - <leaflet>") the part
under that leaflet's share of the blanket. For the height the blanket bridges slits
narrower than a millimetre (a modelled closed valve keeps a hairline one where the leaflets
meet, rims facing up a little below it), and the notch where the leaflets meet is the
deepest point of the coaptation base lines where the leaflets part over the crest.

Coaptation: the part of one leaflet's surface lying within a contact tolerance of its
neighbour's (each leaflet's two sides joined into a closed solid, so a free edge meeting
its neighbour end-on counts), measured on the surfaces evaluated with rows an eighth of a
thickness apart (`contact_grid`). Along each chart column (annulus to free edge) of the
first leaflet the contact is the longest run of touching rows (joined across breaks
shorter than a thickness) that runs down to within two thicknesses of the free edge. Its
base point is where the column parts from the neighbour: the square root of the gap, over
the level it keeps over the contact, extrapolated to zero from the rows just above
(`_parting`; a threshold would put it too high, a fit far up the crest too low). Its margin
point is the contact's end; where that reaches the chart's last row (the chart stops a
rim band short of the free edge, where the model's sides are extrapolated straight to the
rim) the contact runs on to the free edge, whose modelled rim is the tip of the rounded
edge, and the margin is where the rounding starts: half a thickness up the column from
that tip and half a thickness across, square to the column and the rim (`_rim_margins`).
A chart model stops a rim band short of the commissural edges and is least sure over the
two thicknesses before that (and, its sides resolving nothing finer than its feature
size, over one feature more), so where the contact runs to within that of the chart's
first or last columns (and no other contact lies nearer the commissure) the two lines,
less the unsure points, run on to the plane through the commissure (the corner where the
free edge meets the commissural edge) across them: the margin straight, the base line in
its own direction but kept on the band, following the margin's curve (`_to_commissures`;
"... base line extrapolated length" says how much of the base line that is); a break in
the contact whose base points lie within a thickness of each other does not split the
lines.
"Coaptation <L1> - <L2> area (3D)" (the mean of the contact areas on both leaflets, and
the band the lines are carried on over at the commissures),
"... base line length", "... margin line length" (along the touching columns),
"... leaflet distance (median)" (the gap the sides keep where they touch), "... leaflet
distance (min)" (how close the two come anywhere: for leaflets that do not touch within the
tolerance, an open or partly open valve, the pair's only row), "... height
(min|mean|max)" and its 10th-90th percentiles, the height being SlicerHeart's: from points
evenly spaced along the base line the distance to the closest point of the margin line;
"... height uncertainty" how far the base line, and so each height, may be off for the
modelled sides' own error (`height_uncertainty`), and "... area uncertainty" how far the
area may be off for it (the band between the lines: that times the base line's length).
Where a contact ends other than at a commissure (a third leaflet meeting the pair at the
centre of a three-leaflet valve, a gap between the leaflets) the two part side by side,
the gap growing faster across the columns than up them (`_across`); the columns there may
enter the contact from the side, their base points far down the band: those points are no
notch for the tenting height, and at such an end of a run they are not on the base line
either (`_off_the_side`; the margin keeps them).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from .errors import InputError
from .leaflet_rims import arclength, at_fractions, smooth_arc
from .measures import best_fit_plane, minimal_surface, polyline_length, resample_closed, triangle_areas

#: Coaptation height percentiles, SlicerHeart's.
PERCENTILES = (10, 25, 50, 75, 90)
#: Spacing (mm) of the base line's points the heights are measured from.
HEIGHT_STEP_MM = 0.1


class CoaptationLines(NamedTuple):
    """A leaflet pair's coaptation lines ((K, 3) mm, `coaptation_pair`): base and margin
    line (their runs joined), the notch points, and the runs themselves (lists of (K, 3);
    the lines break where the contact does)."""

    base: np.ndarray
    margin: np.ndarray
    notch: np.ndarray
    base_runs: list
    margin_runs: list


def _plane_axes(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e1 = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(normal, e1)


def highest_at(tri_uvh: np.ndarray, query_uv: np.ndarray, cell_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Per query point (Q, 2), the largest height of the triangles (T, 3, 3: u, v, h) over
    it and the index of that triangle; NaN / -1 where no triangle covers it.

    The triangles' bounding boxes are binned on a grid of ``cell_mm``; every (triangle,
    query in a cell of its box) pair is tested with barycentric coordinates at once.
    """
    q = np.asarray(query_uv, float)
    tri = np.asarray(tri_uvh, float)
    best = np.full(len(q), np.nan)
    which = np.full(len(q), -1, np.int64)
    if not len(q) or not len(tri):
        return best, which
    lo = np.minimum(q.min(axis=0), tri[..., :2].reshape(-1, 2).min(axis=0)) - cell_mm
    qc = np.floor((q - lo) / cell_mm).astype(np.int64)
    ncol = int(qc[:, 1].max()) + 2
    key = qc[:, 0] * ncol + qc[:, 1]
    order = np.argsort(key, kind="stable")
    skey = key[order]
    # triangles' cell ranges, clipped to the cells that hold queries
    tmin = np.floor((tri[..., :2].min(axis=1) - lo) / cell_mm).astype(np.int64)
    tmax = np.floor((tri[..., :2].max(axis=1) - lo) / cell_mm).astype(np.int64)
    tmin = np.maximum(tmin, 0)
    tmax[:, 1] = np.minimum(tmax[:, 1], ncol - 1)
    span = np.maximum(tmax - tmin + 1, 0)
    n_cells = span[:, 0] * span[:, 1]
    tid = np.repeat(np.arange(len(tri)), n_cells)
    local = np.arange(n_cells.sum()) - np.repeat(np.cumsum(n_cells) - n_cells, n_cells)
    ci = tmin[tid, 0] + local // np.maximum(span[tid, 1], 1)
    cj = tmin[tid, 1] + local % np.maximum(span[tid, 1], 1)
    ckey = ci * ncol + cj
    start = np.searchsorted(skey, ckey, "left")
    stop = np.searchsorted(skey, ckey, "right")
    count = stop - start
    keep = count > 0
    tid, start, count = tid[keep], start[keep], count[keep]
    pid = order[np.repeat(start, count) + np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)]
    tid = np.repeat(tid, count)
    a, b, c = tri[tid, 0], tri[tid, 1], tri[tid, 2]
    p = q[pid]
    v0, v1, v2 = b[:, :2] - a[:, :2], c[:, :2] - a[:, :2], p - a[:, :2]
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    ok = np.abs(den) > 1e-14
    den = np.where(ok, den, 1.0)
    l1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    l2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    eps = 1e-9
    inside = ok & (l1 >= -eps) & (l2 >= -eps) & (l1 + l2 <= 1 + eps)
    h = a[:, 2] + l1 * (b[:, 2] - a[:, 2]) + l2 * (c[:, 2] - a[:, 2])
    pid, tid, h = pid[inside], tid[inside], h[inside]
    if len(pid):
        o = np.lexsort((h, pid))
        last = np.r_[np.flatnonzero(np.diff(pid[o])), len(o) - 1]
        best[pid[o][last]] = h[o][last]
        which[pid[o][last]] = tid[o][last]
    return best, which


def _bridge(G: np.ndarray, h: np.ndarray, inside: np.ndarray, cell_mm: float, width_mm: float) -> np.ndarray:
    """The height ``h`` over grid points ``G`` (a regular grid of step ``cell_mm``, only
    ``inside`` ones valid) with valleys narrower than ``width_mm`` filled: a grey-level
    closing (the highest, then the lowest over a disc of that diameter)."""
    from scipy.ndimage import maximum_filter, minimum_filter

    r = int(np.floor(0.5 * width_mm / cell_mm))
    if r < 1 or not inside.any():
        return h
    ij = np.rint((G - G[inside].min(axis=0)) / cell_mm).astype(int)
    ij[~inside] = 0
    shape = tuple(ij[inside].max(axis=0) + 1 + 2 * r)
    k = np.arange(-r, r + 1)
    disc = (k[:, None] ** 2 + k[None, :] ** 2) <= r * r
    at = (ij[inside, 0] + r, ij[inside, 1] + r)
    img = np.full(shape, -np.inf)
    img[at] = h[inside]
    up = maximum_filter(img, footprint=disc, mode="constant", cval=-np.inf)
    up[img == -np.inf] = np.inf  # outside the orifice: no part in the lowest
    out = h.copy()
    out[inside] = minimum_filter(up, footprint=disc, mode="constant", cval=np.inf)[at]
    return out


def tenting_measurements(ring: np.ndarray, leaflets: dict, frame: np.ndarray | None = None,
                         cell_mm: float = 0.25, min_cover: float = 0.8, notch_points=None,
                         slit_mm: float = 1.0) -> dict:
    """Tenting and billow (mm, mm*mm*mm) of a closed valve, see the module docstring.

    Parameters
    ----------
    ring : (K, 3) closed annulus curve, mm
    leaflets : {name: Mesh}
        Each leaflet's surfaces seen from the atrium (its atrial side, or the whole solid).
    frame : (3, 3), optional
        Valve frame, its z towards the atrium; without it the atrium is taken on the side
        of the ring away from the leaflets' centre.
    cell_mm : float
        Grid step of the volume integration across the orifice.
    notch_points : (M, 3), optional
        Points known to lie on the blanket where the leaflets meet (the coaptation base
        lines where the leaflets part over the crest, `coaptation_pair`'s "notch"): the
        deepest of them counts for the tenting height.
    slit_mm : float
        For the tenting height the blanket bridges slits and pits narrower than this.
    min_cover : float
        Below this fraction of the orifice covered by leaflets (an open valve) nothing is
        returned: tenting needs a closed valve.
    """
    ring = resample_closed(np.asarray(ring, float), 360)
    c, normal = best_fit_plane(ring)
    allpts = np.vstack([m.points for m in leaflets.values()])
    # the plane normal, turned towards the atrium (away from the leaflets without a frame)
    ref = np.asarray(frame, float)[:, 2] if frame is not None else c - allpts.mean(axis=0)
    up = normal if normal @ ref >= 0 else -normal
    e1, e2 = _plane_axes(up)
    to_uvh = lambda p: np.stack([(p - c) @ e1, (p - c) @ e2, (p - c) @ up], -1)  # noqa: E731
    disc_pts, disc_tris = minimal_surface(resample_closed(ring, 180))
    ring_uv = to_uvh(ring)[:, :2]
    lo, hi = ring_uv.min(axis=0), ring_uv.max(axis=0)
    gu = np.arange(lo[0] + 0.5 * cell_mm, hi[0], cell_mm)
    gv = np.arange(lo[1] + 0.5 * cell_mm, hi[1], cell_mm)
    G = np.stack(np.meshgrid(gu, gv, indexing="ij"), -1).reshape(-1, 2)
    from matplotlib.path import Path as _Path

    G = G[_Path(ring_uv).contains_points(G)]
    annulus_h, _ = highest_at(to_uvh(disc_pts)[disc_tris], G, cell_mm)
    # The top of a closed outward-oriented surface faces the atrium: only triangles facing
    # it (outward normal over 12 deg above the annulus plane) make the blanket, so the
    # walls where the leaflets meet and the ventricular sides drop out (a modelled closed
    # valve keeps a hairline slit there, and its walls a little off vertical would show
    # the free edges far below). The notch where the leaflets meet is then the deepest
    # point of the coaptation base lines, ``notch_points``.
    names = list(leaflets)
    tris, owner, facing_vertex = [], [], []
    for i, n in enumerate(names):
        mesh = leaflets[n]
        keep = mesh.face_normals() @ up > 0.2
        faces = mesh.faces[keep]
        tris.append(to_uvh(mesh.points)[faces])
        owner.append(np.full(len(faces), i))
        # the vertices of clearly facing triangles only: a wall a little off vertical
        # would hand its lowest point to the blanket
        used = np.zeros(mesh.n_points, bool)
        used[mesh.faces[mesh.face_normals() @ up > 0.3].ravel()] = True
        facing_vertex.append(mesh.points[used])
    owner = np.concatenate(owner)
    all_tris = np.concatenate(tris)
    valve_h, tri_idx = highest_at(all_tris, G, cell_mm)
    inside = np.isfinite(annulus_h)
    # closed: the leaflets, whatever way their triangles face, cover the orifice
    any_owner = np.concatenate([np.full(leaflets[n].n_faces, i) for i, n in enumerate(names)])
    anywhere, any_tri = highest_at(np.concatenate([to_uvh(leaflets[n].points)[leaflets[n].faces] for n in names]),
                                   G[inside], cell_mm)
    if np.isfinite(anywhere).mean() < min_cover or not np.isfinite(valve_h[inside]).any():
        return {}
    # the blanket spans what its facing triangles leave uncovered (slits, steep walls): those
    # grid points take their nearest covered neighbour's height, and the leaflet seen there
    # (else that neighbour's)
    who = np.full(len(G), -1)
    who[inside] = np.where(any_tri >= 0, any_owner[np.maximum(any_tri, 0)], -1)
    holes = inside & ~np.isfinite(valve_h)
    good = np.isfinite(valve_h)
    who[good] = owner[tri_idx[good]]
    if holes.any():
        src = np.flatnonzero(good)[cKDTree(G[good]).query(G[holes])[1]]
        valve_h[holes] = valve_h[src]
        who[holes] = np.where(who[holes] >= 0, who[holes], who[src])
    covered = inside
    depth = annulus_h - valve_h  # > 0: below the annulus surface (tenting)
    cell = cell_mm * cell_mm
    out = {}
    # the extremes at the leaflets' own vertices too: a grid misses a sharp notch (where
    # the leaflets meet at the coaptation the blanket comes to a point)
    vert_uvh = to_uvh(np.vstack(facing_vertex))
    v_top, _ = highest_at(all_tris, vert_uvh[:, :2], cell_mm)
    v_ann, _ = highest_at(to_uvh(disc_pts)[disc_tris], vert_uvh[:, :2], cell_mm)
    seen = np.isfinite(v_top) & np.isfinite(v_ann) & (vert_uvh[:, 2] >= v_top - 1e-6)
    v_depth = v_ann[seen] - vert_uvh[seen, 2]
    d_all = np.concatenate([depth[covered], v_depth])
    # the height: the blanket bridges slits (a modelled closed valve's hairline slit along
    # the coaptation, where the free edges' rims face up a little below it), and so do
    # the vertices: one seen from above down a slit (a free edge's rim facing up at its
    # bottom) counts no deeper than a cell below the bridged blanket over it. The notch
    # where the leaflets meet, at the slit's top, comes from the coaptation base lines.
    bridged = annulus_h - _bridge(G, valve_h, covered, cell_mm, slit_mm)
    if len(v_depth):
        cells = np.flatnonzero(covered)
        over = bridged[cells[cKDTree(G[cells]).query(vert_uvh[seen, :2])[1]]]
        v_depth = np.minimum(v_depth, over + cell_mm)
    if notch_points is not None and len(notch_points):
        notch = to_uvh(np.asarray(notch_points, float))
        n_ann, _ = highest_at(to_uvh(disc_pts)[disc_tris], notch[:, :2], cell_mm)
        v_depth = np.concatenate([v_depth, (n_ann - notch[:, 2])[np.isfinite(n_ann)]])
    out["Tenting height"] = float(max(np.concatenate([bridged[covered], v_depth]).max(), 0.0))
    out["Tenting volume"] = float(np.clip(depth[covered], 0, None).sum() * cell)
    out["Billow height"] = float(max(-d_all.min(), 0.0))
    out["Billow volume"] = float(np.clip(-depth[covered], 0, None).sum() * cell)
    for i, n in enumerate(names):
        mine = covered & (who == i)
        out[f"Tenting volume - {n}"] = float(np.clip(depth[mine], 0, None).sum() * cell)
        out[f"Billow volume - {n}"] = float(np.clip(-depth[mine], 0, None).sum() * cell)
    return out


def contact_tolerance(thickness_mm: float, model_error_mm: float = 0.0) -> float:
    """Distance (mm) below which two leaflets' sides count as touching: a third of the
    leaflet thickness, and at least twice the modelled sides' own error (their 95th
    percentile distance from the input) and 0.15 mm."""
    return max(0.15, thickness_mm / 3.0, 2.0 * model_error_mm)


def contact_grid(leaf, thickness_mm: float, n_t: int) -> tuple[dict, tuple[int, int]]:
    """A chart leaflet's surfaces (`leaflets.ChartLeaflet.surfaces`) on a grid fine enough
    along its columns to follow the gap where it parts from a neighbour: rows an eighth
    of the leaflet thickness apart (the crest it parts over is about a thickness round),
    at least the 40 of the model's own grid; and that grid's (rows, columns)."""
    n_s = int(np.clip(np.ceil(leaf.leaflet_length() / max(thickness_mm / 8.0, 1e-3)), 40, 320))
    return leaf.surfaces(None, n_s, n_t), (n_s + 2, n_t)


def _closed_sides(surfaces: dict, grid: tuple[int, int]):
    """The two sides of a leaflet's grid surfaces joined along their edges into one
    closed, outward-oriented solid (`mesh.closed_grid_solid`). Its vertex normals at the
    free edge point out of the edge, so a free edge meeting its neighbour end-on faces it."""
    from .mesh import closed_grid_solid

    return closed_grid_solid(surfaces["atrial"], surfaces["ventricular"], *grid)


def _gaps(points: np.ndarray, normals: np.ndarray, other, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """Per point (with its outward normal) of one leaflet, its distance (mm) to the
    neighbour's closed surface ``other`` (a `closest.SurfaceLocator`, its points' KD-tree
    and its outward face normals) where the two face each other there (normals more than
    90 deg apart: sides pressed together, not two sheets lying side by side), else inf;
    inf too beyond ``reach``. Also every point's distance, facing or not (inf beyond reach)."""
    locator, tree, face_normals = other
    out = np.full(len(points), np.inf)
    plain = np.full(len(points), np.inf)
    near = np.flatnonzero(np.isfinite(tree.query(points, distance_upper_bound=reach)[0]))
    if len(near):
        q = locator.query(points[near])
        plain[near] = q.distance
        facing = np.einsum("ij,ij->i", normals[near], face_normals[q.face]) < 0.0
        out[near[facing]] = q.distance[facing]
    return out, plain


def _parting(ell: np.ndarray, gap: np.ndarray, k0: int, k1: int, tolerance_mm: float,
             square_mm: float) -> tuple[float, float]:
    """Arc length along a column where its contact with the neighbour begins, the column
    touching over rows k0..k1 (gaps within the tolerance).

    Where two smooth sheets part, the gap grows, from the level it keeps over the contact
    (its floor: the models' own error, or the gap a segmentation leaves between touching
    leaflets), with the square of the distance from where they stop touching. So the
    square root of the gap over that floor is fitted as a straight line over the rows
    above the contact whose excess lies between a quarter of the tolerance (clear of the
    floor's scatter and of the corner the model rounds) and ``square_mm`` (within the
    square law: about half a thickness, the crest they part over being about a thickness
    round), and the base put where it reaches zero. A plain threshold would put it too
    high by the square root of tolerance x crest radius.

    Also the rate the square root of the gap grows at there (the fitted slope, per
    square-root millimetre: the gap is (rate x distance)^2 above the base), NaN where
    too few rows lie in that range to fit it (the base is then the contact's first row).
    An error e of the gap moves the base by about sqrt(e) / rate.
    """
    floor = float(np.median(gap[k0:k1 + 1]))
    excess = gap - floor
    lo, hi = 0.25 * tolerance_mm, max(tolerance_mm, square_mm)
    below = np.flatnonzero(excess[k0:k1 + 1] < lo)
    first = k0 + (int(below[0]) if len(below) else k1 + 1 - k0)
    ks = []
    for k in range(first - 1, -1, -1):
        if not (np.isfinite(excess[k]) and lo <= excess[k] <= hi):
            break
        ks.append(k)
    if len(ks) < 3:
        return float(ell[k0]), float("nan")
    ks = np.array(ks)
    slope, icpt = np.polyfit(ell[ks], np.sqrt(excess[ks]), 1)
    if slope >= 0:  # the gap does not close towards the contact
        return float(ell[k0]), float("nan")
    return float(np.clip(-icpt / slope, ell[ks.min()], ell[k1])), float(-slope)


def _across(pts: np.ndarray, gap: np.ndarray, k: int, j: int, u: np.ndarray) -> bool:
    """Whether the gap to the neighbour at grid point (k, j) (rows, columns of ``pts``)
    grows faster across the column than up it (towards the annulus, against ``u``): the
    contact's boundary there runs along the column, the two leaflets parting side by side."""
    rows, cols = gap.shape
    if not 0 < k < rows - 1:
        return False
    diffs = []
    for dk, dj in ((1, 0), (0, 1)):
        lo, hi = (k - dk, j - dj), (k + dk, j + dj)
        ok = [0 <= q[1] < cols and np.isfinite(gap[q]) for q in (lo, hi)]
        if not ok[0] and not ok[1]:
            return False
        lo, hi = (lo if ok[0] else (k, j)), (hi if ok[1] else (k, j))
        if lo == hi:
            return False
        diffs.append((pts[hi] - pts[lo], gap[hi] - gap[lo]))
    # the gap's gradient in the surface from its differences along the rows and columns
    A = np.array([d for d, _ in diffs])
    g = np.linalg.lstsq(A, np.array([v for _, v in diffs]), rcond=None)[0]
    up = -float(g @ u)
    return float(np.linalg.norm(g - (g @ u) * u)) > max(up, 0.0)


def _contact_columns(leaf: dict, other, tolerance_mm: float, anchor_mm: float | None = None):
    """The contact of one leaflet with its neighbour, column by column over its side
    facing the neighbour: per touching column (index, base point, margin point, the gap
    its sides keep there); and the contact area (mm*mm) between base and margin.

    A column touches where its gaps stay within the tolerance over at least two rows, or
    at its free edge's rim (a free edge meeting the neighbour end-on). The base point is
    where the column parts from the neighbour (`_parting`); the margin the contact's end
    towards the free edge; where that end is the rim (the tip of the rounded edge), the
    margin is where the rounding starts, half a thickness above it (`_rim_margins`). Per
    column also its direction at the base (towards the free edge), whether, half a
    thickness above the base, the gap grows faster across the column than up it
    (`_across`: parting side by side), whether its contact reaches the free edge's rim, and
    the rate the gap grows at above the base (`_parting`; NaN where not fitted).
    With ``anchor_mm`` only runs of touching rows that come within it somewhere count (see
    `coaptation_pair`).
    """
    rows, cols = leaf["grid"]
    solid = leaf["solid"]
    normals = solid.vertex_normals()
    n = rows * cols
    thick = leaf["surfaces"]["medial"].point_data["thickness"].reshape(rows, cols)
    # far enough for the gaps over the contact and above it (`_parting`)
    reach = 2.5 * max(float(np.median(thick)), tolerance_mm)
    cache = leaf.setdefault("gaps", {})
    # the side facing the neighbour: the one touching it more (within the anchor, if given)
    close_mm = tolerance_mm if anchor_mm is None else anchor_mm
    best = None
    for k, side in enumerate(("atrial", "ventricular")):
        key = (id(other), side, reach)
        if key not in cache:
            sel = slice(k * n, (k + 1) * n)
            cache[key] = _gaps(solid.points[sel], normals[sel], other, reach)
        g, plain = cache[key]
        if best is None or (g <= close_mm).sum() > (best[1] <= close_mm).sum():
            best = (leaf["surfaces"][side], g, plain)
    m, gap, plain = best
    pts = m.points.reshape(rows, cols, 3)
    gap = gap.reshape(rows, cols).copy()
    plain = plain.reshape(rows, cols)
    # the free edge's rim row meets the neighbour end-on or side-on: any way it faces
    has_rim = leaf["rim"] is not None
    if has_rim:
        gap[-1] = plain[-1]
        margins = _rim_margins(leaf["surfaces"]["medial"].points.reshape(rows, cols, 3), pts[-1], thick[-1])
    found, strips = [], []
    for j in range(cols):
        idx = np.flatnonzero(gap[:, j] <= tolerance_mm)
        if not len(idx):
            continue
        col = pts[:, j]
        ell = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(col, axis=0), axis=1))]
        # runs of touching rows along the column, joined across breaks shorter than the
        # leaflet thickness (leaflets cannot part and meet again within their thickness:
        # such a break is the model's error); the longest of those that run down to within
        # two thicknesses of the free edge, as coaptation does (a contact ending higher up
        # is the leaflets meeting near the annulus at a commissure), and that come within
        # the anchor somewhere
        cut = np.flatnonzero((np.diff(idx) > 1) & (np.diff(ell[idx]) > thick[idx[1:], j]))
        runs = [r for r in np.split(idx, cut + 1) if ell[-1] - ell[r[-1]] <= 2.0 * float(thick[r[-1], j])
                and (anchor_mm is None or gap[r, j].min() <= anchor_mm)]
        if not runs:
            continue
        run = max(runs, key=lambda r: ell[r[-1]] - ell[r[0]])
        k0, k1 = int(run[0]), int(run[-1])
        # The chart stops a rim band short of the free edge, where the model's sides run
        # straight on to the rim: a contact that reaches the chart's last row runs on to
        # the free edge.
        at_rim = has_rim and k1 >= rows - 2
        if k1 == k0 and not at_rim:
            continue
        start, rate = _parting(ell, plain[:, j], k0, k1, tolerance_mm, 0.5 * float(thick[k0, j]))
        p, stop = col[k1], ell[k1]
        if at_rim:  # the rim row: the tip of the rounded edge; its rounding starts half a thickness above
            k1 = rows - 1
            p = margins[j]
            # the column runs from its last chart row straight to p (the rim row's own point
            # may lie along the rim from it)
            col = np.vstack([col[:-1], p])
            ell = np.r_[ell[:-1], ell[-2] + np.linalg.norm(p - col[-2])]
            stop = ell[-1]
        start = min(start, stop)
        b = np.array([np.interp(start, ell, col[:, q]) for q in range(3)])
        # the column's direction there, towards the free edge
        k = int(np.clip(np.searchsorted(ell, start, "right") - 1, 0, rows - 2))
        u = col[k + 1] - col[k]
        u = u / max(np.linalg.norm(u), 1e-12)
        # half a thickness above the base, on the crest the columns part over
        kq = int(np.clip(np.searchsorted(ell, start - 0.5 * float(thick[k, j])), 1, rows - 2))
        found.append((j, b, p, float(np.median(plain[k0:k1 + 1, j])), u, _across(pts, plain, kq, j, u), at_rim,
                      rate))
        # the column from base to margin, at fixed fractions of its length
        u = start + np.linspace(0.0, 1.0, 17) * (stop - start)
        strips.append((j, np.stack([np.interp(u, ell, col[:, q]) for q in range(3)], 1)))
    if len(found) < 3:
        return None
    # the area between neighbouring columns' stretches, as triangle strips
    area = 0.0
    for (j0, c0), (j1, c1) in zip(strips[:-1], strips[1:], strict=True):
        if j1 - j0 != 1:
            continue
        quads = np.stack([c0[:-1], c0[1:], c1[1:], c1[:-1]], 1)
        area += float(triangle_areas(quads[:, [0, 1, 2]]).sum() + triangle_areas(quads[:, [0, 2, 3]]).sum())
    return found, area


def _rim_margins(medial: np.ndarray, side_rim: np.ndarray, thickness_mm: np.ndarray) -> np.ndarray:
    """Where a chart leaflet's side stops along its free edge, per column ((columns, 3)
    mm): half a thickness up the column from the rim (the tip of the rounded edge, the
    medial grid's last row) and half a thickness across towards that side (``side_rim``,
    the side's rim row), square to both the column and the rim.

    The side's own rim row lies along the chart's normal at its last row, which tilts
    where the chart's fields meet the chart's edge (a few degrees along the free edge,
    tens of degrees by the commissural corners); the column's last stretch and the rim
    are each placed to a few hundredths of a millimetre.
    """
    tip = medial[-1]
    along = np.gradient(tip, axis=0)
    along /= np.maximum(np.linalg.norm(along, axis=1, keepdims=True), 1e-12)
    up = tip - medial[-2]
    up -= np.einsum("ij,ij->i", up, along)[:, None] * along
    up /= np.maximum(np.linalg.norm(up, axis=1, keepdims=True), 1e-12)
    across = np.cross(up, along)
    across *= np.where(np.einsum("ij,ij->i", across, side_rim - tip) >= 0.0, 1.0, -1.0)[:, None]
    return tip + 0.5 * thickness_mm[:, None] * (across - up)


def _column_runs(found: list, join_mm: float = 0.0) -> list:
    """Indices into the touching columns ``found``, split where columns are missing, unless
    the base points either side of the break lie within ``join_mm`` (a thickness: leaflets
    cannot part and meet again within it, so such a break is the model's error)."""
    if not found:
        return []
    js = np.array([f[0] for f in found])
    breaks = np.diff(js) != 1
    if join_mm > 0 and breaks.any():
        b = np.array([f[1] for f in found])
        breaks &= np.linalg.norm(np.diff(b, axis=0), axis=1) > join_mm
    return np.split(np.arange(len(found)), np.flatnonzero(breaks) + 1)


def _at_commissures(run: list, edge: np.ndarray, thickness_mm: float, feature_mm: float = 0.0,
                    open_ends: tuple = (True, True)) -> tuple:
    """Whether the run of touching columns ``run`` ends at a commissure, at its start and
    at its end: within two thicknesses and one feature ``feature_mm`` (along the chart's
    last row ``edge``, the free edge) of the chart's first or last column, the stretch
    where a chart model is unsure of its sides (`_to_commissures`), and ``open_ends``
    (start, end) True there. False says another run of touching columns lies between that
    end and the chart's edge, the leaflets touching again nearer the commissure (so the
    columns between part, or the model is wrong there); carried on, the lines would run
    over that run's. Such a run may be only a few columns of the unsure stretch; the lines
    then stop at the break (on one of thirty phantoms as meshes come, the margin 3.5%
    short). Elsewhere the contact ends because the leaflets part: at a gap between them,
    or where a third leaflet meets the pair."""
    along = arclength(edge)
    to_edge = (along[run[0][0]], along[-1] - along[run[-1][0]])
    return tuple(bool(open_ends[k] and to_edge[k] <= 2.0 * thickness_mm + feature_mm) for k in (0, 1))


def _off_the_side(run: list, at_commissures: tuple) -> list:
    """The touching columns of one run less, at each end that is not at a commissure
    (`_at_commissures`: start, end), those that enter the contact from the side
    (`_across`). Where the leaflets part side by side (at a gap between them, or where a
    third leaflet meets the pair) the contact ends on a side running down the band;
    columns crossing that side have their tops on it, far down the band, not on the base
    line, which would run down that side (on gaps 5-8 mm long by a commissure: base lines
    7-21% long, mean heights up to 0.24 mm low)."""
    start, stop = 0, len(run)
    if not at_commissures[1]:
        while stop > start and run[stop - 1][5]:
            stop -= 1
    if not at_commissures[0]:
        while start < stop and run[start][5]:
            start += 1
    return list(run[start:stop])


def _straight_on(curve: np.ndarray, corner: np.ndarray, drop_mm: float, over_mm: float) -> tuple[np.ndarray, float]:
    """``curve`` less its last ``drop_mm``, carried on straight (its direction over the
    ``over_mm`` before) to the plane through ``corner`` across that direction, and the
    length carried on (mm); unchanged (and 0) where too little is left or it already
    reaches that plane."""
    d = arclength(curve)
    kept = curve[d <= d[-1] - drop_mm] if drop_mm > 0 else curve
    if len(kept) < 2:
        return curve, 0.0
    dk = d[:len(kept)]
    u = kept[-1] - kept[min(int(np.searchsorted(dk, dk[-1] - over_mm)), len(kept) - 2)]
    if np.linalg.norm(u) < 1e-9:
        return curve, 0.0
    u = u / np.linalg.norm(u)
    reach = float((corner - kept[-1]) @ u)
    if reach <= 0:
        return curve, 0.0
    return np.vstack([kept, kept[-1] + reach * u]), reach


def _along_the_band(base: np.ndarray, margin: np.ndarray, up: np.ndarray, step_mm: float,
                    smooth_mm: float) -> np.ndarray:
    """``base`` whose last point was carried on straight (`_straight_on`) to a plane
    across that direction, the stretch carried on kept on the band instead: at points
    about ``step_mm`` apart, each moved across the band into the plane through the point
    of ``margin`` as far along the margin (from the foot of the last base point found, by
    the point's distance along the margin's direction there, that direction taken over
    ``smooth_mm``), spanned by the margin's direction there and the band's up direction
    ``up`` (towards the annulus; square to the margin), offset across it as the base
    line's last point found is, and run on to the same plane. Left straight where the
    margin there runs back against the line, or the band curls away before reaching the
    plane (within three times the straight line's length).

    The free edge curves towards each commissure (in plan, as the line where the leaflets
    meet does), and a straight line carried on from the base line leaves the band on the
    outside of that curve: by about half a millimetre at the commissure, which the height
    measured to the margin then counts in. The points follow the margin by distance along
    it, not by closest point: a free edge that curls keeps them in order."""
    if len(base) < 2 or np.linalg.norm(base[-1] - base[-2]) < 1e-9:
        return base
    last, end = base[-2], base[-1]
    straight = float(np.linalg.norm(end - last))
    u = (end - last) / straight
    rail = _densify(margin, 0.02)
    along = arclength(rail)
    # a margin found column by column turns at its points, and the carried points may lie
    # a millimetre or more from it
    half = max(2, int(round(0.5 * smooth_mm / 0.02)))
    ahead = np.clip(np.arange(len(rail)) + half, 0, len(rail) - 1)
    behind = np.clip(np.arange(len(rail)) - half, 0, len(rail) - 1)
    tangents = rail[ahead] - rail[behind]
    tangents /= np.maximum(np.linalg.norm(tangents, axis=1, keepdims=True), 1e-12)
    foot = int(np.argmin(np.linalg.norm(rail - last, axis=1)))
    if tangents[foot] @ u <= 0.0:
        return base

    def across(tangent):
        normal = np.cross(tangent, up[None, :] - (tangent @ up)[:, None] * tangent)
        size = np.linalg.norm(normal, axis=1, keepdims=True)
        return np.where(size > 1e-9, normal / np.maximum(size, 1e-12), 0.0)

    # kept as far across the band as the base line was where it was last found (on the
    # band for exact sides; a model's may lie off it by its error)
    offset = float((last - rail[foot]) @ across(tangents[foot][None, :])[0])
    for further in (smooth_mm, straight + smooth_mm, 2.0 * straight + smooth_mm):
        stretch = _densify(np.vstack([last, end + further * u]), step_mm)[1:]
        feet = np.clip(np.searchsorted(along, along[foot] + (stretch - last) @ tangents[foot]), 0, len(rail) - 1)
        n = across(tangents[feet])
        stretch = stretch - (np.einsum("ij,ij->i", stretch - rail[feet], n) - offset)[:, None] * n
        # up to the plane the straight line stopped at
        past = (stretch - end) @ u
        if past[0] >= 0:
            return base
        if (past >= 0).any():
            k = int(np.argmax(past >= 0))
            a = past[k - 1] / (past[k - 1] - past[k])
            return np.vstack([base[:-1], stretch[:k], stretch[k - 1] + a * (stretch[k] - stretch[k - 1])])
    return base


def _free_edge_rim(surfaces: dict, grid: tuple[int, int]) -> np.ndarray | None:
    """On a chart model's surfaces, whose last row is the free edge's rim (point data
    ``rim``), that row ((columns, 3) mm; its ends are the corners where the commissural
    edges meet the free edge); else None (surfaces that end at the sides' own edges)."""
    rows, cols = grid
    medial = surfaces["medial"]
    rim = np.asarray(medial.point_data.get("rim", np.zeros(rows * cols))).reshape(rows, cols)
    return medial.points.reshape(rows, cols, 3)[-1] if rim[-1].all() else None


def _to_commissures(run: list, base: np.ndarray, margin: np.ndarray, rim: np.ndarray,
                    thickness_mm: float, at_commissures: tuple) -> tuple[np.ndarray, np.ndarray, float, tuple]:
    """A run's base and margin lines carried on to the commissures at its ends that are at
    one (``at_commissures``, start and end, from `_at_commissures` along the free edge's
    rim ``rim``, `_free_edge_rim`: within two thicknesses and one feature of the chart's
    first or last column, the stretch where the model is unsure of its sides, below); the
    length of base line carried on (mm); and, at the lines' start and at their end,
    whether the base line and whether the margin were carried on there.

    The chart stops a rim band (about a thickness) short of each commissural edge, and
    over the two thicknesses before that the modelled sides of both leaflets bend towards
    the commissure's rounded edge: the last columns' partings rise and their contacts may
    stop short of the rim; and the model's sides resolve nothing finer than its feature
    size (the smallest half-wavelength of the chart's fields,
    `Settings.chart_feature_mm`), so that rounding reaches about one feature further in.
    At the default 1.5 mm feature, on meshes as they come (FE resolution with noise),
    contacts ended up to 2.9 mm from the chart's edge, against 1.0 mm at 0.75 mm; not
    carried on, the lines came out 3-8% short and the mean heights 0.26-0.32 mm high. A
    gap the leaflets really leave at a commissure, if no longer than that, is not told
    from the model's edge and is bridged.

    So the base line's last two thicknesses are dropped, and the margin's columns within
    two thicknesses of the end whose contact does not reach the rim (unless none of the
    run's does); each line then runs on (the base line in its direction over the four
    thicknesses before, the margin, which follows the rim, over two) to the plane through
    the corner where the free edge meets the commissural edge (the rim's end), across
    that direction: the margin straight, the base line kept on
    the band (`_along_the_band`; the band's up direction the sum of the margin-to-base
    chords of the columns two to three thicknesses from the run's end, about where the
    base line's last point kept lies, so a taller band there counts more than a contact
    with next to no height). A base line shorter than those six thicknesses is left as
    found (``base`` as given: at an end not at a commissure it may be trimmed,
    `_off_the_side`, so a short run trimmed by a gap may be left as found at its
    commissural end too). (Where the contact ends mid-chart, at a gap or where a third
    leaflet meets the pair, it is not carried on there.)
    """
    carried, ends = 0.0, [(False, False), (False, False)]
    if len(base) < 2 or arclength(base)[-1] < 6.0 * thickness_mm:
        return base, margin, carried, tuple(ends)
    along_rim = arclength(rim)
    for last in (True, False):
        cs = run if last else run[::-1]
        if not at_commissures[int(last)]:
            continue
        corner = rim[-1] if last else rim[0]
        b, m = (base, margin) if last else (base[::-1], margin[::-1])
        # each column's distance along the rim from the run's end
        back = np.abs(along_rim[[f[0] for f in cs]] - along_rim[cs[-1][0]])
        # (m may carry a point added at the other end, at its start: its last points are cs's)
        if any(f[6] for f in run):
            unsure = [k for k in range(min(len(cs), len(m)) - 1)
                      if back[-1 - k] <= 2.0 * thickness_mm and not cs[-1 - k][6]]
            m = np.delete(m, [len(m) - 1 - k for k in unsure], axis=0)
        m, reach = _straight_on(m, corner, 0.0, 2.0 * thickness_mm)
        b, added = _straight_on(b, corner, 2.0 * thickness_mm, 4.0 * thickness_mm)
        if added > 0:  # its last point is the one carried on
            # the band's up direction: from margin to base over the columns two to three
            # thicknesses from the run's end (about where the base line's last point kept
            # lies), the taller bands counting more
            over = (back >= 2.0 * thickness_mm) & (back <= 3.0 * thickness_mm)
            up = np.sum([f[1] - f[2] for f, k in zip(cs, over, strict=True) if k] or [f[1] - f[2] for f in cs], axis=0)
            kept = len(b) - 1
            b = _along_the_band(b, m, up / max(np.linalg.norm(up), 1e-12), HEIGHT_STEP_MM, thickness_mm)
            added = float(arclength(b[kept - 1:])[-1])
        carried += added
        ends[int(last)] = (added > 0, reach > 0)
        base, margin = (b, m) if last else (b[::-1], m[::-1])
    return base, margin, carried, tuple(ends)


def coaptation_pair(first: dict, second: dict, tolerance_mm: float, anchor_mm: float | None = None,
                    feature_mm: float = 0.0) -> dict | None:
    """Coaptation of two neighbouring leaflets modelled over charts, or None without contact.

    Parameters
    ----------
    first, second : dict
        Each leaflet's ``surfaces`` ("atrial", "ventricular", "medial" grid meshes as
        `leaflets.ChartLeaflet.surfaces` makes them: rows from the annulus to the free edge,
        medial point data ``thickness``, optional ``rim``) and its grid shape ``grid`` =
        (rows, columns).
    tolerance_mm : float
        Contact distance (`contact_tolerance`).
    anchor_mm : float, optional
        A tighter distance a column's contact must come within somewhere (the model's own
        tolerance, when ``tolerance_mm`` is widened to a leaflet thickness for a
        segmentation's slit): the wider tolerance then extends contacts, but finds none
        where the leaflets nowhere come that close (a coaptation gap).
    feature_mm : float
        The model's feature size (`Settings.chart_feature_mm`): how much further than two
        thicknesses in from a commissure a contact may end and still be carried on to it
        (`_at_commissures`, `_to_commissures`). The default 0 is for exact sides; pass a model's.

    Returns
    -------
    dict with "base_runs", "margin_runs" (the first leaflet's base and margin lines, [(K,
    3), ...], split where columns do not touch and their base points lie more than a
    thickness apart; through the touching columns' base (smoothed; less, at a run's end
    not at a commissure, the columns entering the contact from the side, `_off_the_side`)
    and margin points, carried on to the commissures on a chart model's surfaces,
    `_to_commissures`), "base",
    "margin" (those joined), "carried" (mm, the length of base line carried on), "area"
    (mm*mm, the mean over both leaflets, and the band the lines are carried on over),
    "notch" (the base points where the columns part over the crest, not side by side:
    `_across`; `_despiked`), "heights" (mm, at points 0.1 mm apart along the base line)
    and "gap" (mm, the median over the touching columns of the gap the sides keep where
    they touch), "parting_rates" (1/sqrt(mm), per column of the base line the rate the
    gap grows at above the base, `_parting`; NaN where not fitted) and "floors" (mm, per
    column of the base line the gap its sides keep where they touch).
    """
    from .closest import SurfaceLocator

    for leaf in (first, second):
        if "solid" not in leaf:
            solid = _closed_sides(leaf["surfaces"], leaf["grid"])
            leaf["solid"] = solid
            leaf["locator"] = (SurfaceLocator(solid), cKDTree(solid.points), solid.face_normals())
            leaf["rim"] = _free_edge_rim(leaf["surfaces"], leaf["grid"])

    one = _contact_columns(first, second["locator"], tolerance_mm, anchor_mm)
    two = _contact_columns(second, first["locator"], tolerance_mm, anchor_mm)
    if one is None or two is None:
        return None
    found, area = one
    # Each column's base is found on its own, a parting's error its own too (a few
    # hundredths of a millimetre in the gap move it by tenths where the leaflets part at
    # a grazing angle); the base line itself is smooth at the column spacing: smoothed over
    # half a thickness, its jitter does not add to its length.
    thick = float(np.median(first["surfaces"]["medial"].point_data["thickness"]))
    half = 0.5 * thick
    rim = first["rim"]
    # the free edge, along which a run's distance from the commissures is measured: the
    # rim's row, or on sides that end at their own edges their last row
    rows, cols = first["grid"]
    edge = rim if rim is not None else first["surfaces"]["medial"].points.reshape(rows, cols, 3)[-1]
    base_runs, margin_runs, over_crest, carried, end_area = [], [], [], 0.0, 0.0
    runs = [[found[i] for i in part] for part in _column_runs(found, thick)]
    # not across another run's columns, nearer the commissure: the leaflets touch again
    # there, so the columns between part (or the model is wrong there)
    ats = [_at_commissures(run, edge, thick, feature_mm, (order == 0, order == len(runs) - 1))
           for order, run in enumerate(runs)]
    overs = [_off_the_side(run, at) for run, at in zip(runs, ats, strict=True)]
    if not any(overs):  # every column enters from the side: no top edge to tell from it
        overs = runs
    for run, over, at in zip(runs, overs, ats, strict=True):
        over_crest.extend(over)
        margin = np.array([f[2] for f in run])
        if over:
            base = np.array([f[1] for f in over])
            base = smooth_arc(base, half) if len(base) >= 5 else base
            if rim is not None:
                base, margin, added, ends = _to_commissures(run, base, margin, rim, thick, at)
                carried += added
                # the band the lines are carried on over, from the end columns to the lines' ends
                for k, f, (base_on, margin_on) in ((0, run[0], ends[0]), (-1, run[-1], ends[1])):
                    if base_on or margin_on:
                        b_end, m_end = (base[k] if base_on else f[1]), (margin[k] if margin_on else f[2])
                        corners = np.array([[f[1], b_end, m_end], [f[1], m_end, f[2]]])
                        end_area += float(triangle_areas(corners).sum())
            base_runs.append(base)
        margin_runs.append(margin)
    if not base_runs:
        return None
    # SlicerHeart's height: from each point of the base line (evenly spaced along it) to
    # the closest point of the margin line
    margin = np.vstack([_densify(m, 0.05) for m in margin_runs])
    base_pts = np.vstack([_densify(b, HEIGHT_STEP_MM) for b in base_runs])
    heights = cKDTree(margin).query(base_pts)[0]
    return {"area": 0.5 * (area + two[1]) + end_area, "base": np.vstack(base_runs), "margin": np.vstack(margin_runs),
            "notch": _despiked(np.array([f[1] for f in over_crest if not f[5]]).reshape(-1, 3)),
            "base_runs": base_runs, "margin_runs": margin_runs, "carried": carried,
            "heights": heights,
            "gap": float(np.median([f[3] for f in found])),
            "parting_rates": np.array([f[7] for f in over_crest], float),
            "floors": np.array([f[3] for f in over_crest], float)}


def closest_distance(first: dict, second: dict, candidates: int = 256, near_mm: float = 5.0) -> float:
    """Closest distance (mm) between two leaflets' sides, ``first`` and ``second`` as
    `coaptation_pair` prepared them (their closed solids and locators): the first's
    vertices nearest the second's (by its points' KD-tree, searched within ``near_mm``
    first: far points make an unbounded search slow) against its triangles. Kept in
    ``first`` (it does not depend on a tolerance)."""
    memo = first.setdefault("closest", {})
    if id(second) not in memo:
        locator, tree, _ = second["locator"]
        points = first["solid"].points
        d = tree.query(points, distance_upper_bound=near_mm)[0]
        if not np.isfinite(d).any():
            d = tree.query(points)[0]
        memo[id(second)] = float(locator.query(points[np.argsort(d)[:candidates]]).distance.min())
    return memo[id(second)]


def _despiked(points: np.ndarray, width: int = 9) -> np.ndarray:
    """Points along a line with single-column spikes removed: each coordinate the median
    over ``width`` neighbouring points. The notch is the deepest of them: one column whose
    parting was misplaced (a segmentation's slit, a break in the contact) would set it."""
    from scipy.ndimage import median_filter

    if len(points) < width:
        return points
    return median_filter(points, size=(width, 1), mode="nearest")


def _densify(curve: np.ndarray, step: float) -> np.ndarray:
    """An open curve at points evenly spaced along it, at most ``step`` mm apart."""
    length = arclength(curve)[-1]
    if length <= 0:
        return curve
    return at_fractions(curve, np.linspace(0.0, 1.0, max(2, int(np.ceil(length / step)) + 1)))


def height_uncertainty(first_error_mm: float, second_error_mm: float, parting_rates: np.ndarray,
                       floors_mm: np.ndarray, tolerance_mm: float) -> float:
    """How far (mm) the coaptation base line, and with it each height, may lie from the true
    one, given how far each leaflet's modelled sides may lie from the true sides: the
    median over the base line's columns.

    The leaflets part at a grazing angle: above the base the gap grows as (rate x
    distance)^2 (``parting_rates``, per column, `_parting`; on the phantoms about 0.4 per
    square-root millimetre, the gap reaching half a millimetre some 2 mm up), so an error
    e of the gap moves the base by sqrt(e) / rate: 0.03 mm of error in the sides, 0.4 mm
    along the band. The gap's error is up to the two sides' errors together (a model
    rounding both leaflets' crests alike moves both sides away from each other there: the
    errors add). That holds for errors up to about a sixth of the contact tolerance (which
    is at least twice the sides' 95th percentile error); beyond, the base moves further,
    though the fitted rate then falls with it (on the phantoms' noisy and faceted meshes,
    sides 0.03-0.10 mm off, the bound held). A column whose rate could not be fitted has
    its base where the gap comes within the tolerance, above the floor it keeps over the
    contact (``floors_mm``): by the median rate, up to sqrt(tolerance - floor + e) / rate
    from where the sides part. NaN where no column's rate was fitted (nothing says how
    fast the gap opens)."""
    rates = np.asarray(parting_rates, float)
    fitted = np.isfinite(rates) & (rates > 0)
    if not fitted.any():
        return float("nan")
    # an unfitted column: at the median rate, from the tolerance down to its floor as well
    closing = np.where(fitted, 0.0, np.clip(tolerance_mm - np.asarray(floors_mm, float), 0.0, None))
    rates = np.where(fitted, rates, np.median(rates[fitted]))
    return float(np.median(np.sqrt(closing + first_error_mm + second_error_mm) / rates))


def coaptation_measurements(surfaces: dict, grids: dict, pairs, tolerance_mm: float, lines: dict | None = None,
                            cache: dict | None = None, anchor_mm: float | None = None,
                            side_error_mm: dict | None = None, feature_mm: float = 0.0) -> dict:
    """SlicerHeart's coaptation metrics for each leaflet pair (mm, mm*mm), see the module
    docstring; ``surfaces`` / ``grids`` per leaflet name as `coaptation_pair` takes them.
    ``lines``, when given, receives {(L1, L2): `CoaptationLines`} ((K, 3)
    mm; the notch: `coaptation_pair`'s).
    ``cache``: a dict kept between calls on the same surfaces (with other tolerances):
    the leaflets' solids, locators, free-edge rims and gaps are found once.
    ``anchor_mm``: see `coaptation_pair`.
    ``side_error_mm``: per leaflet name, how far (mm) its modelled sides may lie from the
    true ones (a model's mean distance from its input); given, each touching pair also
    has "... height uncertainty" (`height_uncertainty`) and "... area uncertainty".
    ``feature_mm``: see `coaptation_pair`."""
    out = {}
    leaves = cache if cache is not None else {}
    for n1, n2 in pairs:
        if n1 not in surfaces or n2 not in surfaces:
            raise InputError(f"no leaflet {n1!r} or {n2!r}; leaflets: {sorted(surfaces)}.")
        for name in (n1, n2):
            leaves.setdefault(name, {"surfaces": surfaces[name], "grid": grids[name]})
        got = coaptation_pair(leaves[n1], leaves[n2], tolerance_mm, anchor_mm, feature_mm)
        pre = f"Coaptation {n1} - {n2}"
        # how close the two come: with no contact the only row, saying how far apart
        out[f"{pre} leaflet distance (min)"] = closest_distance(leaves[n1], leaves[n2])
        if got is None:
            continue
        if lines is not None:
            lines[(n1, n2)] = CoaptationLines(got["base"], got["margin"], got["notch"], got["base_runs"],
                                              got["margin_runs"])
        out[f"{pre} area (3D)"] = got["area"]
        # the lines run along touching columns; where the contact breaks off, so do they
        out[f"{pre} base line length"] = sum(polyline_length(b, closed=False) for b in got["base_runs"])
        out[f"{pre} margin line length"] = sum(polyline_length(m, closed=False) for m in got["margin_runs"])
        out[f"{pre} base line extrapolated length"] = got["carried"]
        out[f"{pre} leaflet distance (median)"] = got["gap"]
        if side_error_mm is not None:
            within = height_uncertainty(side_error_mm[n1], side_error_mm[n2], got["parting_rates"], got["floors"],
                                        tolerance_mm)
            out[f"{pre} height uncertainty"] = within
            # the area is the band's between the lines: a base line off by that along the
            # band moves it by about as much times the line's length
            out[f"{pre} area uncertainty"] = within * out[f"{pre} base line length"]
        h = got["heights"]
        for stat in ("min", "mean", "max"):
            out[f"{pre} height ({stat})"] = float(getattr(np, stat)(h))
        for pc in PERCENTILES:
            out[f"{pre} height ({pc}th percentile)"] = float(np.percentile(h, pc))
    return out
