"""Rims of a leaflet surface: chaining edges into loops, cutting and smoothing the loops.

The annulus and the free edge are found as loops of edges between the atrial and the
ventricular side (or the surface's own boundary loops), ordered by omega, cut where one
leaflet's loop turns from annulus to free edge, moved to the tip of the rounded cap
around them and low-passed (see docs/method.md, "Rims").
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .errors import MeshError

if TYPE_CHECKING:
    from .mesh import Mesh
    from .superquadric import Superquadric


def chain_edges(edges: np.ndarray) -> list[np.ndarray]:
    """Chain undirected edges into vertex loops (or open paths)."""
    if len(edges) == 0:
        return []
    nbrs: dict[int, list[int]] = {}
    for a, b in edges:
        nbrs.setdefault(int(a), []).append(int(b))
        nbrs.setdefault(int(b), []).append(int(a))
    used = set()
    loops = []
    # start open paths at their ends first
    starts = [v for v, n in nbrs.items() if len(n) == 1] + list(nbrs)
    for start in starts:
        if all(tuple(sorted((start, n))) in used for n in nbrs[start]):
            continue
        path = [start]
        cur = start
        while True:
            nxt = None
            for n in nbrs[cur]:
                e = tuple(sorted((cur, n)))
                if e not in used:
                    nxt = n
                    used.add(e)
                    break
            if nxt is None or nxt == start:
                break
            path.append(nxt)
            cur = nxt
        if len(path) > 1:
            loops.append(np.asarray(path, np.int64))
    return loops


def _unwrap_order(omega: np.ndarray) -> np.ndarray:
    """Sign (+1/-1) so that a loop runs with increasing omega."""
    d = np.angle(np.exp(1j * np.diff(omega)))
    return 1 if d.sum() >= 0 else -1


def orient_and_start(curve_idx, omega, closed):
    """Order a loop by increasing omega, starting at the smallest omega."""
    w = omega[curve_idx]
    if _unwrap_order(w) < 0:
        curve_idx = curve_idx[::-1]
        w = w[::-1]
    if closed:
        k = int(np.argmin(w))
        curve_idx = np.roll(curve_idx, -k)
    return curve_idx


def cap_tips(mesh: Mesh, sq: Superquadric, curves, cap_faces: np.ndarray,
             window_mm: float | None = None, max_points: int = 512) -> list[np.ndarray]:
    """Move each point of rough rim curves to the tip of the rounded cap around it.

    The tip is where the surface normal is perpendicular to the superquadric normal ``n``:
    across the cap, the surface's extent ``u`` along the superquadric's eta direction is
    largest (or smallest) there. Around each curve point, the vertices of ``cap_faces``
    within the window are given local coordinates (u; v along ``n``; w along the curve) and
    ``u = a + b v + c v^2 + d w + e w^2 + f v w`` is fitted by weighted least squares; the
    tip is the parabola's vertex at w = 0. Points where the fit is not a cap (too few
    vertices, no curvature, vertex outside the data) are kept as they were.

    Parameters
    ----------
    curves : sequence of (N, 3)
        Rough rim curves, each in order (mm); the cap vertices are gathered once for all.
    cap_faces : (M,) bool
        Triangles that can belong to a cap (normal far from the superquadric normal).
    window_mm : float, optional
        Radius of the neighbourhood used for each point; default 4 mean edge lengths of the
        cap triangles, at least 1 mm.
    max_points : int
        At most this many curve points (evenly spread) are fitted and returned: the rims
        are low-passed afterwards, so more would only cost time on dense meshes.
    """
    from scipy.spatial import cKDTree

    curves = [np.asarray(c, float) for c in curves]
    if not cap_faces.any():
        return curves
    cap_vertices = np.unique(mesh.faces[cap_faces].ravel())
    pts = mesh.points[cap_vertices]
    if window_mm is None:
        f = mesh.faces[cap_faces]
        edge = np.linalg.norm(mesh.points[f[:, 1]] - mesh.points[f[:, 0]], axis=1).mean()
        window_mm = max(4.0 * edge, 1.0)
    tree = cKDTree(pts)
    return [_tips_of(sq, c, pts, tree, window_mm, max_points) for c in curves]


def _tips_of(sq, curve, pts, tree, window_mm, max_points):
    if len(curve) < 3:
        return curve
    if len(curve) > max_points:
        curve = curve[np.linspace(0, len(curve) - 1, max_points).round().astype(int)]
    pr = sq.project(curve, tol=1e-6)
    n = sq.normal(pr.eta, pr.omega)
    t_eta = sq.eta_direction(pr.eta, pr.omega)
    tangent = np.gradient(curve, axis=0)
    t_w = tangent - np.einsum("ij,ij->i", tangent, n)[:, None] * n
    t_w /= np.maximum(np.linalg.norm(t_w, axis=1, keepdims=True), 1e-12)
    t_u = np.cross(t_w, n)
    t_u[np.einsum("ij,ij->i", t_u, t_eta) < 0] *= -1.0  # u grows with eta
    return fit_cap_tips(curve, n, t_u, pts, tree, window_mm, max_points)


#: Cap vertices a tip fit along and across the rim needs (six unknowns, with some to spare).
MIN_CAP_POINTS = 10


def fit_cap_tips(curve, normals, across, pts, tree, window_mm: float, max_points: int,
                 cap_radius_mm: float | None = None) -> np.ndarray:
    """Move each curve point to the tip of the rounded cap around it (see `cap_tips`).

    ``normals`` (K, 3) are the sheet's normal at each point and ``across`` (K, 3) the
    in-sheet direction across the rim (its sign is found from the data); ``pts`` the cap
    vertices and ``tree`` their KD-tree.

    With ``cap_radius_mm`` (the cap's radius, half the leaflet's thickness) a point with
    fewer than `MIN_CAP_POINTS` (but at least 5) cap vertices in the window (a coarse
    mesh's rounded edge: a few vertices round it, columns far apart) is fitted across the
    cap only, ``u = a + b v + c v^2``, and the fit kept only if its curvature is that of
    such a cap (within a factor of two) and its vertices within a tenth of the radius of
    it. Without it such points keep their place. With it no point moves more than sqrt(2)
    radii (from anywhere on a half-round cap its tip is no farther).
    """
    if len(curve) < 3:
        return curve
    if len(curve) > max_points:
        keep = np.linspace(0, len(curve) - 1, max_points).round().astype(int)
        curve, normals, across = curve[keep], normals[keep], across[keep]
    n = normals
    tangent = np.gradient(curve, axis=0)
    t_w = tangent - np.einsum("ij,ij->i", tangent, n)[:, None] * n
    t_w /= np.maximum(np.linalg.norm(t_w, axis=1, keepdims=True), 1e-12)
    t_u = across - np.einsum("ij,ij->i", across, n)[:, None] * n - \
        np.einsum("ij,ij->i", across, t_w)[:, None] * t_w
    t_u /= np.maximum(np.linalg.norm(t_u, axis=1, keepdims=True), 1e-12)
    neighbourhoods = tree.query_ball_point(curve, window_mm)
    out = curve.copy()
    for k, idx in enumerate(neighbourhoods):
        sparse = len(idx) < MIN_CAP_POINTS
        if sparse and (cap_radius_mm is None or len(idx) < 5):
            continue
        rel = pts[idx] - curve[k]
        u, v, w = rel @ t_u[k], rel @ n[k], rel @ t_w[k]
        weight = np.exp(-0.5 * (w / (0.5 * window_mm)) ** 2)
        # a sparse cap: across it only (the window spans a few columns of it)
        design = np.stack([np.ones_like(u), v, v * v] if sparse else [np.ones_like(u), v, v * v, w, w * w, v * w])
        weighted = design * weight
        try:
            coef = np.linalg.solve(weighted @ design.T, weighted @ u)
        except np.linalg.LinAlgError:
            continue
        a, b, c = coef[:3]
        if abs(c) < 1e-9:
            continue
        if sparse:
            # a cap: its curvature, and the few vertices on the parabola (a noisy side's
            # vertices, taken for a cap's, are not)
            misfit = np.sqrt(np.average((coef @ design - u) ** 2, weights=weight))
            if not 0.5 <= 2.0 * cap_radius_mm * abs(c) <= 2.0 or misfit > 0.1 * cap_radius_mm:
                continue
        v_tip = -b / (2 * c)
        if not (v.min() <= v_tip <= v.max()):
            continue
        u_tip = a - b * b / (4 * c)
        # A cap bulges outwards: the tip is the extreme of u, on the side the cap faces.
        if np.sign(u_tip - u.mean()) != -np.sign(c) or abs(u_tip) > window_mm:
            continue
        # from anywhere on a half-round cap its tip is at most sqrt(2) radii away
        if cap_radius_mm is not None and np.hypot(u_tip, v_tip) > np.sqrt(2.0) * cap_radius_mm:
            continue
        out[k] = curve[k] + u_tip * t_u[k] + v_tip * n[k]
    return out


def smooth_curve(curve: np.ndarray, closed: bool, harmonics: int = 48, n: int | None = None) -> np.ndarray:
    """Rim curve without the zig-zag of mesh edges: resampled evenly by arc length, then a
    Fourier low-pass (closed loops, ``harmonics`` kept, i.e. features down to a
    circumference / (2 harmonics)) or a short moving average (open arcs)."""
    from .measures import resample_closed

    curve = np.asarray(curve, float)
    if closed:
        n = n or max(4 * harmonics + 1, len(curve))
        even = resample_closed(curve, n)
        spec = np.fft.rfft(even, axis=0)
        spec[harmonics + 1:] = 0
        return np.fft.irfft(spec, n=n, axis=0)
    if len(curve) < 5:
        return curve
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    t = np.linspace(0.0, s[-1], max(len(curve), 50))
    even = np.stack([np.interp(t, s, curve[:, k]) for k in range(3)], 1)
    kernel = np.ones(5) / 5
    padded = np.vstack([even[:1].repeat(2, 0), even, even[-1:].repeat(2, 0)])
    out = np.stack([np.convolve(padded[:, k], kernel, mode="valid") for k in range(3)], 1)
    out[0], out[-1] = even[0], even[-1]
    return out


def outwardness(sq: Superquadric, points, loop, to_others=None) -> np.ndarray:
    """Per loop vertex, how far out towards the annulus it is: the distance to the other
    leaflets when known, else the distance from the superquadric's axis scaled by its
    cross-section (a1, a2)."""
    if to_others is not None:
        return to_others
    local = sq.to_local(points[loop])
    return np.hypot(local[:, 0] / sq.a1, local[:, 1] / sq.a2)


def rim_distance(points, loop, others):
    """Distance (mm) from each vertex of a rim loop to the nearest of ``others`` (the
    valve's other leaflets), or None without them."""
    if others is None or len(others) == 0:
        return None
    from scipy.spatial import cKDTree

    return cKDTree(others).query(points[loop])[0]


def split_leaflet_rim(loop, vertex_omega, outwards, commissure_margin: float = 0.08):
    """Cut one leaflet's rim loop at its two omega extremes (the commissural edges).

    ``outwards`` scores each loop vertex: the arc with the larger mean is the annulus — the
    distance to the other leaflets (a closed valve's leaflets meet at their free edges) or,
    for a leaflet alone, the distance from the valve axis (the annulus is the outer arc).
    """
    w = np.unwrap(vertex_omega[loop])
    i0, i1 = int(np.argmin(w)), int(np.argmax(w))
    n = len(loop)
    arc1 = np.arange(i0, i0 + ((i1 - i0) % n) + 1) % n  # positions along the loop
    arc2 = np.arange(i1, i1 + ((i0 - i1) % n) + 1) % n
    ann, fre = (arc1, arc2) if outwards[arc1].mean() >= outwards[arc2].mean() else (arc2, arc1)
    # Leave out the commissural edges: the parts of each arc within a few percent of the
    # leaflet's omega extremes, where the rim runs from the annulus down to the free edge.
    lo, hi = w.min(), w.max()
    margin = commissure_margin * (hi - lo)

    def trim(arc):
        keep = (w[arc] > lo + margin) & (w[arc] < hi - margin)
        return loop[arc[keep] if keep.sum() >= 2 else arc]

    return (orient_and_start(trim(ann), vertex_omega, False),
            orient_and_start(trim(fre), vertex_omega, False))


def split_at_coaptation(loop, points, distance, vertex_omega, min_fraction: float = 0.15):
    """Cut one leaflet's rim loop where it leaves the other leaflets: the free edge is the
    longest stretch of the loop in contact with them (a closed valve's coaptation), the
    annulus the rest.

    Contact is told from no contact by Otsu's threshold on the loop's ``distance`` to the
    other leaflets (`rim_distance`; a closed valve's free edge lies on them, its annulus a
    leaflet length away).
    Returns (annulus, free_edge, threshold_mm), each arc ordered by increasing omega, or
    None when there is no such contact (an open valve's leaflets meet only at the
    commissures), so the caller keeps the omega-extreme cut.
    """
    if distance is None or len(loop) < 8:
        return None
    from skimage.filters import threshold_otsu

    rim = points[loop]
    threshold = float(threshold_otsu(distance))
    touching = distance < threshold
    if touching.all() or not touching.any():
        return None
    # the longest circular run of touching points, starting after a point that is not
    n = len(loop)
    order = (int(np.argmin(touching)) + np.arange(n)) % n
    t = touching[order].astype(np.int8)
    edges = np.diff(np.r_[0, t, 0])
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    k = int(np.argmax(ends - starts))
    free = np.zeros(n, bool)
    free[order[starts[k]:ends[k]]] = True
    seg = np.linalg.norm(np.roll(rim, -1, axis=0) - rim, axis=1)
    free_fraction = seg[free].sum() / seg.sum()
    # A real coaptation is a long stretch lying on the other leaflets, far closer to them
    # than the rest of the rim is.
    if not (min_fraction <= free_fraction <= 1 - min_fraction) or \
            np.median(distance[free]) > 0.25 * np.median(distance[~free]):
        return None
    # Otsu's cut lies halfway up the commissures, where the rim runs from the annulus down
    # to the coaptation; the annulus goes on until the rim first touches the other leaflets.
    touch = 2.0 * float(np.median(distance[free]))
    run = order[starts[k]:ends[k]]
    contact = np.flatnonzero(distance[run] <= touch)
    free[:] = False
    free[run[contact[0]:contact[-1] + 1]] = True
    # both arcs as runs along the loop, the annulus starting where the free edge ends
    first = run[contact[-1] + 1] if contact[-1] + 1 < len(run) else order[ends[k] % n]
    along = (first + np.arange(n)) % n
    ann, fre = loop[along[~free[along]]], loop[along[free[along]]]
    return (orient_and_start(ann, vertex_omega, False), orient_and_start(fre, vertex_omega, False),
            threshold)


def rims_of_open_surface(mesh, loops, rim_loops, vertex_eta, vertex_omega):
    """Annulus / free edge of a surface cut open at one or both rims.

    Boundary loops of the cut stand in for the missing A/V interface: where both sides
    end in their own loop at the same rim, the rim curve is their average on a common
    omega grid.
    """
    candidates = [("boundary", l) for l in loops] + [("interface", l) for l in rim_loops]
    eta_mean = np.array([vertex_eta[c].mean() for _, c in candidates])
    split = 0.5 * (eta_mean.max() + eta_mean.min())
    top = [c for (k, c), e in zip(candidates, eta_mean, strict=True) if e >= split]
    bottom = [c for (k, c), e in zip(candidates, eta_mean, strict=True) if e < split]
    if not top or not bottom:
        raise MeshError(f"an open surface with {len(loops)} boundary loop(s) whose rims could not be "
                        "told apart (all at the same height on the superquadric); give the closed "
                        "leaflet surface instead.")
    return _average_loops(mesh, top, vertex_omega), _average_loops(mesh, bottom, vertex_omega)


def _average_loops(mesh, loops, vertex_omega, n: int = 360) -> np.ndarray:
    grid = np.linspace(-np.pi, np.pi, n, endpoint=False)
    curves = []
    for l in loops:
        w = vertex_omega[l]
        order = np.argsort(w)
        ws, ps = w[order], mesh.points[l][order]
        ws_ext = np.r_[ws[-1] - 2 * np.pi, ws, ws[0] + 2 * np.pi]
        ps_ext = np.vstack([ps[-1:], ps, ps[:1]])
        curves.append(np.stack([np.interp(grid, ws_ext, ps_ext[:, k]) for k in range(3)], 1))
    return np.mean(curves, axis=0)
