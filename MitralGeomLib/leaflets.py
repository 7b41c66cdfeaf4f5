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

from .chart import (
    ChartField,
    ChartFitter,
    chart_orders,
    covered_orders,
    evaluate_chart_fields,
    folded_fraction,
    harmonic_chart,
)
from .closest import SurfaceLocator
from .errors import InputError, MeshError
from .leaflet_quality import QUALITY_BOUNDS, leaflet_quality, overlap_fractions, quality_warnings
from .leaflet_rims import (
    arclength,
    at_fractions,
    check_annulus_curve,
    commissural_corners,
    join_ring,
    meet_at_commissures,
    rim_curve,
    rims_from_ring,
    smooth_arc,
    split_rims,
    straighten_ends,
)
from .measures import best_fit_plane, polyline_length
from .mesh import Mesh, closed_grid_solid
from .parallel import map_leaflets
from .partition import ATRIAL, VENTRICULAR
from .sheet import LeafletSides, leaflet_sides
from .superquadric import grid_faces

# re-exported: the rims and the self-check were part of this module
__all__ = ["KIND", "MEDIAL", "QUALITY_BOUNDS", "ChartLeaflet", "ValveAxes", "analyze_leaflets", "check_annulus_curve",
           "commissural_corners", "join_ring", "leaflet_quality", "meet_at_commissures", "quality_warnings",
           "rims_from_ring", "smooth_arc", "split_rims", "straighten_ends"]

log = logging.getLogger(__name__)

KIND = "chart-leaflet"


MEDIAL = ("x", "y", "z")

#: Self-check bounds: above them `ValveModel.warnings` says so and the CLI exits 3.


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
    commissural_edges : the rim from each commissure (t = 0, then t = 1) to the free edge
        proper, (K, 3) input coordinates on the tip of the rounded edge; K = 1 where the
        rim turns onto the free edge at the commissure itself. The chart stops a rim band
        inside them.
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
    commissural_edges: tuple = ()

    # ----------------------------------------------------------- evaluation
    def _fields(self, level):
        medial = {k: f.at_level(level) for k, f in self.medial.items()}
        if self.log_thickness is None:  # while the model is being fitted
            return medial, None
        return medial, self.log_thickness.at_level(level)

    def mid_sheet(self, s, t, level=None):
        """Medial points (input coordinates), unit normals towards the atrium, thickness (mm)."""
        medial, thick = self._fields(level)
        fields = [medial[k] for k in MEDIAL] + ([] if thick is None else [thick])
        values, d_ds, d_dt = evaluate_chart_fields(fields, s, t)
        n = np.cross(d_ds[:3].T, d_dt[:3].T) * self.normal_sign
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        R = self.axes.rotation
        return self.axes.to_input(values[:3].T), n @ R.T, None if thick is None else np.exp(values[3])

    def tangents(self, s, t, level=None):
        """The mid-sheet's derivatives d/ds and d/dt (input coordinates, mm per unit of the
        chart), each (N, 3), from the fields' own derivatives (no differences)."""
        medial, _ = self._fields(level)
        _, d_ds, d_dt = evaluate_chart_fields([medial[k] for k in MEDIAL], s, t)
        R = self.axes.rotation
        return d_ds.T @ R.T, d_dt.T @ R.T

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
        rims = [at_fractions(c, t)[None] for c in (self.annulus_curve, self.free_edge_curve)]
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
        m, n, thick, S, T, rim = self.medial_grid(level, n_s, n_t)
        return grid_sides(m, n, thick, {"s": S, "t": T, "rim": rim})

    def solid(self, level=None, n_s: int = 40, n_t: int = 120) -> Mesh:
        """Both sides joined along their edges into one closed solid."""
        surf = self.surfaces(level, n_s, n_t)
        return closed_grid_solid(surf["atrial"], surf["ventricular"], n_s + 2, n_t)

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
        for k, edge in enumerate(self.commissural_edges):
            out[f"{prefix}/commissural_edge_{k}"] = edge
        return out

    @classmethod
    def from_saved(cls, name: str, doc: dict, arrays, prefix: str) -> ChartLeaflet:
        fields_ = {k: ChartField.from_array(arrays[f"{prefix}/{k}"], *doc["orders"][k]) for k in doc["orders"]}
        axes = ValveAxes(np.array(doc["axes"]["origin"]), np.array(doc["axes"]["rotation"]))
        return cls(name, {k: fields_[f"medial_{k}"] for k in MEDIAL}, fields_["log_thickness"], axes,
                   doc["normal_sign"], arrays[f"{prefix}/annulus_curve"], arrays[f"{prefix}/free_edge_curve"],
                   arrays[f"{prefix}/commissures"], measurements=doc.get("measurements", {}),
                   quality=doc.get("quality", {}),
                   # (models saved before they were kept have none)
                   commissural_edges=tuple(arrays[f"{prefix}/commissural_edge_{k}"] for k in (0, 1)
                                           if f"{prefix}/commissural_edge_{k}" in arrays))


# ============================================================== valve level


def grid_sides(points: np.ndarray, normals: np.ndarray, thickness_mm: np.ndarray, point_data: dict | None = None) -> dict:
    """{"atrial", "ventricular", "medial"} grid meshes of a leaflet from its mid-sheet on a
    (rows, columns) grid: ``points`` and unit ``normals`` (towards the atrium) (rows,
    columns, 3), ``thickness_mm`` (rows, columns); each side half a thickness along the
    normal, faces oriented outwards (the atrial side along +n, the ventricular along -n,
    the medial with +n); each carries ``point_data`` (arrays of rows x columns values),
    and the medial also ``thickness``."""
    rows, cols = thickness_mm.shape
    m, n, thick = points.reshape(-1, 3), normals.reshape(-1, 3), thickness_mm.ravel()
    faces = grid_faces(rows, cols)
    out = {}
    for name, sign in (("atrial", 0.5), ("ventricular", -0.5), ("medial", 0.0)):
        pts = m + sign * thick[:, None] * n
        mesh = Mesh(pts, faces)
        probe = np.einsum("ij,ij->i", mesh.face_normals(), n[faces[:, 0]])
        if (probe.mean() < 0) != (sign < 0):
            mesh = Mesh(pts, faces[:, ::-1].copy())
        mesh.point_data.update({k: np.asarray(v).ravel() for k, v in (point_data or {}).items()})
        out[name] = mesh
    out["medial"].point_data["thickness"] = thick
    return out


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


def analyze_leaflets(meshes: dict, settings, report=None, stage_reports: dict | None = None,
                     annulus_curve=None) -> tuple[dict, dict]:
    """Model every leaflet of ``meshes`` over its own chart; returns (leaflets, valve info).

    ``settings`` is the `model.Settings`; ``report(fraction, message)`` the progress;
    ``annulus_curve`` ((n, 3) mm, closed, input coordinates), when given, is the annulus:
    each leaflet's annulus arc is the part of its rim along it (`rims_from_ring`) instead
    of the valve's outer envelope.
    """
    report = report or (lambda fraction, message="": None)
    stage_reports = stage_reports if stage_reports is not None else {}
    if len(meshes) < 2:
        raise InputError("leaflets given apart need at least two leaflets of one valve (one leaflet alone "
                         "has no neighbours to place its annulus and commissures); give all leaflets, or "
                         "analyse it with Settings(leaflet_model='superquadric').")
    def sides_of(name, m):
        try:
            return leaflet_sides(m, rim_cos=settings.rim_cos)
        except MeshError as exc:
            raise MeshError(f"leaflet {name!r}: {exc}") from exc

    report(0.05, "sides of the leaflets")
    sides = map_leaflets(sides_of, meshes)
    for name, s in sides.items():
        stage_reports[f"sides/{name}"] = s.report
    report(0.15, "rims")
    curves = map_leaflets(lambda name, s: rim_curve(s), sides)
    axis = _valve_axis(sides, np.vstack(list(curves.values())))
    thickness = float(np.median([s.thickness_mm for s in sides.values()]))
    size = float(np.linalg.norm(np.ptp(np.vstack([m.points for m in meshes.values()]), axis=0)))
    tolerance = max(thickness, 0.01 * size)
    # rims traced on voxel-stepped or noisy surfaces wander by about a thickness
    if annulus_curve is None:
        arcs, centre, axis, ring = split_rims(curves, axis, tolerance, arc_sigma_mm=max(0.75, thickness))
        ring_tolerance = None
    else:
        # A ring traced by hand (e.g. on the hinge line) lies a little off the tips of the
        # leaflets' rounded edges, where the rims are traced.
        ring_tolerance = max(2.0, 3.0 * tolerance)
        arcs, centre, ring_axis, ring = rims_from_ring(curves, annulus_curve, ring_tolerance, tolerance,
                                                       arc_sigma_mm=max(0.75, thickness))
        axis = ring_axis if ring_axis @ axis >= 0 else -ring_axis
    if settings.atrial_direction is None:
        # the atrium lies on the ring's side away from the free edges (they hang into the ventricle)
        free_mean = np.mean(np.vstack([f for _, f in arcs.values()]), axis=0)
        if (free_mean - centre) @ axis > 0:
            axis = -axis
    else:
        axis = axis if axis @ np.asarray(settings.atrial_direction, float) >= 0 else -axis
    # each leaflet's atrial side is the one facing along the axis
    for s in sides.values():
        if s.vector_area(ATRIAL) @ axis < 0:
            s.flip()
    # Valve frame: z atrial; x along the line between the anterior leaflet's commissures
    # (the ends of its annulus arc), y across it towards the anterior leaflet (or towards
    # Settings.anterior_point when given); x = y cross z. The commissures are anatomical
    # landmarks; the middle of an arc moves with wherever its ends were cut.
    anterior = "anterior" if "anterior" in meshes else max(sides, key=lambda n: sides[n].side(ATRIAL)[0].area())
    if settings.anterior_point is not None:
        y = np.asarray(settings.anterior_point, float) - centre
    else:
        ends = arcs[anterior][0][[0, -1]]
        y = np.cross(axis, ends[1] - ends[0])
        if (arcs[anterior][0].mean(axis=0) - centre) @ y < 0:
            y = -y
    y = y - (y @ axis) * axis
    y /= np.linalg.norm(y)
    axes = ValveAxes(centre, np.stack([np.cross(y, axis), y, axis], 1))
    valve = {"axes": axes, "ring": ring, "rim_tolerance_mm": tolerance, "anterior": anterior,
             "given_ring": annulus_curve is not None}

    # one locator per input surface, for its self-check and the other leaflets' overlap check
    locators = map_leaflets(lambda name, m: SurfaceLocator(m), meshes)
    report(0.2, "charts and fields of the leaflets")
    leaflets = map_leaflets(
        lambda name, s: _fit_leaflet(name, s, arcs[name], axes, settings, locators[name]), sides,
        done=lambda name, i: report(0.2 + 0.6 * (i + 1) / len(sides), f"chart and fields of {name}"))
    for name, leaf in leaflets.items():
        stage_reports[f"chart/{name}"] = leaf.report  # here, in the leaflets' order
        # A free edge hangs below the annulus (into the ventricle), or by a little above it
        # where a leaflet prolapses; far above it, the leaflet is upside down or not of
        # this valve.
        leaf.quality["free_edge_height_mm"] = float(np.mean(axes.to_local(leaf.free_edge_curve)[:, 2]))
    meet_at_commissures(leaflets, reach_mm=max(3.0, 3.0 * thickness))
    for name, fraction in overlap_fractions(meshes, {n: s.thickness_mm for n, s in sides.items()}, locators).items():
        leaflets[name].quality["overlap_fraction"] = fraction
    # Neighbouring leaflets meet at the commissures: each end of an annulus arc lies by
    # the nearest end of another leaflet's arc.
    ends = {n: l.commissures for n, l in leaflets.items()}
    for name, leaf in leaflets.items():
        others = np.vstack([e for n, e in ends.items() if n != name])
        leaf.quality["commissure_gap_mm"] = float(np.linalg.norm(leaf.commissures[:, None] - others[None], axis=2)
                                                  .min(axis=1).max())
        leaf.quality["commissure_gap_bound_mm"] = 2.0 + 3.0 * thickness
        if ring_tolerance is not None:
            leaf.quality["given_annulus_distance_mm"] = float(cKDTree(ring).query(leaf.annulus_curve)[0].mean())
            leaf.quality["given_annulus_bound_mm"] = ring_tolerance
    return leaflets, valve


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
        d = arclength(c)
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


def settled_spectral_settings(settings, K: int, L: int):
    """Spectral settings of orders (K, L) for fields whose support settles early (a
    leaflet chart's fields, fibre fields): FISTA's tolerance no finer than 1e-5.

    The support is settled long before 1e-6; the debiasing least squares on it then gives
    the same fields (measured on the closed-valve family; fibre directions within 0.01 deg
    median on the phantom) at a third to half of the cost.
    """
    spec = settings.spectral_settings(K, L)
    spec.tol = max(spec.tol, 1e-5)
    return spec


def chart_gaps(s, t, grid: int = 48):
    """(s, t) of the cells of a grid over the chart with no sample near (holes, corners)."""
    g = (np.arange(grid) + 0.5) / grid
    S, T = np.meshgrid(g, g, indexing="ij")
    cells = np.stack([S.ravel(), T.ravel()], 1)
    d, _ = cKDTree(np.stack([s, t], 1)).query(cells)
    empty = d > 1.5 / grid
    return cells[empty, 0], cells[empty, 1]


def _fit_leaflet(name, sides: LeafletSides, arcs, axes: ValveAxes, settings,
                 input_locator: SurfaceLocator) -> ChartLeaflet:
    annulus, free = arcs
    atrial_full, _ = sides.side(ATRIAL)
    ventricular, _ = sides.side(VENTRICULAR)
    # The chart covers the atrial side less a band along the rim: there the two sides
    # curl round into the rounded edge and no longer pair across the leaflet, so the
    # model's surfaces stop where its samples stop instead of extrapolating (the rims
    # themselves are the annulus / free-edge curves).
    band = max(settings.rim_band_mm, 1.0 * sides.thickness_mm)
    rims = cKDTree(np.vstack([annulus, free]))
    away = rims.query(atrial_full.points)[0] > band
    inner = np.all(away[atrial_full.faces], axis=1)
    if inner.sum() < 32:
        raise MeshError(f"leaflet {name!r} has almost nothing more than {band:.2f} mm from its rim; "
                        "give a finer mesh.")
    atrial, _ = atrial_full.submesh(inner)
    corners = commissural_corners(free, window_mm=max(1.5, 2.0 * band))
    uv, atrial = _chart_of_side(atrial, annulus, free, corners)
    areas = atrial.face_areas()
    folded = folded_fraction(atrial.faces, uv, areas)
    # Mid-sheet samples from both sides: each atrial vertex with its closest point on the
    # ventricular side, and each ventricular vertex with its closest point on the charted
    # atrial side. A pair's midpoint sits at the chart position of its atrial point. The
    # two sides sample the leaflet apart, so together they carry twice the detail of one
    # (an FE-resolution leaflet has a few hundred vertices a side).
    rng = np.random.default_rng(settings.seed)
    # over five samples a mode at the largest orders (K, L = 16, 32: 33 x 65 modes) from
    # both sides together; more only cost closest-point queries
    per_side = 6000
    idx = np.arange(atrial.n_points)
    if len(idx) > per_side:
        idx = np.sort(rng.choice(idx, per_side, replace=False))
    if len(idx) < 64:
        raise MeshError(f"leaflet {name!r} has only {len(idx)} vertices away from its rim; give a finer mesh.")
    p = atrial.points[idx]
    q = SurfaceLocator(ventricular).query(p)
    thick = q.distance
    med = 0.5 * (p + q.points)
    keep = thick < 4.0 * np.median(thick)  # a ventricular hole would pair across the leaflet
    # An atrial point a band in from the rim can lie as near the rounded edge's tip as the
    # point across the leaflet from it. A pair reaching round the edge (its ventricular
    # point less than half as far from the rim as its atrial one) would put the mid-sheet
    # sample half-way to the tip, off the middle by up to a quarter of the thickness:
    # such a point still gives its offset from the mid-sheet (the thickness), not a sample of it.
    mid_pair = rims.query(q.points)[0] >= 0.5 * rims.query(p)[0]
    idx, p, med, thick, mid_pair = idx[keep], p[keep], med[keep], thick[keep], mid_pair[keep]
    weights = atrial.vertex_areas()[idx]
    s_, t_ = uv[idx, 0], uv[idx, 1]
    v_idx = np.arange(ventricular.n_points)
    if len(v_idx) > per_side:
        v_idx = np.sort(rng.choice(v_idx, per_side, replace=False))
    vp = ventricular.points[v_idx]
    foot = SurfaceLocator(atrial).query(vp)
    v_uv = np.einsum("ij,ijk->ik", foot.barycentric, uv[atrial.faces[foot.face]])
    inside = (foot.distance < 1.5 * np.median(thick)) & np.all((v_uv > 0) & (v_uv < 1), axis=1)
    if inside.sum() < 64:
        raise MeshError(f"leaflet {name!r}: only {int(inside.sum())} vertices of its ventricular side lie across "
                        "the leaflet from its atrial side; is it a thin leaflet with two sides?")
    vp, v_uv, v_med = vp[inside], v_uv[inside], 0.5 * (vp + foot.points)[inside]
    v_weights = ventricular.vertex_areas()[v_idx][inside]
    both_s, both_t = np.r_[s_[mid_pair], v_uv[:, 0]], np.r_[t_[mid_pair], v_uv[:, 1]]
    width = 0.5 * (polyline_length(annulus, closed=False) + polyline_length(free, closed=False))
    area = float(areas.sum())
    spacing = np.sqrt(area / max(atrial.n_points + ventricular.n_points, 1))
    K, L = settings.K, settings.L
    if K is None or L is None:
        k_auto, l_auto = chart_orders(len(both_s), area / max(width, 1e-9), width, spacing,
                                      feature_mm=settings.chart_feature_mm)
        k_auto, l_auto = covered_orders(both_s, both_t, min(k_auto, 16), min(l_auto, 32), min_per_cell=1,
                                        max_empty=0.05)
        K = k_auto if K is None else K
        L = l_auto if L is None else L
    local = axes.to_local(np.vstack([med[mid_pair], v_med]))
    spec = settled_spectral_settings(settings, K, L)
    sheet_fitter = ChartFitter(both_s, both_t, np.r_[weights[mid_pair], v_weights], K, L, spec, chart_gaps)
    medial = {k: sheet_fitter.fit(local[:, j]) for j, k in enumerate(MEDIAL)}
    leaf = ChartLeaflet(name, medial, None, axes, 1.0, annulus, free[corners[0]:corners[1] + 1],
                        np.stack([annulus[0], annulus[-1]]),
                        commissural_edges=(free[:corners[0] + 1], free[corners[1]:][::-1]))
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
    mv, nv, _ = leaf.mid_sheet(v_uv[:, 0], v_uv[:, 1])
    offset_v = np.einsum("ij,ij->i", vp - mv, nv)
    ventricular_offset = ChartFitter(v_uv[:, 0], v_uv[:, 1], v_weights, K, L, spec, chart_gaps).fit(offset_v)
    across = offset_a - ventricular_offset.evaluate(s_, t_)
    # A side pair closer than a quarter of the leaflet's median thickness measures no
    # thickness (sides curling into the rim at a corner, or a defect of the input): those
    # samples take the smooth trend of the others instead of pulling the field down.
    median = float(np.median(across))
    if median <= 0:
        raise MeshError(f"leaflet {name!r}: its sides do not lie either side of its mid-sheet; is it a thin "
                        "leaflet with two sides?")
    feature = settings.chart_thickness_feature_mm or max(settings.chart_feature_mm, 3.0 * median)
    atrial_spacing = np.sqrt(area / max(atrial.n_points, 1))
    k_t, l_t = chart_orders(len(idx), area / max(width, 1e-9), width, atrial_spacing, feature_mm=feature)
    k_t, l_t = min(K, k_t), min(L, l_t)
    thickness_fitter = ChartFitter(s_, t_, weights, k_t, l_t, settled_spectral_settings(settings, k_t, l_t), chart_gaps)
    unpaired = across < 0.25 * median
    log_across = np.log(np.maximum(across, 0.25 * median))
    if unpaired.any():
        sw = np.sqrt(weights[~unpaired])
        design = thickness_fitter.design
        trend = np.linalg.lstsq(design[~unpaired] * sw[:, None], log_across[~unpaired] * sw, rcond=None)[0]
        log_across[unpaired] = design[unpaired] @ trend
    offsets_field = thickness_fitter.fit(log_across)
    # A leaflet is no thinner than the distance from its atrial side to its ventricular
    # side, which a thickness along any normal cannot undercut. By the commissural corners
    # the modelled mid-sheet leans (its normal 7-17 deg off within 3 mm of a corner), and
    # the offsets along it ran up to 0.1 mm thin there, 0.4 mm at the corner, where the
    # side-to-side distance is good to 0.01 mm (clean closed phantoms: thickness RMS
    # 0.010-0.027 -> 0.004-0.006 mm). Elsewhere that distance is the smaller (it picks the
    # nearest bump of a rough side), so the two are compared as fitted fields, not sample
    # by sample, which on noisy sides would keep every sample's upward scatter.
    apart_field = thickness_fitter.fit(np.log(np.maximum(thick, 0.25 * median)))
    leaf.log_thickness = thickness_fitter.fit(np.maximum(offsets_field.evaluate(s_, t_),
                                                         apart_field.evaluate(s_, t_)))
    leaf.partition = sides
    leaf.report = {"orders": [int(K), int(L)], "thickness_orders": [int(k_t), int(l_t)], "samples": int(len(both_s)),
                   "chart_folded_fraction": folded,
                   "unpaired_samples": int(unpaired.sum()),
                   "measured_thickness_mm": [float(np.percentile(across[~unpaired], 1)),
                                             float(np.percentile(across[~unpaired], 99))],
                   "rim_band_mm": band, "commissural_edges_mm": [float(arclength(free[:corners[0] + 1])[-1]),
                                                                 float(arclength(free[corners[1]:])[-1])]}
    leaf.quality = leaflet_quality(leaf, sides.mesh, folded, settings, locator=input_locator)
    return leaf
