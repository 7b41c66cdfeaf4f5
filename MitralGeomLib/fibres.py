"""Direction attributes on the leaflets: fibre fields, their splay, and fibre input from files.

**A fibre is a line, not an arrow.** At a point of the medial surface a fibre direction d
(a unit tangent vector, d and -d the same fibre) makes an angle a with the leaflet's local
frame (e1, e2). The field is modelled as its doubled angle, the pair of scalar fields

    C = cos 2a,  S = sin 2a,

which is the same for d and -d, smooth where the fibres are, and linear in the samples, so
both are ordinary attributes fitted by the machinery of the scalar ones (a `SpectralField`
over (eta, omega) on the superquadric route, a `chart.ChartField` over a leaflet's own chart)
and cut to any level of detail by the same rule. The direction is recovered as the half
angle, a = atan2(S, C) / 2. The attribute ``<name>`` is stored as the scalar attributes
``<name>_cos2a``, ``<name>_sin2a`` (and ``<name>_orientation_index``) of each leaflet.

**Local frame.** e1 is the medial surface's tangent along the domain's commissure-to-commissure
parameter (omega over the superquadric: circumferential; t over a chart), e2 = n x e1 in the
tangent plane (n the medial unit normal), so a = 0 is circumferential and a = +-90 deg radial
(annulus to free edge). The frame is taken from the medial surface at the level of detail
asked for, so a lowered level tilts the directions with the surface.

**Orientation index and splay.** The orientation index R in [0, 1] is the mean resultant
length of the doubled fibre angle about the field's own direction, R = E[cos 2(a - a_mean)]:
1 for fibres all aligned, 0 for no preferred direction. It is fitted as a scalar field too:
from a per-point splay given with the input (its circular standard deviation of the fibre
angle, deg: R = exp(-2 sigma^2)), else from the input's own dispersion about the fitted
field (right when the input holds individual fibre directions; a map of already averaged
preferred directions gives R ~ 1). The splay reported is that standard deviation,
sigma = sqrt(-ln R / 2) (deg), so both readings agree for wrapped-normal fibre angles.

**Input** (`read_fibres`): a triangle mesh with a vector point-data array (a fibre map of the
leaflet from light scattering or histology), or a CSV of points and directions. Each point is
matched to the valve by its closest point on the model's medial surface; the distances are
reported (`FibreMatch`), points beyond ``max_distance_mm`` are left out, and too many of them
(a field of another valve, or in other coordinates) stop the fit with an `InputError`.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .errors import InputError, MitralGeomError
from .markups import read_text
from .mesh import Mesh

COMPONENTS = ("cos2a", "sin2a")
ORIENTATION_INDEX = "orientation_index"
SPLAY = "splay_deg"
#: column names of a fibre CSV (first row), in this order; "splay_deg" is optional
CSV_COLUMNS = ("x", "y", "z", "dx", "dy", "dz")


# ================================================================== input
@dataclass
class FibreInput:
    """Fibre directions at points (input coordinates, mm, LPS).

    points : (N, 3); directions : (N, 3) unit vectors (sign free); splay_deg : (N,) or None,
    circular standard deviation of the fibre angle (deg); weights : (N,) quadrature weights
    (mm^2, a mesh's vertex areas; ones for a point list); source : where it came from.
    """

    points: np.ndarray
    directions: np.ndarray
    splay_deg: np.ndarray | None = None
    weights: np.ndarray | None = None
    source: str = "arrays"

    def __post_init__(self):
        self.points = np.asarray(self.points, float).reshape(-1, 3)
        d = np.asarray(self.directions, float)
        n = len(self.points)
        if d.ndim != 2 or d.shape != (n, 3):
            raise InputError(f"{self.source}: fibre directions must be one 3-vector per point, got shape {d.shape} "
                             f"for {n} points.")
        if n < 16:
            raise InputError(f"{self.source}: only {n} fibre point(s); give a fibre field over the leaflet.")
        bad = ~np.isfinite(self.points).all(axis=1)
        if bad.any():
            raise InputError(f"{self.source}: {int(bad.sum())} fibre point(s) have NaN or infinite coordinates "
                             f"(the first at row {int(np.flatnonzero(bad)[0])}); drop them from the input.")
        bad = ~np.isfinite(d).all(axis=1)
        if bad.any():
            raise InputError(f"{self.source}: {int(bad.sum())} fibre direction(s) are NaN or infinite (the first at "
                             f"row {int(np.flatnonzero(bad)[0])}); drop those points from the input.")
        length = np.linalg.norm(d, axis=1)
        scale = max(float(np.median(length)), 1e-300)
        zero = length <= 1e-6 * scale
        if zero.any():
            raise InputError(f"{self.source}: {int(zero.sum())} fibre direction(s) have zero length (the first at row "
                             f"{int(np.flatnonzero(zero)[0])}): a fibre needs a direction; drop those points or give "
                             "their direction.")
        self.directions = d / length[:, None]
        if self.splay_deg is not None:
            sp = np.asarray(self.splay_deg, float).ravel()
            if len(sp) != n:
                raise InputError(f"{self.source}: the splay has {len(sp)} values for {n} points.")
            if not np.isfinite(sp).all() or (sp < 0).any():
                raise InputError(f"{self.source}: the splay must be finite and >= 0 deg at every point; "
                                 f"{int((~np.isfinite(sp) | (sp < 0)).sum())} value(s) are not.")
            self.splay_deg = sp
        w = np.ones(n) if self.weights is None else np.asarray(self.weights, float).ravel()
        if len(w) != n or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
            raise InputError(f"{self.source}: weights must be {n} finite values >= 0, not all zero.")
        self.weights = w


def fibres_from_mesh(mesh: Mesh, array: str | None = None, splay_array: str | None = None,
                     source: str = "the fibre mesh") -> FibreInput:
    """Fibre input from a mesh's vector point-data array (the only 3-vector array when
    ``array`` is None) and optionally a scalar splay array (deg)."""
    vectors = [k for k, v in mesh.point_data.items() if np.ndim(v) == 2 and np.shape(v)[1] == 3]
    if array is None:
        if len(vectors) != 1:
            raise InputError(f"{source} has {len(vectors)} 3-vector point-data arrays ({sorted(vectors)}); "
                             "name the fibre direction array.")
        array = vectors[0]
    if array not in mesh.point_data:
        raise InputError(f"{source} has no point-data array {array!r}; its arrays: {sorted(mesh.point_data)}.")
    if array not in vectors:
        raise InputError(f"point-data array {array!r} of {source} has shape {np.shape(mesh.point_data[array])}, "
                         "not one 3-vector per point.")
    splay = None
    if splay_array is not None:
        if splay_array not in mesh.point_data:
            raise InputError(f"{source} has no splay array {splay_array!r}; its arrays: {sorted(mesh.point_data)}.")
        splay = mesh.point_data[splay_array]
    w = mesh.vertex_areas() if mesh.n_faces else None
    return FibreInput(mesh.points, mesh.point_data[array], splay, w, source)


def _read_csv(path: Path) -> FibreInput:
    rows = [r for r in csv.reader(read_text(path).splitlines()) if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise InputError(f"{str(path)!r} is empty; a fibre CSV holds x,y,z,dx,dy,dz[,splay_deg] per row.")
    head = [c.strip().lower() for c in rows[0]]
    try:
        [float(c) for c in rows[0]]
        header = None
    except ValueError:
        header = head
        rows = rows[1:]
    if header is not None:
        missing = [c for c in CSV_COLUMNS if c not in header]
        if missing:
            raise InputError(f"{str(path)!r}: the header lacks column(s) {missing}; a fibre CSV has the columns "
                             f"{', '.join(CSV_COLUMNS)} (and optionally {SPLAY}).")
        cols = [header.index(c) for c in CSV_COLUMNS] + ([header.index(SPLAY)] if SPLAY in header else [])
    else:
        width = len(rows[0]) if rows else 0
        if width not in (6, 7):
            raise InputError(f"{str(path)!r}: rows have {width} columns; a fibre CSV has x,y,z,dx,dy,dz and "
                             "optionally splay_deg.")
        cols = list(range(width))
    try:
        data = np.array([[float(r[c]) if r[c].strip() else np.nan for c in cols] for r in rows], float)
    except (ValueError, IndexError) as exc:
        raise InputError(f"{str(path)!r}: a row is not {len(cols)} numbers ({exc}).") from exc
    if len(data) == 0:
        raise InputError(f"{str(path)!r} holds a header but no fibre rows.")
    return FibreInput(data[:, :3], data[:, 3:6], data[:, 6] if data.shape[1] > 6 else None, None, str(path))


def read_fibres(path, array: str | None = None, splay_array: str | None = None) -> FibreInput:
    """Read a fibre field: a CSV (columns x,y,z,dx,dy,dz[,splay_deg], mm, LPS, a header row
    optional) or a mesh file (.vtp .vtk .stl .ply .obj) with a vector point-data array
    ``array`` (the only one when None) and optionally a splay array (deg)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"fibre file {str(path)!r} does not exist; check the path.")
    if path.suffix.lower() in (".csv", ".txt"):
        if array is not None or splay_array is not None:
            raise InputError("a fibre CSV has fixed columns; array names go with a mesh file.")
        return _read_csv(path)
    from .mesh import read_mesh

    return fibres_from_mesh(read_mesh(path), array, splay_array, source=str(path))


def write_fibres_csv(fibres: FibreInput, path) -> Path:
    """Write a fibre field as the CSV `read_fibres` reads (atomically)."""
    from .export import atomic_write_text

    cols = list(CSV_COLUMNS) + ([SPLAY] if fibres.splay_deg is not None else [])
    data = np.hstack([fibres.points, fibres.directions] +
                     ([fibres.splay_deg[:, None]] if fibres.splay_deg is not None else []))
    lines = [",".join(cols)] + [",".join(f"{v:.9g}" for v in row) for row in data]
    return atomic_write_text(Path(path), "\n".join(lines) + "\n")


# ================================================================== frames
def frames_from(rm, s, t, h):
    """e1 (along t), e2 = n x e1, n from a point function rm(s, t) -> (N, 3), by central
    differences of step ``h``."""
    return frames_of(rm(s + h, t) - rm(s - h, t), rm(s, t + h) - rm(s, t - h))


def frames_of(ds, dt):
    """e1 (along t), e2 = n x e1, n = ds x dt (unit) from a surface's two tangents (N, 3)."""
    n = np.cross(ds, dt)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    e1 = dt - np.einsum("ij,ij->i", dt, n)[:, None] * n
    e1 /= np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-300)
    return e1, np.cross(n, e1), n


def leaflet_frames(model, leaf, coords, level=None):
    """Local frames (e1, e2, n), each (N, 3), at domain coordinates of one leaflet.

    coords : (eta, omega) over the superquadric, (s, t) over a chart (arrays of N). n is
    the medial normal of the domain's orientation (d/ds x d/dt over a chart, which may
    point to the ventricle: the frame only has to be the same for fitting and rebuilding).
    """
    from .leaflets import ChartLeaflet

    a, b = (np.asarray(c, float).ravel() for c in coords)
    if isinstance(leaf, ChartLeaflet):
        return frames_of(*leaf.tangents(a, b, level))
    sq = model.superquadric
    from .reconstruct import medial_points

    fm = 0.5 * (leaf.atrial.at_level(level) + leaf.ventricular.at_level(level))
    return frames_from(lambda e, w: medial_points(sq, fm, e, w), a, b, 1e-5)


def doubled_angle(directions, e1, e2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cos 2a, sin 2a, in-plane fraction) of directions against frames; exactly the same
    for d and -d (squares and products of the components, no angle is taken)."""
    x = np.einsum("ij,ij->i", directions, e1)
    y = np.einsum("ij,ij->i", directions, e2)
    r2 = x * x + y * y
    safe = np.maximum(r2, 1e-300)
    return (x * x - y * y) / safe, 2 * x * y / safe, np.sqrt(r2)


def directions_from(cos2a, sin2a, e1, e2) -> np.ndarray:
    """Unit tangent directions (N, 3) of the half angle of (cos 2a, sin 2a)."""
    a = 0.5 * np.arctan2(sin2a, cos2a)
    return np.cos(a)[:, None] * e1 + np.sin(a)[:, None] * e2


def splay_from_index(index) -> np.ndarray:
    """Splay (deg): the circular standard deviation sqrt(-ln R / 2) of the fibre angle."""
    r = np.clip(np.asarray(index, float), 1e-12, 1.0)
    return np.degrees(np.sqrt(-0.5 * np.log(r)))


def index_from_splay(splay_deg) -> np.ndarray:
    """Orientation index R = exp(-2 sigma^2) of a splay sigma (deg)."""
    return np.exp(-2.0 * np.radians(np.asarray(splay_deg, float)) ** 2)


def direction_names(attributes) -> list[str]:
    """Names of the direction attributes among a leaflet's scalar attributes."""
    return sorted(k[: -len(COMPONENTS[0]) - 1] for k in attributes
                  if k.endswith("_" + COMPONENTS[0]) and k[: -len(COMPONENTS[0])] + COMPONENTS[1] in attributes)


def add_direction_point_data(model, leaf, surfaces: dict, level=None) -> dict:
    """Put each direction attribute of a leaflet on its medial mesh: ``<name>`` (N, 3) unit
    tangent vectors, and ``<name>_splay_deg`` where the orientation index is modelled (the
    mesh already holds the ``<name>_cos2a`` / ``_sin2a`` / ``_orientation_index`` values)."""
    names = direction_names(leaf.attributes)
    if not names:
        return surfaces
    med = surfaces["medial"]
    coords = _mesh_coords(med)
    e1, e2, _ = leaflet_frames(model, leaf, coords, level)
    for name in names:
        pd = med.point_data
        pd[name] = directions_from(pd[f"{name}_{COMPONENTS[0]}"], pd[f"{name}_{COMPONENTS[1]}"], e1, e2)
        if f"{name}_{ORIENTATION_INDEX}" in pd:
            pd[f"{name}_{SPLAY}"] = splay_from_index(pd[f"{name}_{ORIENTATION_INDEX}"])
    return surfaces


def _mesh_coords(mesh: Mesh):
    pd = mesh.point_data
    if "s" in pd and "t" in pd:
        return pd["s"], pd["t"]
    if "eta" in pd and "omega" in pd:
        return pd["eta"], pd["omega"]
    raise InputError("the medial mesh has neither (s, t) nor (eta, omega) point data; use a model's medial surface.")


# ================================================================== fitting
@dataclass
class FibreMatch:
    """How a fibre input was matched to the valve (distances in mm).

    n_points : input points; n_used : those fitted; n_far : left out, farther than
    max_distance_mm from the medial surface; distance_* : closest-point distances of all
    input points to the medial surface; out_of_plane_median_deg : median angle of the input
    directions out of the medial tangent plane; per_leaflet : points used per leaflet;
    coverage : per leaflet, the area fraction of its medial surface near a fibre point.
    """

    n_points: int
    n_used: int
    n_far: int
    max_distance_mm: float
    distance_mean_mm: float
    distance_median_mm: float
    distance_p95_mm: float
    distance_max_mm: float
    out_of_plane_median_deg: float
    per_leaflet: dict = field(default_factory=dict)
    coverage: dict = field(default_factory=dict)
    source: str = ""

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _match(model, fibres: FibreInput, meds: list):
    """Closest point of every input point on the leaflets' medial meshes ``meds`` (full
    detail, in the model's leaflet order): leaflet names, leaflet index, domain coordinates,
    distance (mm)."""
    from .closest import SurfaceLocator
    from .mesh import join_meshes

    names = list(model.leaflets)
    joined = join_meshes([Mesh(m.points, m.faces) for m in meds])
    offsets = np.cumsum([0] + [m.n_faces for m in meds])
    q = SurfaceLocator(joined).query(fibres.points)
    which = np.searchsorted(offsets, q.face, side="right") - 1
    coords = np.empty((len(fibres.points), 2))
    for i, m in enumerate(meds):
        sel = which == i
        if not sel.any():
            continue
        corners = m.faces[q.face[sel] - offsets[i]]
        bary = q.barycentric[sel]
        a, b = _mesh_coords(m)
        coords[sel, 0] = np.einsum("ij,ij->i", bary, np.asarray(a)[corners])
        if "omega" in m.point_data:  # periodic: average on the circle, not across the seam
            z = np.einsum("ij,ij->i", bary, np.exp(1j * np.asarray(b)[corners]))
            coords[sel, 1] = np.angle(z)
        else:
            coords[sel, 1] = np.einsum("ij,ij->i", bary, np.asarray(b)[corners])
    return names, which, coords, q.distance, q.points


def _coverage(medial: Mesh, feet: np.ndarray, radius_mm: float) -> float:
    """Area fraction of a medial mesh within ``radius_mm`` of a fibre point's foot on it."""
    if len(feet) == 0:
        return 0.0
    near = cKDTree(feet).query(medial.points, distance_upper_bound=radius_mm)[0] <= radius_mm
    areas = medial.vertex_areas()
    return float(areas[near].sum() / max(areas.sum(), 1e-300))


def _fitter(model, leaf, coords, weights, orders=None):
    """fit(values) -> field over the leaflet's domain, one operator for all fields."""
    from .chart import ChartFitter
    from .leaflets import ChartLeaflet, chart_gaps, settled_spectral_settings
    from .spectral import SpectralFitter

    s = model.settings
    chart = isinstance(leaf, ChartLeaflet)
    if orders is None:
        orders = (leaf.medial["x"].cosine.K, leaf.medial["x"].cosine.L) if chart else s.orders()
    # the tolerance of a chart leaflet's own fields, whole valves too: the same directions
    # (within 0.01 deg median on the phantom) at half the cost
    spec = settled_spectral_settings(s, *orders)
    if chart:
        return ChartFitter(coords[:, 0], coords[:, 1], weights, *orders, spec, chart_gaps).fit
    fitter = SpectralFitter(coords[:, 0], coords[:, 1], weights, spec)
    return lambda values: fitter.fit(values)[0]


def _evaluate(f, coords, level=None):
    return f.at_level(level).evaluate(coords[:, 0], coords[:, 1])


def add_fibre_field(model, fibres: FibreInput, name: str = "fibre", max_distance_mm: float | None = None,
                    max_far_fraction: float = 0.05, estimate_splay: bool = True, orders=None,
                    min_coverage: float = 0.8) -> FibreMatch:
    """Model a fibre field on a valve model's leaflets (stored as their attributes).

    Parameters
    ----------
    model : ValveModel
    fibres : FibreInput (`read_fibres`, `fibres_from_mesh`)
    name : attribute name; the medial surfaces then carry ``name`` (unit vectors) and
        ``name_splay_deg`` (see the module docstring)
    max_distance_mm : input points farther than this from the medial surface are left out;
        None: 1 mm plus the model's 95th percentile thickness (points on the leaflet's sides
        lie half a thickness from it)
    max_far_fraction : more points than this fraction left out is an error (a field of
        another valve, or in other coordinates)
    estimate_splay : without a splay in the input, estimate the orientation index from the
        input's dispersion about the fitted field (False: no orientation index)
    orders : (K, L) of the direction fields; None: those of the leaflet's own fields
    min_coverage : each leaflet's medial surface must have at least this area fraction
        within a few point spacings (at least 1.5 mm) of a fibre point

    Returns
    -------
    FibreMatch, also kept in ``model.stage_reports["fibres/<name>"]``.

    Raises
    ------
    InputError
        Too many points far from the valve, directions not tangent to the leaflet, or a
        leaflet the fibre points do not cover.
    FitError
        Too few points on a leaflet for its field's orders.
    """
    if not name or "/" in name:
        raise InputError(f"the fibre attribute needs a name without '/', got {name!r}.")
    meds = [model.leaflet_surfaces(leaf, None)["medial"] for leaf in model.leaflets.values()]
    names, which, coords, dist, feet = _match(model, fibres, meds)
    n = len(dist)
    if max_distance_mm is None:
        thick = np.concatenate([m.point_data["thickness"] for m in meds])
        max_distance_mm = 1.0 + float(np.percentile(np.abs(thick), 95))
    far = dist > max_distance_mm
    if far.mean() > max_far_fraction:
        raise InputError(f"{fibres.source}: {int(far.sum())} of {n} fibre points ({far.mean():.0%}) lie more than "
                         f"{max_distance_mm:.2f} mm from the valve's medial surface (median distance "
                         f"{np.median(dist):.2f} mm, bound {max_far_fraction:.0%} of the points): is the fibre field "
                         "of this valve, in the same coordinates (mm, LPS)? Register it to the valve first.")
    frames = np.zeros((n, 3, 3))
    for i, lname in enumerate(names):
        sel = which == i
        if sel.any():
            frames[sel] = np.stack(leaflet_frames(model, model.leaflets[lname], coords[sel].T), 1)
    c2, s2, in_plane = doubled_angle(fibres.directions, frames[:, 0], frames[:, 1])
    out_deg = np.degrees(np.arccos(np.clip(in_plane, 0, 1)))
    near = ~far
    if np.median(out_deg[near]) > 45.0:
        raise InputError(f"{fibres.source}: the fibre directions lie {np.median(out_deg[near]):.0f} deg (median) out "
                         "of the leaflet's tangent plane; a fibre direction runs along the leaflet. Is the field of "
                         "this valve, with the directions (not e.g. normals) in its vector array?")
    use = near & (in_plane > 1e-3)
    per = {lname: int((use & (which == i)).sum()) for i, lname in enumerate(names)}
    # spacing of the fibre points on the valve: a leaflet is covered where one lies within a few
    spacing = float(np.median(cKDTree(feet[use]).query(feet[use], k=2)[0][:, 1])) if use.sum() > 1 else 0.0
    radius = max(1.5, 3.0 * spacing)
    coverage = {lname: _coverage(meds[i], feet[use & (which == i)], radius) for i, lname in enumerate(names)}
    bare = [lname for lname, c in coverage.items() if c < min_coverage]
    if bare:
        # the FE exports and the population average take a field every leaflet has
        raise InputError(f"{fibres.source}: the fibre points cover only "
                         f"{', '.join(f'{coverage[b]:.0%} of leaflet {b!r}' for b in bare)} (within {radius:.1f} mm; "
                         f"bound {min_coverage:.0%}); give a fibre field covering every leaflet of the model.")
    new_fields = {}
    for i, lname in enumerate(names):
        leaf = model.leaflets[lname]
        sel = use & (which == i)
        # a direction far out of the tangent plane says little about its in-plane angle
        try:
            fit = _fitter(model, leaf, coords[sel], fibres.weights[sel] * in_plane[sel] ** 2, orders)
        except MitralGeomError as exc:
            raise type(exc)(f"fibre field on leaflet {lname!r} ({per[lname]} points): {exc}") from exc
        fc, fs = fit(c2[sel]), fit(s2[sel])
        new = {f"{name}_{COMPONENTS[0]}": fc, f"{name}_{COMPONENTS[1]}": fs}
        if fibres.splay_deg is not None:
            new[f"{name}_{ORIENTATION_INDEX}"] = fit(index_from_splay(fibres.splay_deg[sel]))
        elif estimate_splay:
            # dispersion about the field itself: E[cos 2(a - a_mean)] = R
            mc, ms = _evaluate(fc, coords[sel]), _evaluate(fs, coords[sel])
            norm = np.maximum(np.hypot(mc, ms), 1e-12)
            new[f"{name}_{ORIENTATION_INDEX}"] = fit((c2[sel] * mc + s2[sel] * ms) / norm)
        new_fields[lname] = new
    for lname, new in new_fields.items():  # only once every leaflet's fit has succeeded
        attrs = model.leaflets[lname].attributes
        for part in (*COMPONENTS, ORIENTATION_INDEX):
            attrs.pop(f"{name}_{part}", None)
        attrs.update(new)
    report = FibreMatch(n, int(use.sum()), int(far.sum()), float(max_distance_mm), float(dist.mean()),
                        float(np.median(dist)), float(np.percentile(dist, 95)), float(dist.max()),
                        float(np.median(out_deg[near])), per, coverage, fibres.source)
    model.stage_reports[f"fibres/{name}"] = report.as_dict()
    return report


def add_point_data_attributes(model, meshes: dict, names) -> dict:
    """Scalar point-data arrays of leaflets given apart, modelled over each leaflet's chart.

    Every vertex of a leaflet's input mesh (both sides) is placed on that leaflet's medial
    surface by its closest point (only its own leaflet: where leaflets touch, a point is as
    near the other one), and each array (vector arrays component-wise, as "<name>_<i>") is
    fitted over the chart with the vertex areas as weights, at the orders of the leaflet's
    own fields. Returns, per leaflet, the distances (mm) of its vertices to its medial
    surface (mean, p95), also in ``model.stage_reports["attributes/<leaflet>"]``.

    Raises
    ------
    InputError
        An array missing from a leaflet's mesh, or not one value (or vector) per vertex.
    """
    from .closest import SurfaceLocator

    out = {}
    for lname, leaf in model.leaflets.items():
        mesh = meshes[lname]
        medial = model.leaflet_surfaces(leaf, None)["medial"]
        q = SurfaceLocator(medial).query(mesh.points)
        corners = medial.faces[q.face]
        s, t = (np.einsum("ij,ij->i", q.barycentric, np.asarray(a)[corners]) for a in _mesh_coords(medial))
        fit = _fitter(model, leaf, np.stack([s, t], 1), mesh.vertex_areas())
        for name in names:
            values = np.asarray(mesh.point_data[name], float) if name in mesh.point_data else None
            if values is None or len(values) != mesh.n_points or values.ndim > 2:
                raise InputError(f"leaflet {lname!r} has no point-data array {name!r} of one value or vector per "
                                 f"vertex; it has {sorted(mesh.point_data)}.")
            comps = [values] if values.ndim == 1 else [values[:, j] for j in range(values.shape[1])]
            for j, comp in enumerate(comps):
                if not np.isfinite(comp).all():
                    raise InputError(f"point-data array {name!r} of leaflet {lname!r} has NaN or infinite values.")
                leaf.attributes[name if len(comps) == 1 else f"{name}_{j}"] = fit(comp)
        out[lname] = {"distance_mean_mm": float(q.distance.mean()),
                      "distance_p95_mm": float(np.percentile(q.distance, 95))}
        model.stage_reports[f"attributes/{lname}"] = out[lname]
    return out


def element_directions(medial: Mesh, name: str = "fibre") -> np.ndarray:
    """One unit direction per triangle of a medial mesh, in the triangle's plane: the mean
    of its corners' doubled angles against the triangle's own frame, halved (so a corner's
    sign does not matter), (M, 3)."""
    if name not in medial.point_data:
        raise InputError(f"the medial mesh has no direction {name!r}; add a fibre field to the model "
                         "(add_fibre_field) before exporting it.")
    d = np.asarray(medial.point_data[name], float)
    p, f = medial.points, medial.faces
    n = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    e1 = p[f[:, 1]] - p[f[:, 0]]
    e1 /= np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-300)
    e2 = np.cross(n, e1)
    c = np.zeros(len(f))
    s = np.zeros(len(f))
    for k in range(3):
        ck, sk, _ = doubled_angle(d[f[:, k]], e1, e2)
        c += ck
        s += sk
    return directions_from(c, s, e1, e2)
