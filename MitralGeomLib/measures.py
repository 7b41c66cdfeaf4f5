"""Valve measurements: annulus ring, leaflet areas, rims (mm, mm*mm).

Where SlicerHeart's mitral valve preset (Valve Quantification, ``MeasurementPresetMitralValve``
and its base ``MeasurementPreset``) reports the same quantity, the metric name and unit are
its own: "Annulus circumference (3D)", "A-P distance", "AL-PM distance", "Annulus height",
"Annulus area (2D)" / "(3D)", "Leaflet area (atrial) - <segment> (3D)", areas in mm*mm.
Two definitions differ: SlicerHeart takes A-P and AL-PM between annulus points it places
(or the user moves), here between the points where the ring crosses the valve frame's y and
x axis lines through its centroid (`annulus_landmarks`); and its 3-D annulus area is a
thin-plate "soap bubble", here a minimal surface. Metrics it does not have (free edge,
AHCWR, leaflet length, thickness) keep descriptive names.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError

#: Leaflet area metric, by part: "all", "anterior", "posterior" (or a leaflet's name).
LEAFLET_AREA = "Leaflet area (atrial) - {} (3D)"

#: Metric name -> unit, in report order.
UNITS = {
    "Annulus circumference (3D)": "mm",
    "Annulus area (3D)": "mm*mm",
    "Annulus area (2D)": "mm*mm",
    "A-P distance": "mm",
    "AL-PM distance": "mm",
    "Annulus height": "mm",
    "AHCWR": "%",
    "Free edge length": "mm",
    **{LEAFLET_AREA.format(part): "mm*mm" for part in ("all", "anterior", "posterior")},
    "Mean leaflet length": "mm",
    "Mean thickness": "mm",
    "Thickness SD": "mm",
    "Min thickness": "mm",
    "Max thickness": "mm",
}


def polyline_length(curve: np.ndarray, closed: bool = True) -> float:
    c = np.asarray(curve, float)
    seg = np.diff(np.vstack([c, c[:1]]) if closed else c, axis=0)
    return float(np.linalg.norm(seg, axis=1).sum())


def resample_closed(curve: np.ndarray, n: int) -> np.ndarray:
    """``n`` points evenly spaced by arc length along a closed polyline."""
    c = np.asarray(curve, float)
    ring = np.vstack([c, c[:1]])
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(ring, axis=0), axis=1))]
    t = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.stack([np.interp(t, s, ring[:, k]) for k in range(3)], 1)


def best_fit_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centroid, unit normal) of the least-squares plane."""
    p = np.asarray(points, float)
    c = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c, full_matrices=False)
    return c, vt[2]


@dataclass
class RingFrame:
    """In-plane frame of an annulus ring: z its plane normal, x commissural, y antero-posterior."""

    origin: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray

    def local(self, points):
        d = np.asarray(points, float) - self.origin
        return np.stack([d @ self.x, d @ self.y, d @ self.z], 1)


def ring_frame(ring: np.ndarray, frame: np.ndarray | None = None) -> RingFrame:
    """Frame of a ring: from a valve frame (columns x, y, z) if given, else from the ring.

    Without a valve frame the commissural axis is the ring's long in-plane principal axis
    and the sign of y and z are arbitrary (only distances are taken from it).
    """
    c, n = best_fit_plane(ring)
    if frame is not None:
        frame = np.asarray(frame, float)
        z = frame[:, 2] / np.linalg.norm(frame[:, 2])
        x = frame[:, 0] - (frame[:, 0] @ z) * z
        x /= np.linalg.norm(x)
    else:
        z = n
        d = ring - c
        d -= np.outer(d @ z, z)
        _, vecs = np.linalg.eigh(d.T @ d)
        x = vecs[:, 2]
    y = np.cross(z, x)
    return RingFrame(c, x, y, z)


def _crossings(local_xy: np.ndarray, direction: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices and positions where a closed planar curve crosses the axis line through the
    origin along ``direction`` (the other coordinate changes sign): (K,) segment starts,
    (K,) interpolation fractions, (K,) positions along the axis."""
    other = 1 - direction
    a = local_xy
    b = np.roll(local_xy, -1, axis=0)
    crosses = np.flatnonzero(np.sign(a[:, other]) != np.sign(b[:, other]))
    t = a[crosses, other] / (a[crosses, other] - b[crosses, other])
    pos = a[crosses, direction] + t * (b[crosses, direction] - a[crosses, direction])
    return crosses, t, pos


def annulus_landmarks(ring: np.ndarray, frame: np.ndarray | None = None, n: int = 720) -> dict:
    """A, P, AL and PM points on a closed annulus ring (mm, input coordinates): SlicerHeart's
    names for the anterior and posterior points and the anterolateral and posteromedial
    commissures.

    They are where the ring, seen along the valve axis (the frame's z; without a frame its
    plane normal, and the signs are arbitrary), crosses the y (A at +y, P at -y) and x axis
    lines through its centroid; "A-P distance" and "AL-PM distance" are the distances
    between them. The valve frame is right-handed (x = y cross z, z towards the atrium, y
    anterior), so seen from the atrium with anterior at 12 o'clock +x is at 3 o'clock: the
    posteromedial commissure in a patient's coordinates (LPS or RAS). In mirrored data or
    data without patient orientation AL and PM swap with the handedness, and A / P are
    only as right as the frame's anterior direction.
    """
    even = resample_closed(np.asarray(ring, float), n)
    return _landmarks_of(even, ring_frame(even, frame).local(even)[:, :2])


def _landmarks_of(even: np.ndarray, loc: np.ndarray) -> dict:
    """Landmarks of an evenly resampled ring from its in-plane frame coordinates."""
    n = len(even)
    out = {}
    for direction, (plus, minus) in ((1, ("A", "P")), (0, ("PM", "AL"))):
        start, t, pos = _crossings(loc, direction)
        if len(pos) < 2:
            continue
        for name, k in ((plus, int(np.argmax(pos))), (minus, int(np.argmin(pos)))):
            a, b = even[start[k]], even[(start[k] + 1) % n]
            out[name] = a + t[k] * (b - a)
    return out


def join_arcs(arcs, max_gap_fraction: float = 0.1) -> np.ndarray | None:
    """One closed ring from open arcs that run around it (the annulus parts of leaflets
    given apart), or None when they do not close up.

    Each next arc is the remaining one, either way round, whose start is nearest the ring's
    end; the gaps (the commissures, where no leaflet's annulus part reaches) are bridged by
    straight segments and must each be shorter than ``max_gap_fraction`` of the ring.
    """
    arcs = [np.asarray(a, float) for a in arcs if len(a) >= 2]
    if len(arcs) < 2:
        return None
    ring, rest, gaps = arcs[0], arcs[1:], []
    while rest:
        gap, i, arc = min(((float(np.linalg.norm(c[0] - ring[-1])), i, c)
                           for i, a in enumerate(rest) for c in (a, a[::-1])), key=lambda t: t[0])
        gaps.append(gap)
        ring = np.vstack([ring, arc])
        rest.pop(i)
    gaps.append(float(np.linalg.norm(ring[0] - ring[-1])))
    return ring if max(gaps) <= max_gap_fraction * polyline_length(ring) else None


def ring_valve_frame(ring: np.ndarray, below=None, anterior=None) -> np.ndarray:
    """Right-handed valve frame (columns x, y, z) of an annulus ring: z its plane normal,
    towards the atrium (away from the points ``below``, e.g. the free edges); x its long
    in-plane axis (commissural); y towards the points ``anterior`` (e.g. the anterior
    leaflet's annulus part). Without them the signs are arbitrary."""
    rf = ring_frame(resample_closed(ring, 720))  # even spacing: arcs may be sampled differently
    x, y, z = rf.x, rf.y, rf.z
    if below is not None and (np.mean(below, axis=0) - rf.origin) @ z > 0:
        z, y = -z, -y
    if anterior is not None and (np.mean(anterior, axis=0) - rf.origin) @ y < 0:
        x, y = -x, -y
    return np.stack([x, y, z], 1)


def minimal_surface_area(ring: np.ndarray, n_rings: int = 24, iterations: int = 400) -> float:
    """Area of a soap film spanning a closed curve (a disc relaxed by area-minimising flow).

    A polar disc mesh with the curve as its boundary is relaxed with cotangent-free
    umbrella steps (the harmonic map, which is the minimal surface for a nearly planar
    ring such as an annulus); exact for a planar ring.
    """
    from .superquadric import grid_faces

    m = len(ring)
    centre = ring.mean(axis=0)
    s = np.linspace(0.0, 1.0, n_rings + 1)[1:]
    disc = centre + s[:, None, None] * (ring[None] - centre)  # rings x m x 3, last = boundary
    pts = np.vstack([centre[None], disc.reshape(-1, 3)])
    for _ in range(iterations):
        grid = pts[1:].reshape(n_rings, m, 3)
        inner = np.vstack([pts[:1].repeat(m, 0)[None], grid[:-1]])
        outer = grid[1:]
        cur = grid[:-1]
        left, right = np.roll(cur, 1, axis=1), np.roll(cur, -1, axis=1)
        new = 0.25 * (inner[:-1] + outer + left + right) if n_rings > 1 else cur
        pts[1:1 + (n_rings - 1) * m] = new.reshape(-1, 3)
        pts[0] = grid[0].mean(axis=0)
    faces = grid_faces(n_rings, m, periodic_columns=True) + 1
    fan = np.stack([np.zeros(m, np.int64), 1 + (np.arange(m) + 1) % m, 1 + np.arange(m)], 1)
    tris = np.vstack([faces, fan])
    p = pts[tris]
    return float(0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum())


def ring_measurements(ring: np.ndarray, frame: np.ndarray | None = None, n: int = 720) -> dict:
    """Annulus metrics from an ordered closed curve (mm, mm*mm, % for AHCWR).

    Parameters
    ----------
    ring : (K, 3) ordered closed polyline
    frame : (3, 3), optional
        Valve frame (columns x commissural, y antero-posterior, z valve axis).

    Returns
    -------
    dict
        circumference, 2-D area on the best-fit plane, 3-D minimal-surface area, A-P
        and AL-PM (commissural) distances between the `annulus_landmarks`, annulus
        (saddle) height along the plane normal, and AHCWR = height / AL-PM distance.
    """
    ring = np.asarray(ring, float)
    if ring.ndim != 2 or ring.shape[1] != 3 or len(ring) < 4:
        raise InputError(f"an annulus ring must be an ordered (K >= 4, 3) curve, got shape {ring.shape}.")
    if not np.isfinite(ring).all():
        raise InputError("the annulus ring has NaN or infinite points.")
    even = resample_closed(ring, n)
    rf = ring_frame(even, frame)
    # Height and area are taken about the ring's own best-fit plane.
    c, normal = best_fit_plane(even)
    heights = (even - c) @ normal
    loc = rf.local(even)
    u = np.cross(normal, rf.x)
    planar = np.stack([(even - c) @ np.cross(u, normal), (even - c) @ u], 1)
    area_2d = 0.5 * abs(np.sum(planar[:, 0] * np.roll(planar[:, 1], -1) - np.roll(planar[:, 0], -1) * planar[:, 1]))
    marks = _landmarks_of(even, loc[:, :2])
    # distances between the landmarks (SlicerHeart's definition); the plain extent along the
    # axis when the ring does not cross it twice
    ap = float(np.linalg.norm(marks["A"] - marks["P"])) if {"A", "P"} <= marks.keys() else float(np.ptp(loc[:, 1]))
    cw = float(np.linalg.norm(marks["AL"] - marks["PM"])) if {"AL", "PM"} <= marks.keys() else float(np.ptp(loc[:, 0]))
    height = float(np.ptp(heights))
    return {
        "Annulus circumference (3D)": polyline_length(ring),
        "Annulus area (2D)": float(area_2d),
        "Annulus area (3D)": minimal_surface_area(resample_closed(ring, 180)),
        "A-P distance": ap,
        "AL-PM distance": cw,
        "Annulus height": height,
        "AHCWR": 100.0 * height / cw if cw > 0 else float("nan"),
    }


def partition_measurements(part) -> dict:
    """Measurements available from a partition: the annulus ring, the free edge, leaflet areas.

    Leaflet areas are those of the atrial side, split into anterior (+y of the valve frame)
    and posterior halves by the frame's y sign at each triangle's centroid. One leaflet
    alone (kind "leaflet") is all anterior or all posterior: only its whole area is given
    (`ValveModel.measurements` names the halves after the leaflets).
    """
    closed = part.closed_rims and len(part.annulus) > 8
    out = {}
    if closed:
        out.update(ring_measurements(part.annulus, frame=part.frame.rotation if part.frame else None))
    out["Free edge length"] = polyline_length(part.free_edge, closed=closed)
    atrial = part.atrial[0]
    areas = atrial.face_areas()
    out[LEAFLET_AREA.format("all")] = float(areas.sum())
    if part.frame is not None and part.kind != "leaflet":
        y = part.frame.to_local(atrial.face_centroids())[:, 1]
        out[LEAFLET_AREA.format("anterior")] = float(areas[y > 0].sum())
        out[LEAFLET_AREA.format("posterior")] = float(areas[y <= 0].sum())
    return out
