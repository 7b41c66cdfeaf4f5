"""Atrial / ventricular partition of a leaflet surface, its rims, and the valve frame.

Thesis C.4: each triangle is projected on the fitted superquadric; a triangle whose normal
makes an acute angle with the superquadric's outward normal at the projected centroid is
ventricular, an obtuse one atrial. The labels are cleaned on the triangle adjacency graph
(uncertain near-perpendicular triangles take their neighbours' side, each side is kept as
one connected region, islands are absorbed). Edges between the two sides (or the surface's
own boundary loops) are the rims: the annulus (nearer the atrium, larger eta) and the free
edge. One leaflet alone has one rim loop: cut at its coaptation with the other leaflets
(closed valve) or else at its omega extremes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from .errors import MeshError
from .mesh import Mesh
from .superquadric import Superquadric

log = logging.getLogger(__name__)

ATRIAL, VENTRICULAR, UNASSIGNED = 0, 1, 2

#: Kinds of input the partition recognises.
KINDS = ("valve", "open-valve", "leaflet", "single-sheet")


@dataclass
class ValveFrame:
    """Anatomical frame: z valve axis (atrium up), x commissural, y towards the anterior leaflet."""

    origin: np.ndarray
    rotation: np.ndarray  # columns x, y, z in input coordinates
    anterior_inferred: bool = True
    landmarks: dict = field(default_factory=dict)  # A, P, AL, PM on a closed annulus (`annulus_landmarks`)

    def to_local(self, points):
        return (np.asarray(points, float) - self.origin) @ self.rotation


@dataclass
class Partition:
    """Result of `partition`.

    Attributes
    ----------
    labels : (M,) int8, per input triangle: 0 atrial, 1 ventricular, 2 unassigned
    kind : one of KINDS
    annulus, free_edge : (K, 3) ordered curves in input coordinates (closed for a whole
        valve, open arcs for one leaflet), increasing omega
    annulus_eta_omega, free_edge_eta_omega : (K, 2) their (eta, omega) on the superquadric
    atrial, ventricular : (Mesh, vertex_map) sub-meshes and their input vertex indices
        (for a single sheet, both are the sheet)
    report : dict of figures (genus, loops, folded fraction, label counts, ...)
    domain_edges : ((K, 2), (K, 2)) or None
        Upper and lower edge, in (eta, omega), of the region the surface covers on the
        superquadric, when they are not the annulus and the free edge: one leaflet of a
        closed valve is cut at its coaptation with the others (anatomy), while the spectral
        fields need edges that are functions of omega (cut at the omega extremes).
    """

    labels: np.ndarray
    kind: str
    annulus: np.ndarray
    free_edge: np.ndarray
    annulus_eta_omega: np.ndarray
    free_edge_eta_omega: np.ndarray
    atrial: tuple
    ventricular: tuple
    frame: ValveFrame | None = None
    report: dict = field(default_factory=dict)
    rim_points: np.ndarray | None = None  # every rim vertex (commissural edges included)
    domain_edges: tuple | None = None

    @property
    def closed_rims(self) -> bool:
        """True when the annulus and free edge are closed loops (a whole valve)."""
        return self.kind in ("valve", "open-valve") or bool(self.report.get("rims_closed", False))

    @property
    def domain(self) -> tuple[np.ndarray, np.ndarray]:
        """(upper, lower) edges of the surface's (eta, omega) domain, each (K, 2)."""
        return self.domain_edges or (self.annulus_eta_omega, self.free_edge_eta_omega)


def _majority_fill(adj: sparse.csr_matrix, labels: np.ndarray, uncertain: np.ndarray, rounds: int = 50):
    """Give uncertain triangles the majority side of their certain neighbours, repeatedly."""
    labels = labels.copy()
    todo = uncertain.copy()
    for _ in range(rounds):
        if not todo.any():
            break
        known = ~todo
        votes_v = adj @ (known & (labels == VENTRICULAR)).astype(np.int32)
        votes_a = adj @ (known & (labels == ATRIAL)).astype(np.int32)
        decide = todo & ((votes_v + votes_a) > 0)
        labels[decide & (votes_v > votes_a)] = VENTRICULAR
        labels[decide & (votes_a > votes_v)] = ATRIAL
        tie = decide & (votes_a == votes_v)
        todo = todo & ~decide | tie
        if not decide.any():
            break
    return labels, todo


def _keep_one_region_per_side(adj, labels, areas, valid):
    """Absorb every island: only the largest connected region of each side survives."""
    labels = labels.copy()
    for _ in range(10):
        changed = False
        for side, other in ((ATRIAL, VENTRICULAR), (VENTRICULAR, ATRIAL)):
            sel = valid & (labels == side)
            if not sel.any():
                continue
            idx = np.flatnonzero(sel)
            sub = adj[idx][:, idx]
            n_comp, comp = csgraph.connected_components(sub, directed=False)
            if n_comp <= 1:
                continue
            comp_area = np.bincount(comp, weights=areas[idx])
            keep = np.argmax(comp_area)
            flip = idx[comp != keep]
            labels[flip] = other
            changed = True
        if not changed:
            break
    return labels


def _chain_edges(edges: np.ndarray) -> list[np.ndarray]:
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


def _orient_and_start(curve_idx, omega, closed):
    """Order a loop by increasing omega, starting at the smallest omega."""
    w = omega[curve_idx]
    if _unwrap_order(w) < 0:
        curve_idx = curve_idx[::-1]
        w = w[::-1]
    if closed:
        k = int(np.argmin(w))
        curve_idx = np.roll(curve_idx, -k)
    return curve_idx


def partition(mesh: Mesh, sq: Superquadric, *, rim_cos: float = 0.35, anterior_point=None,
              fragment_area_fraction: float = 0.05, other_leaflets=None) -> Partition:
    """Split a leaflet surface into its atrial and ventricular sides and find its rims.

    Parameters
    ----------
    mesh : Mesh
        The leaflets: one closed genus-1 surface (open valve), a surface cut open at the
        annulus, one leaflet as a closed thin solid, or a single-sheet mid-surface. Pieces
        smaller than ``fragment_area_fraction`` of the largest are left unassigned
        (chordae / papillary fragments).
    sq : Superquadric
        The fitted superquadric (`superquadric.fit`).
    rim_cos : float
        Triangles whose normal is within ``acos(rim_cos)`` of perpendicular to the
        superquadric normal are uncertain and take their neighbours' side.
    anterior_point : (3,), optional
        A point on or towards the anterior leaflet, for the valve frame's +y.
    other_leaflets : (P, 3), optional
        Points of the valve's other leaflets when ``mesh`` is one leaflet: its free edge
        is the part of its rim nearer them (a closed valve's leaflets meet there).

    Raises
    ------
    MeshError
        For inputs that are none of the supported kinds, with the figures behind it.
    """
    half_edges = mesh.half_edges()
    mesh.validate(half_edges=half_edges)
    m = mesh.n_faces
    adj = mesh.face_adjacency(half_edges)
    comp = mesh.face_components(adj)
    cross = mesh._face_cross()
    twice_area = np.linalg.norm(cross, axis=1)
    areas = 0.5 * twice_area
    comp_area = np.bincount(comp, weights=areas)
    main_area = comp_area.max()
    valid = comp_area[comp] >= fragment_area_fraction * main_area
    report: dict = {"triangles": int(m), "pieces": int(len(comp_area)),
                    "fragment_triangles": int((~valid).sum())}

    # The superquadric normal at a triangle's foot is taken as the mean of its vertices'
    # foot normals: a closed mesh has half as many vertices as triangles, the vertices'
    # (eta, omega) are needed later anyway, and the sign test only needs the direction.
    # A loose tolerance (1e-6 of the size, ~20 nm) halves the projection's iterations.
    vertex_foot = sq.project(mesh.points, tol=1e-6)
    vertex_eta, vertex_omega = vertex_foot.eta, vertex_foot.omega
    vertex_n_sq = sq.normal(vertex_eta, vertex_omega)
    n_sq = vertex_n_sq[mesh.faces[:, 0]] + vertex_n_sq[mesh.faces[:, 1]] + vertex_n_sq[mesh.faces[:, 2]]
    face_normals = np.divide(cross, twice_area[:, None], out=np.zeros_like(cross), where=twice_area[:, None] > 0)
    dots = np.einsum("ij,ij->i", face_normals, n_sq) / np.maximum(np.linalg.norm(n_sq, axis=1), 1e-12)
    face_omega = vertex_omega[mesh.faces[:, 0]]
    valid_mesh, valid_map = (mesh, None) if valid.all() else mesh.submesh(valid)
    edges, edge_use = (half_edges if valid.all() else valid_mesh.half_edges()).edge_counts()
    closed = bool(np.all(edge_use == 2))
    # boundary loops, numbered as the input's vertices
    loops = [] if closed else [l if valid_map is None else valid_map[l] for l in valid_mesh.boundary_loops()]
    used = int(np.count_nonzero(np.bincount(valid_mesh.faces.ravel(), minlength=valid_mesh.n_points)))
    chi = used - len(edges) + valid_mesh.n_faces
    n_pieces = int(np.count_nonzero(comp_area >= fragment_area_fraction * main_area))
    # omega coverage of the valid triangles
    w_valid = face_omega[valid]
    hist = np.histogram(w_valid, bins=72, range=(-np.pi, np.pi), weights=areas[valid])[0]
    coverage = float(np.mean(hist > 0.02 * hist.mean()))
    frac_pos = float(np.sum(areas[valid][dots[valid] > 0]) / areas[valid].sum())
    report.update({"closed": bool(closed), "euler_characteristic": int(chi),
                   "boundary_loops": len(loops), "omega_coverage": coverage,
                   "outward_facing_area_fraction": frac_pos, "valve_pieces": n_pieces})

    # ---- single-sheet surface: almost all triangles face one way, open
    if not closed and (frac_pos > 0.95 or frac_pos < 0.05):
        return _single_sheet(mesh, sq, vertex_eta, vertex_omega, valid, loops, report, anterior_point,
                             other_leaflets)

    labels = np.full(m, UNASSIGNED, np.int8)
    labels[valid & (dots > 0)] = VENTRICULAR
    labels[valid & (dots <= 0)] = ATRIAL
    uncertain = valid & (np.abs(dots) < rim_cos)
    labels, _ = _majority_fill(adj, labels, uncertain)
    labels = _keep_one_region_per_side(adj, labels, areas, valid)
    labels[~valid] = UNASSIGNED

    # Folded projections: triangles whose image in (eta, omega) is turned over relative to
    # the majority of their side -- a surface that doubles back on itself in the domain.
    # (eta, omega) of the vertices that are needed: those of the rims and of a sample of
    # triangles for the folded fraction (projecting every vertex would double the cost).
    rng = np.random.default_rng(0)
    sample = np.flatnonzero(labels != UNASSIGNED)
    if len(sample) > 50000:
        sample = np.sort(rng.choice(sample, 50000, replace=False))
    report["label_counts"] = {name: int(np.count_nonzero(labels == v))
                              for name, v in (("atrial", ATRIAL), ("ventricular", VENTRICULAR),
                                              ("unassigned", UNASSIGNED))}

    # ---- rims: A/V interface edges and boundary loops
    fa, fb = half_edges.pair_a // 3, half_edges.pair_b // 3
    interface = (labels[fa] != labels[fb]) & (labels[fa] != UNASSIGNED) & (labels[fb] != UNASSIGNED)
    rim_edges = np.sort(half_edges.directed[half_edges.pair_a[interface]], axis=1)
    rim_loops = _chain_edges(rim_edges)
    folded = _folded_fraction(mesh, labels, vertex_eta, vertex_omega, sample, areas)
    report["folded_fraction"] = folded
    report["rim_loops"] = len(rim_loops)

    genus = (2 - chi) // 2 if closed and n_pieces == 1 else None
    report["genus"] = genus
    coaptation = None
    if closed and n_pieces == 1 and genus == 1 and len(rim_loops) == 2 and coverage > 0.9:
        kind = "valve"
        eta_mean = [vertex_eta[l].mean() for l in rim_loops]
        ann_i = int(np.argmax(eta_mean))
        ann = _orient_and_start(rim_loops[ann_i], vertex_omega, True)
        fre = _orient_and_start(rim_loops[1 - ann_i], vertex_omega, True)
    elif closed and n_pieces == 1 and genus == 0 and coverage < 0.9 and len(rim_loops) == 1:
        kind = "leaflet"
        loop = rim_loops[0]
        to_others = _rim_distance(mesh.points, loop, other_leaflets)
        ann, fre = _split_leaflet_rim(loop, vertex_omega, _outwards(sq, mesh.points, loop, to_others))
        coaptation = _split_at_coaptation(loop, mesh.points, to_others, vertex_omega)
        if coaptation is not None:
            domain_rims, (ann, fre) = (ann, fre), coaptation[:2]
            report["coaptation_contact_mm"] = coaptation[2]
    elif not closed and len(loops) >= 2:
        kind = "open-valve"
        ann, fre = _rims_of_open_surface(mesh, loops, rim_loops, vertex_eta, vertex_omega)
    else:
        reason = _refusal(closed, genus, coverage, rim_loops, loops, folded, n_pieces)
        raise MeshError(reason)

    report["kind"] = kind
    atrial = mesh.submesh(labels == ATRIAL)
    ventricular = mesh.submesh(labels == VENTRICULAR)
    if atrial[0].n_faces == 0 or ventricular[0].n_faces == 0:
        raise MeshError("the partition found no " + ("atrial" if atrial[0].n_faces == 0 else "ventricular")
                        + " side; check that the superquadric was fitted to this surface.")
    closed_rims = kind in ("valve", "open-valve")
    rims = [ann, fre] + (list(domain_rims) if kind == "leaflet" and coaptation is not None else [])
    rims = [smooth_curve(mesh.points[r] if r.dtype.kind == "i" else r, closed_rims) for r in rims]
    if kind in ("valve", "leaflet"):
        # Rims drawn by the A/V label boundary wander across the cap with the noise of the
        # triangle normals; the cap's tip, fitted to all cap vertices nearby, does not.
        cap = valid & (np.abs(dots) < 0.8)
        rims = [smooth_curve(c, closed_rims) for c in cap_tips(mesh, sq, rims, cap)]
    ann_pts, fre_pts = rims[:2]
    part = Partition(labels, kind, ann_pts, fre_pts,
                     _eta_omega(sq, ann_pts), _eta_omega(sq, fre_pts), atrial, ventricular, None, report)
    if len(rims) == 4:
        part.domain_edges = (_eta_omega(sq, rims[2]), _eta_omega(sq, rims[3]))
    part.frame = valve_frame(sq, part, anterior_point)
    report["anterior_inferred"] = part.frame.anterior_inferred
    part.rim_points = mesh.points[np.unique(np.concatenate(rim_loops))] if rim_loops else None
    return part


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


def fit_cap_tips(curve, normals, across, pts, tree, window_mm: float, max_points: int) -> np.ndarray:
    """Move each curve point to the tip of the rounded cap around it (see `cap_tips`).

    ``normals`` (K, 3) are the sheet's normal at each point and ``across`` (K, 3) the
    in-sheet direction across the rim (its sign is found from the data); ``pts`` the cap
    vertices and ``tree`` their KD-tree.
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
    sigma_w = 0.5 * window_mm
    for k, idx in enumerate(neighbourhoods):
        if len(idx) < 10:
            continue
        rel = pts[idx] - curve[k]
        u, v, w = rel @ t_u[k], rel @ n[k], rel @ t_w[k]
        weight = np.exp(-0.5 * (w / sigma_w) ** 2)
        design = np.stack([np.ones_like(u), v, v * v, w, w * w, v * w])
        weighted = design * weight
        try:
            a, b, c = np.linalg.solve(weighted @ design.T, weighted @ u)[:3]
        except np.linalg.LinAlgError:
            continue
        if abs(c) < 1e-9:
            continue
        v_tip = -b / (2 * c)
        if not (v.min() <= v_tip <= v.max()):
            continue
        u_tip = a - b * b / (4 * c)
        # A cap bulges outwards: the tip is the extreme of u, on the side the cap faces.
        if np.sign(u_tip - u.mean()) != -np.sign(c) or abs(u_tip) > window_mm:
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


def _outwards(sq: Superquadric, points, loop, to_others=None) -> np.ndarray:
    """Per loop vertex, how far out towards the annulus it is: the distance to the other
    leaflets when known, else the distance from the superquadric's axis scaled by its
    cross-section (a1, a2)."""
    if to_others is not None:
        return to_others
    local = sq.to_local(points[loop])
    return np.hypot(local[:, 0] / sq.a1, local[:, 1] / sq.a2)


def _eta_omega(sq: Superquadric, pts: np.ndarray) -> np.ndarray:
    pr = sq.project(pts)
    return np.stack([pr.eta, pr.omega], 1)


def _folded_fraction(mesh: Mesh, labels: np.ndarray, eta, omega, sample, face_areas) -> float:
    """Area fraction of (sampled) triangles whose image in (eta, omega) is turned over
    relative to the majority of their side."""
    f = mesh.faces[sample]
    labels = labels[sample]
    e, w = eta[f], omega[f]
    dw1 = np.angle(np.exp(1j * (w[:, 1] - w[:, 0])))
    dw2 = np.angle(np.exp(1j * (w[:, 2] - w[:, 0])))
    signed = (e[:, 1] - e[:, 0]) * dw2 - (e[:, 2] - e[:, 0]) * dw1
    areas = face_areas[sample]
    folded_area = 0.0
    total = 0.0
    for side in (ATRIAL, VENTRICULAR):
        sel = labels == side
        if not sel.any():
            continue
        s = np.sign(signed[sel])
        major = 1.0 if np.sum(areas[sel][s > 0]) >= np.sum(areas[sel][s < 0]) else -1.0
        folded_area += float(np.sum(areas[sel][s == -major]))
        total += float(areas[sel].sum())
    return folded_area / total if total else 0.0


def _rim_distance(points, loop, others):
    """Distance (mm) from each vertex of a rim loop to the nearest of ``others`` (the
    valve's other leaflets), or None without them."""
    if others is None or len(others) == 0:
        return None
    from scipy.spatial import cKDTree

    return cKDTree(others).query(points[loop])[0]


def _split_leaflet_rim(loop, vertex_omega, outwards, commissure_margin: float = 0.08):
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

    return (_orient_and_start(trim(ann), vertex_omega, False),
            _orient_and_start(trim(fre), vertex_omega, False))


def _split_at_coaptation(loop, points, distance, vertex_omega, min_fraction: float = 0.15):
    """Cut one leaflet's rim loop where it leaves the other leaflets: the free edge is the
    longest stretch of the loop in contact with them (a closed valve's coaptation), the
    annulus the rest.

    Contact is told from no contact by Otsu's threshold on the loop's ``distance`` to the
    other leaflets (`_rim_distance`; a closed valve's free edge lies on them, its annulus a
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
    return (_orient_and_start(ann, vertex_omega, False), _orient_and_start(fre, vertex_omega, False),
            threshold)


def _rims_of_open_surface(mesh, loops, rim_loops, vertex_eta, vertex_omega):
    """Annulus / free edge of a surface cut open at one or both rims.

    Boundary loops of the cut stand in for the missing A/V interface: where both sides
    end in their own loop at the same rim, the rim curve is their average on a common
    omega grid.
    """
    candidates = [("boundary", l) for l in loops] + [("interface", l) for l in rim_loops]
    eta_mean = np.array([vertex_eta[c].mean() for _, c in candidates])
    split = 0.5 * (eta_mean.max() + eta_mean.min())
    top = [c for (k, c), e in zip(candidates, eta_mean) if e >= split]
    bottom = [c for (k, c), e in zip(candidates, eta_mean) if e < split]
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


def _refusal(closed, genus, coverage, rim_loops, loops, folded, n_pieces) -> str:
    figures = (f"(closed: {closed}, genus: {genus}, valve pieces: {n_pieces}, boundary loops: {len(loops)}, "
               f"atrial/ventricular rim loops found: {len(rim_loops)}, omega coverage: {coverage:.0%}, "
               f"folded projections: {folded:.1%})")
    if closed and genus == 0 and coverage >= 0.9:
        return ("this closed surface has no hole through it: it is not the ring of leaflets of an "
                "open valve. It may be a closed (systolic) valve whose two leaflets were fused into one "
                "surface at the coaptation line, or a blob/sphere " + figures + ". Give the leaflets as "
                "separate segments (e.g. anterior and posterior) and analyse them over one shared superquadric.")
    if n_pieces > 1:
        return ("the surface is in several large pieces " + figures + "; give one valve surface, or the "
                "leaflets as separate segments, each analysed on its own.")
    return ("the surface is not one of the forms the partition handles (a closed genus-1 valve, a valve "
            "cut open at its rims, one leaflet as a closed thin solid, or a single-sheet mid-surface) "
            + figures + ". Check the segmentation for holes, handles or merged structures.")


def _single_sheet(mesh, sq, vertex_eta, vertex_omega, valid, loops, report, anterior_point,
                  other_leaflets=None):
    if len(loops) >= 2:
        eta_mean = [vertex_eta[l].mean() for l in loops]
        order = np.argsort(eta_mean)[::-1]
        ann = _orient_and_start(loops[order[0]], vertex_omega, True)
        fre = _orient_and_start(loops[order[-1]], vertex_omega, True)
        kind = "single-sheet"
        report["rims_closed"] = True
    elif len(loops) == 1 and report["omega_coverage"] < 0.9:
        to_others = _rim_distance(mesh.points, loops[0], other_leaflets)
        ann, fre = _split_leaflet_rim(loops[0], vertex_omega, _outwards(sq, mesh.points, loops[0], to_others))
        kind = "single-sheet"
    else:
        raise MeshError("a single-sheet surface needs an annulus and a free-edge boundary, but "
                        f"{len(loops)} boundary loop(s) were found; check the surface.")
    labels = np.where(valid, UNASSIGNED, UNASSIGNED).astype(np.int8)
    report["kind"] = kind
    report["single_sheet"] = True
    sheet = mesh.submesh(valid)
    ann_pts, fre_pts = mesh.points[ann], mesh.points[fre]
    part = Partition(labels, kind, ann_pts, fre_pts, _eta_omega(sq, ann_pts), _eta_omega(sq, fre_pts),
                     sheet, sheet, None, report)
    part.frame = valve_frame(sq, part, anterior_point)
    return part


def valve_frame(sq: Superquadric, part: Partition, anterior_point=None) -> ValveFrame:
    """z = superquadric axis (atrium up), x = its a1 axis (commissures), y anterior; with
    the annulus landmarks when the annulus is a closed ring.

    Anterior is +y of the frame: towards ``anterior_point`` if given, otherwise the half
    whose leaflets are longer (the larger eta span between annulus and free edge), which
    the frame records as inferred.
    """
    R = sq.rotation.copy()
    origin = sq.center.copy()
    inferred = anterior_point is None
    if anterior_point is not None:
        flip = float((np.asarray(anterior_point, float) - origin) @ R[:, 1]) < 0
    else:
        ann, fre = part.domain
        grid = np.linspace(-np.pi, np.pi, 73)[:-1]

        def at(curve):
            order = np.argsort(curve[:, 1])
            w, e = curve[order, 1], curve[order, 0]
            return np.interp(grid, np.r_[w[-1] - 2 * np.pi, w, w[0] + 2 * np.pi], np.r_[e[-1], e, e[0]])

        span = at(ann) - at(fre)
        pos = np.sin(grid) > 0
        flip = span[~pos].mean() > span[pos].mean() if (pos.any() and (~pos).any()) else False
    if flip:
        R[:, 0] *= -1
        R[:, 1] *= -1
    frame = ValveFrame(origin, R, inferred)
    if part.closed_rims and len(part.annulus) > 8:
        from .measures import annulus_landmarks

        frame.landmarks = annulus_landmarks(part.annulus, R)
    return frame
