"""A family of synthetic closed (systolic) and partly open valves, leaflet by leaflet, with
exact ground truth.

Valve frame (mm): z is the valve axis with the atrium at +z, y points to the anterior
leaflet, x runs commissure to commissure; the origin is the centre of the annulus ring

    ring(phi) = (Rx cos phi,  Ry sin phi (1 - a (1 + sin phi) / 2),  -h/2 cos 2 phi),

a saddle (high at the anterior and posterior points phi = +-pi/2, low at the commissures)
whose anterior half is flattened by the D-shape asymmetry ``a``.

Each leaflet has a chart (s, t) in [0, 1]^2: s = 0 on its annulus arc, s = 1 on its free
edge, t = 0 / 1 at its two commissural ends, t increasing anticlockwise seen from the
atrium. Its mid-sheet M(s, t) leaves the annulus arc inwards and downwards (billowing by
``billow_mm``), folds over a rounded crest and runs down through the coaptation band
(s >= s_b(t)) to the free edge. The band hangs from a vertical "contact curve" B: the
coaptation line (two leaflets) or the arms of a Y from the valve centre to the commissures
(three leaflets, the arms rounded into each leaflet's sector near the centre). In the band

    M = B + (T/2 + opening) n + z e_z,

n the horizontal unit normal of B into the leaflet's own side, so with ``closure`` = 1
(no opening) the leaflet's atrial side lies on B, where its neighbour's atrial side lies
too: neighbours touch over the band and nowhere cross it. Every point of a leaflet's
mid-sheet is at least T/2 (plus the opening) from the surface separating it from its
neighbours, which is what keeps the solids apart near the commissures.

The leaflet solid is bounded by its atrial side M + (T/2) N and ventricular side
M - (T/2) N, N the unit normal of the mid-sheet pointing to the atrium over the body
(N = M_t x M_s / |M_t x M_s|), joined along the whole rim (annulus arc, free edge, both
commissural edges) by a half-circle cap of radius T/2: one closed, outward-oriented,
genus-0 triangle surface per leaflet. Truth vertex regions: 0 atrial, 1 ventricular, 2 cap.

Leaflet names: ("anterior", "posterior") for two leaflets, the anterior one over
phi in (c0, c1) (default (0, pi)); ("anterior", "septal", "posterior") for three, over the
sectors (c0, c1), (c1, c2), (c2, c0 + 2 pi) (default commissures pi/6, 5 pi/6, 3 pi/2: the
septal leaflet on the -x side, the posterior one on the +x side).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .errors import InputError
from .mesh import Mesh
from .phantom import rigid_motion, voxelize
from .superquadric import grid_faces

ATRIAL, VENTRICULAR, CAP = 0, 1, 2

_Z = np.array([0.0, 0.0, 1.0])
_FD = 1e-6  # finite-difference step in chart units for the mid-sheet normal


@dataclass(frozen=True)
class ClosedValveShape:
    """Shape of a closed-valve phantom; defaults are an adult human valve (mm).

    Attributes
    ----------
    n_leaflets : int
        2 (anterior, posterior) or 3 (anterior, septal, posterior).
    commissural_diameter_mm, ap_diameter_mm : float
        Extent of the annulus ring along x (AL-PM) and along y (A-P).
    saddle_height_mm : float
        Height of the saddle (anterior / posterior points above the commissures).
    asymmetry : float
        D-shape in [0, 0.5): the anterior half's extent is (1 - asymmetry) of the posterior's
        and its curve flatter.
    commissure_angles : tuple of float, optional
        Ring angles (rad, anticlockwise from +x) of the commissures, one per leaflet,
        increasing; None: (0, pi) or (pi/6, 5 pi/6, 3 pi/2).
    coaptation_height_mm : float
        Height of the coaptation band at the valve centre (mid coaptation line, or the Y's
        centre).
    commissure_coaptation_mm : float
        Band height at the commissures (the band tapers to it as (1 + cos(pi rho)) / 2, rho
        the normalised distance from the centre along the contact curve; so does the depth
        of its top).
    coaptation_depth_mm : float
        Depth of the band's top edge below the annulus mean plane (z = 0) at the centre.
    commissure_drop_mm : float
        Depth of the band's top below the ring at the commissures.
    commissure_inset_mm : float
        Horizontal distance from the ring to the end of the coaptation line at a commissure;
        with the drop it sets the length of the leaflets' commissural edges.
    coaptation_offset_mm : float
        Shift of the coaptation line's middle (two leaflets) or of the Y's centre (three)
        towards the posterior side (-y), which makes the anterior leaflet the longer one.
    billow_mm : float
        Atrial bulge of the leaflet bodies (27/4 w^2 (1 - w) profile across the body).
    closure : float
        1: neighbours touch over the band. Below 1 each leaflet's band is pulled back from
        the contact curve by (1 - closure) (open_gap_mm + open_edge_mm v^2), v = 0 at the
        band's top and 1 at the free edge, and its annulus arc shortened by open_gap_mm at
        each commissure: a gap of at least 2 (1 - closure) open_gap_mm between leaflets.
    open_gap_mm, open_edge_mm : float
        Retreat of a leaflet at the top of its band and the extra retreat at its free edge
        when closure = 0.
    central_gap_mm : float
        A central coaptation gap (two leaflets; as in functional regurgitation): the bands
        stand this much further apart over the middle half of each leaflet's chart t,
        parallel (the same gap top to bottom); none over the commissural fifths, and the
        gap opens smoothly between.
    commissural_gap_mm, commissural_gap_length_mm : float
        A gap at one commissure (two leaflets; as where a commissure fails to close): the
        bands stand ``commissural_gap_mm`` further apart, parallel, over the last
        ``commissural_gap_length_mm`` of the coaptation line (measured along its chord)
        before the first commissure (``commissure_angles[0]``; the anterior leaflet's t = 0
        end), the gap opening smoothly over the two millimetres before that; both 0 (none)
        or both positive, the gap and its opening along at most half the line.
    thickness_mm, thickness_edge_mm, thickness_belly_mm : float
        Thickness T(s, t) = thickness_mm + thickness_edge_mm s + thickness_belly_mm sin(pi t),
        measured along the mid-sheet normal; thickness_edge_mm >= 0 (thicker at the free
        edge).
    names : tuple of str, optional
        Leaflet names, in order; None: the defaults above.
    """

    n_leaflets: int = 2
    commissural_diameter_mm: float = 32.0
    ap_diameter_mm: float = 26.0
    saddle_height_mm: float = 4.0
    asymmetry: float = 0.15
    commissure_angles: tuple | None = None
    coaptation_height_mm: float = 5.0
    commissure_coaptation_mm: float = 0.5
    coaptation_depth_mm: float = 6.0
    commissure_drop_mm: float = 3.0
    commissure_inset_mm: float = 2.5
    coaptation_offset_mm: float = 3.0
    billow_mm: float = 1.0
    closure: float = 1.0
    open_gap_mm: float = 0.75
    open_edge_mm: float = 3.0
    central_gap_mm: float = 0.0
    commissural_gap_mm: float = 0.0
    commissural_gap_length_mm: float = 0.0
    thickness_mm: float = 0.7
    thickness_edge_mm: float = 0.35
    thickness_belly_mm: float = 0.15
    names: tuple | None = None

    # -- derived
    @property
    def semi_axes(self) -> tuple[float, float]:
        """(Rx, Ry) of the ring formula (Ry is the posterior half's extent)."""
        return 0.5 * self.commissural_diameter_mm, self.ap_diameter_mm / (2.0 - self.asymmetry)

    def leaflet_names(self) -> tuple:
        if self.names is not None:
            return tuple(self.names)
        return ("anterior", "posterior") if self.n_leaflets == 2 else ("anterior", "septal", "posterior")

    def commissures(self) -> np.ndarray:
        if self.commissure_angles is not None:
            return np.asarray(self.commissure_angles, float)
        if self.n_leaflets == 2:
            return np.array([0.0, np.pi])
        return np.array([np.pi / 6, 5 * np.pi / 6, 3 * np.pi / 2])

    def thickness(self, s, t):
        s, t = np.asarray(s, float), np.asarray(t, float)
        return self.thickness_mm + self.thickness_edge_mm * s + self.thickness_belly_mm * np.sin(np.pi * t)

    def ring(self, phi) -> np.ndarray:
        """Annulus ring points (..., 3) in the valve frame at angles ``phi``."""
        phi = np.asarray(phi, float)
        rx, ry = self.semi_axes
        sp = np.sin(phi)
        return np.stack([rx * np.cos(phi), ry * sp * (1.0 - 0.5 * self.asymmetry * (1.0 + sp)),
                         -0.5 * self.saddle_height_mm * np.cos(2.0 * phi)], -1)

    def validate(self) -> ClosedValveShape:
        """Raise `InputError` when the shape cannot be built as asked; returns self."""
        def need(ok, msg):
            if not ok:
                raise InputError(msg)

        need(self.n_leaflets in (2, 3), f"n_leaflets must be 2 or 3, got {self.n_leaflets!r}.")
        need(self.commissural_diameter_mm > 0 and self.ap_diameter_mm > 0,
             "commissural_diameter_mm and ap_diameter_mm must be positive, got "
             f"{self.commissural_diameter_mm} and {self.ap_diameter_mm}.")
        need(0.0 <= self.asymmetry < 0.5, f"asymmetry must lie in [0, 0.5), got {self.asymmetry}.")
        need(self.saddle_height_mm >= 0, f"saddle_height_mm must be >= 0, got {self.saddle_height_mm}.")
        need(0.0 <= self.closure <= 1.0, f"closure must lie in [0, 1] (1 closed, 0 open), got {self.closure}.")
        need(self.central_gap_mm >= 0 and (self.central_gap_mm == 0 or self.n_leaflets == 2),
             f"central_gap_mm must be >= 0, and is for two leaflets only; got {self.central_gap_mm} with "
             f"{self.n_leaflets} leaflets.")
        gap, length = self.commissural_gap_mm, self.commissural_gap_length_mm
        need(gap >= 0 and length >= 0 and (gap > 0) == (length > 0) and (gap == 0 or self.n_leaflets == 2),
             "commissural_gap_mm and commissural_gap_length_mm must both be 0 (no gap) or both positive, "
             f"and a commissural gap is for two leaflets only; got {gap}, {length} with {self.n_leaflets} "
             "leaflets.")
        need(self.thickness_mm > 0 and self.thickness_edge_mm >= 0
             and self.thickness_mm - abs(self.thickness_belly_mm) > 0.05,
             "the thickness must stay positive and grow towards the free edge: thickness_mm > 0, "
             f"thickness_edge_mm >= 0 and thickness_mm - |thickness_belly_mm| > 0.05, got "
             f"{self.thickness_mm}, {self.thickness_edge_mm}, {self.thickness_belly_mm}.")
        need(self.thickness_belly_mm >= 0, f"thickness_belly_mm must be >= 0, got {self.thickness_belly_mm}.")
        need(self.coaptation_height_mm > 0 and 0 < self.commissure_coaptation_mm <= self.coaptation_height_mm,
             "need coaptation_height_mm > 0 and 0 < commissure_coaptation_mm <= coaptation_height_mm, got "
             f"{self.coaptation_height_mm} and {self.commissure_coaptation_mm}.")
        need(self.commissure_drop_mm > 0.5 and self.commissure_inset_mm > 0.5,
             "commissure_drop_mm and commissure_inset_mm must exceed 0.5 mm (they give the commissural "
             f"edges their length), got {self.commissure_drop_mm} and {self.commissure_inset_mm}.")
        need(self.open_gap_mm >= 0 and self.open_edge_mm >= 0,
             f"open_gap_mm and open_edge_mm must be >= 0, got {self.open_gap_mm} and {self.open_edge_mm}.")
        need(self.billow_mm >= 0, f"billow_mm must be >= 0, got {self.billow_mm}.")
        c = self.commissures()
        need(c.shape == (self.n_leaflets,),
             f"commissure_angles needs one angle per leaflet ({self.n_leaflets}), got {self.commissure_angles!r}.")
        sectors = np.diff(np.r_[c, c[0] + 2 * np.pi])
        need(np.all(sectors > np.radians(40)),
             "commissure_angles must increase within one turn and leave every leaflet at least 40 deg "
             f"of the ring; got {np.round(c, 3).tolist()} rad.")
        if length > 0:
            # the coaptation line runs between the commissures, inset at each end
            ring_xy = self.ring(c)[:, :2]
            line = float(np.linalg.norm(ring_xy[1] - ring_xy[0])) - 2.0 * self.commissure_inset_mm
            need(length + 2.0 <= 0.5 * line,
                 "commissural_gap_length_mm and the 2 mm over which the gap opens must leave the leaflets "
                 f"touching over half the coaptation line ({line:.1f} mm here): at most {0.5 * line - 2.0:.1f} "
                 f"mm, got {length}.")
        names = self.leaflet_names()
        need(len(names) == self.n_leaflets and len(set(names)) == len(names),
             f"names must be {self.n_leaflets} distinct leaflet names, got {names!r}.")
        return self


# ================================================================ contact curves
@dataclass
class _ContactCurve:
    """Horizontal curve B(xi) = origin + xi e_p + f(xi) e_b a leaflet's band hangs from.

    ``e_b`` points into the leaflet's side; the leaflet's t runs with xi. ``kind`` "bow":
    f = -depth sin^2(pi xi / length) over [0, length] (the two-leaflet coaptation line,
    straight beyond its ends); "corner": f = cot(alpha) g(xi), g = |xi| beyond +-w and
    3w/8 + 3 xi^2 / (4w) - xi^4 / (8 w^3) within (two arms of the Y, rounded into the sector).
    """

    kind: str
    origin: np.ndarray
    e_p: np.ndarray
    e_b: np.ndarray
    xi0: float
    xi1: float
    depth: float = 0.0  # bow
    cot: float = 0.0  # corner
    w: float = 0.0

    def f(self, xi):
        if self.kind == "bow":
            L = self.xi1 - self.xi0
            return -self.depth * np.sin(np.pi * (xi - self.xi0) / L) ** 2, \
                -self.depth * np.pi / L * np.sin(2 * np.pi * (xi - self.xi0) / L)
        # within +-w an even quartic meeting |xi| with equal slope and curvature (zero), so the
        # curve's curvature, which enters the mid-sheet's first derivatives, is continuous
        w = self.w
        inner = np.abs(xi) < w
        g = np.where(inner, 3 * w / 8 + 3 * xi ** 2 / (4 * w) - xi ** 4 / (8 * w ** 3), np.abs(xi))
        dg = np.where(inner, 3 * xi / (2 * w) - xi ** 3 / (2 * w ** 3), np.sign(xi))
        return self.cot * g, self.cot * dg

    def at(self, xi):
        """(B, n): points (N, 3) and unit horizontal normals into the leaflet (N, 3)."""
        f, df = self.f(xi)
        B = self.origin + xi[:, None] * self.e_p + f[:, None] * self.e_b
        n = self.e_b - df[:, None] * self.e_p
        return B, n / np.linalg.norm(n, axis=1, keepdims=True)

    def rho(self, xi):
        """Normalised distance from the centre (0) to the commissures (1), and which end
        (0 start, 1 end) is nearer."""
        if self.kind == "bow":
            q = (xi - self.xi0) / (self.xi1 - self.xi0)
            return np.abs(2 * q - 1), (q > 0.5).astype(int)
        return np.where(xi < 0, xi / self.xi0, xi / self.xi1), (xi > 0).astype(int)

    def min_radius(self) -> float:
        """Smallest radius of curvature (mm) of the curve."""
        if self.kind == "bow":
            L = self.xi1 - self.xi0
            return L * L / (2 * np.pi ** 2 * abs(self.depth)) if self.depth else np.inf
        return 2 * self.w / (3 * self.cot)


def _solve_angle(fn, lo, hi, target, iters=80):
    """Angle in [lo, hi] where the monotone ``fn`` reaches ``target`` (bisection)."""
    flo = fn(lo) - target
    if np.sign(flo) == np.sign(fn(hi) - target):
        raise InputError("a leaflet's annulus arc cannot end clear of its neighbour near a commissure; "
                         "reduce the opening (open_gap_mm) or the thickness, or move the commissures.")
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        fm = fn(mid) - target
        if np.sign(fm) == np.sign(flo):
            lo, flo = mid, fm
        else:
            hi = mid
    return 0.5 * (lo + hi)


# ================================================================ one leaflet
class _LeafletGeometry:
    """One leaflet's mid-sheet in the valve frame (unmoved)."""

    def __init__(self, shape: ClosedValveShape, curve: _ContactCurve, phi_range, z_comm):
        self.shape = shape
        self.curve = curve
        self.z_comm = np.asarray(z_comm, float)  # band top at the start / end commissure
        sh = shape
        self.g0 = (1.0 - sh.closure) * sh.open_gap_mm
        self.g1 = (1.0 - sh.closure) * sh.open_edge_mm
        # Annulus arc ends: the ring points T/2 (+ the opening) from the line through the
        # contact curve's end, so the caps of neighbours meet there but do not cross.
        ends = []
        for k, (xi, near) in enumerate(((curve.xi0, phi_range[0]), (curve.xi1, phi_range[1]))):
            B, n = curve.at(np.array([xi]))
            target = 0.5 * sh.thickness(0.0, float(k)) + self.g0
            fn = lambda phi, B=B[0], n=n[0]: float((sh.ring(phi) - B)[:2] @ n[:2])  # noqa: E731
            span = 0.6 if k == 0 else -0.6
            ends.append(_solve_angle(fn, near, near + span, target))
        self.phi0, self.phi1 = ends
        # the leaflets share the coaptation line but run it opposite ways: its end by the
        # first commissure, where a commissural gap lies
        first = sh.ring(sh.commissures()[0])[:2]
        line_ends = curve.at(np.array([curve.xi0, curve.xi1]))[0][:, :2]
        near_first = np.linalg.norm(line_ends[0] - first) <= np.linalg.norm(line_ends[1] - first)
        self.xi_first = curve.xi0 if near_first else curve.xi1
        dz = self._profile(np.linspace(0.0, 1.0, 201))[5]
        if dz.min() < 0.5:
            raise InputError(f"the coaptation band's top rises to {-dz.min():.1f} mm below the annulus "
                             "somewhere; it must stay at least 0.5 mm below: increase coaptation_depth_mm "
                             "or commissure_drop_mm, or lower the saddle.")

    # -- chart pieces
    def xi(self, t):
        c = self.curve
        zeta = 0.4 * t + 0.6 * 0.5 * (1.0 - np.cos(np.pi * t))  # slower at the ends, matching the ring
        return c.xi0 + (c.xi1 - c.xi0) * zeta

    def phi(self, t):
        return self.phi0 + (self.phi1 - self.phi0) * t

    def band_frame(self, t):
        """Contact point B, normal n, band height H, band top z at chart t."""
        sh = self.shape
        xi = self.xi(t)
        B, n = self.curve.at(xi)
        rho, end = self.curve.rho(xi)
        taper = 0.5 * (1.0 + np.cos(np.pi * rho))  # level at the centre and at the commissures
        H = sh.commissure_coaptation_mm + (sh.coaptation_height_mm - sh.commissure_coaptation_mm) * taper
        ztop = -sh.coaptation_depth_mm * taper + self.z_comm[end] * (1.0 - taper)
        return B, n, H, ztop

    def retreat(self, t):
        """Each leaflet's share (mm) of the coaptation gaps at chart t: half the central
        gap over the middle half of t, none within a fifth of either commissure; half the
        commissural gap over its length from the contact curve's end by the first
        commissure (along the chord: xi), opening over the two millimetres before."""
        t = np.asarray(t, float)
        x = np.clip((0.3 - np.abs(t - 0.5)) / 0.05, 0.0, 1.0)
        central = 0.5 * self.shape.central_gap_mm * x * x * (3.0 - 2.0 * x)
        if self.shape.commissural_gap_mm == 0:
            return central
        y = np.clip((self.shape.commissural_gap_length_mm + 2.0 - np.abs(self.xi(t) - self.xi_first)) / 2.0, 0.0, 1.0)
        return central + 0.5 * self.shape.commissural_gap_mm * y * y * (3.0 - 2.0 * y)

    def _profile(self, t):
        B, n, H, ztop = self.band_frame(t)
        A = self.shape.ring(self.phi(t))
        Axy = A.copy()
        Axy[:, 2] = 0.0
        dz = A[:, 2] - ztop
        vc = 0.8 * dz  # crest control height: the body leaves the annulus sloping down-inwards;
        # 0.8 keeps the crest's smallest radius of curvature near its largest
        sb = 2 * vc / (2 * vc + H)  # matches dz/ds across the band's top edge
        return B, n, H, ztop, Axy, dz, vc, sb

    def band_start(self, t):
        """s at which the band (the vertical part below the fold) starts."""
        return self._profile(np.atleast_1d(np.asarray(t, float)))[-1]

    def point(self, s, t):
        sh = self.shape
        s, t = np.broadcast_arrays(np.asarray(s, float), np.asarray(t, float))
        shp = s.shape
        s, t = s.ravel(), t.ravel()
        B, n, H, ztop, Axy, dz, vc, sb = self._profile(t)
        T = sh.thickness(s, t)
        T0 = sh.thickness(0.0, t)
        # band; the opening retreat grows with the square of the depth below the band's top
        # (in units of the central band height), so its bend is the same along the band
        v = (s - sb) / (1.0 - sb)
        depth = H * v / sh.coaptation_height_mm
        g0 = self.g0 + self.retreat(t)
        D = 0.5 * T + g0 + self.g1 * depth * depth
        band = B + D[:, None] * n + (ztop - H * v)[:, None] * _Z
        # body: in elevation a quadratic Bezier from the band's top (vertical there) to the
        # annulus point (sloping down-inwards from it), with the billow on top; in plan the
        # straight way to the annulus point, bowed away from the contact curve where that
        # way runs along it (near the commissures) so the body keeps clear of the neighbour
        w = 1.0 - s / sb
        P0 = B + (0.5 * T0 + g0)[:, None] * n
        toward = Axy - P0
        h = 0.5 * (np.linalg.norm(toward, axis=1) - np.einsum("ij,ij->i", toward, n))
        xy = (B + (0.5 * T + g0 + h * w * w * (1.0 - w))[:, None] * n + (w * w)[:, None] * toward)
        billow = sh.billow_mm * np.sin(np.pi * t)  # none at the short commissural edges
        z = ztop + 2 * w * (1 - w) * vc + w * w * dz + billow * 6.75 * w * w * (1 - w)
        body = xy + z[:, None] * _Z
        out = np.where((s >= sb)[:, None], band, body)
        return out.reshape(shp + (3,))

    def normal(self, s, t):
        s, t = np.broadcast_arrays(np.asarray(s, float), np.asarray(t, float))
        d_s = self.point(s + _FD, t) - self.point(s - _FD, t)
        d_t = self.point(s, t + _FD) - self.point(s, t - _FD)
        n = np.cross(d_t, d_s)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _max_bend(geom: _LeafletGeometry, n: int = 48) -> tuple[float, float, float]:
    """Largest |principal curvature| x T/2 of the mid-sheet on an n x n chart grid, and
    where (s, t): at 1 the ventricular (concave) side would fold over itself."""
    c = np.linspace(0.0, 1.0, n)
    s, t = (a.ravel() for a in np.meshgrid(c, c, indexing="ij"))
    h = 1e-4
    P = lambda ds, dt: geom.point(s + ds, t + dt)  # noqa: E731
    p0 = P(0, 0)
    ms, mt = (P(h, 0) - P(-h, 0)) / (2 * h), (P(0, h) - P(0, -h)) / (2 * h)
    mss = (P(h, 0) - 2 * p0 + P(-h, 0)) / h ** 2
    mtt = (P(0, h) - 2 * p0 + P(0, -h)) / h ** 2
    mst = (P(h, h) - P(h, -h) - P(-h, h) + P(-h, -h)) / (4 * h * h)
    nrm = np.cross(mt, ms)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    E, F, G = (ms * ms).sum(1), (ms * mt).sum(1), (mt * mt).sum(1)
    L, M, N = (mss * nrm).sum(1), (mst * nrm).sum(1), (mtt * nrm).sum(1)
    det = E * G - F * F
    K, H = (L * N - M * M) / det, (E * N - 2 * F * M + G * L) / (2 * det)
    kmax = np.abs(H) + np.sqrt(np.maximum(H * H - K, 0.0))
    bend = kmax * 0.5 * geom.shape.thickness(s, t)
    i = int(np.argmax(bend))
    return float(bend[i]), float(s[i]), float(t[i])


def _contact_curves(shape: ClosedValveShape) -> list[tuple[_ContactCurve, tuple, tuple]]:
    """Per leaflet: its contact curve, the ring angles of its commissures, band-top z there."""
    c = shape.commissures()
    ring_xy = lambda phi: shape.ring(phi) * np.array([1.0, 1.0, 0.0])  # noqa: E731
    z_top = [float(shape.ring(a)[2]) - shape.commissure_drop_mm for a in c]
    inset = shape.commissure_inset_mm
    d_max = 0.5 * (shape.thickness_mm + shape.thickness_edge_mm + shape.thickness_belly_mm) \
        + (1 - shape.closure) * (shape.open_gap_mm + shape.open_edge_mm)
    _, ry = shape.semi_axes
    room = min(ry * (1 - shape.asymmetry), ry) - 4.0  # keep every leaflet body a few mm long
    if abs(shape.coaptation_offset_mm) > room:
        raise InputError(f"coaptation_offset_mm = {shape.coaptation_offset_mm} leaves a leaflet less than 4 mm "
                         f"between its annulus and the coaptation; keep |coaptation_offset_mm| <= {room:.1f}.")
    out = []
    if shape.n_leaflets == 2:
        k0, k1 = ring_xy(c[0]), ring_xy(c[1])
        u = (k1 - k0) / np.linalg.norm(k1 - k0)
        a0, a1 = k0 + inset * u, k1 - inset * u
        length = float(np.linalg.norm(a1 - a0))
        for origin, e_p, ends, zs in ((a0, u, (c[0], c[1]), (z_top[0], z_top[1])),
                                      (a1, -u, (c[1], c[0] + 2 * np.pi), (z_top[1], z_top[0]))):
            e_b = np.cross(e_p, _Z)
            # the anterior's e_b is +y-ish; the line bows towards the posterior (-y)
            depth = shape.coaptation_offset_mm if e_b[1] > 0 else -shape.coaptation_offset_mm
            out.append((_ContactCurve("bow", origin, e_p, e_b, 0.0, length, depth=depth), ends, zs))
        if abs(shape.coaptation_offset_mm) > 0:
            r = out[0][0].min_radius()
            if r < 1.3 * d_max:
                raise InputError(f"the coaptation line bends too sharply (radius {r:.1f} mm) for leaflets "
                                 f"reaching {d_max:.1f} mm from it; reduce coaptation_offset_mm or the opening.")
        return out
    centre = np.array([0.0, -shape.coaptation_offset_mm, 0.0])
    ks = []
    for a in c:
        p = ring_xy(a)
        d = centre - p
        if np.linalg.norm(d) < inset + 3.0:
            raise InputError("the Y's centre lies too close to the ring; reduce coaptation_offset_mm.")
        ks.append(p + inset * d / np.linalg.norm(d))
    for i in range(3):
        j = (i + 1) % 3
        ra, rb = ks[i] - centre, ks[j] - centre
        ua, ub = ra / np.linalg.norm(ra), rb / np.linalg.norm(rb)
        if np.cross(ua, ub)[2] <= 1e-6:
            raise InputError("with three leaflets every sector seen from the Y's centre must be narrower "
                             "than 180 deg; move the commissures or the centre (coaptation_offset_mm).")
        e_b = (ua + ub) / np.linalg.norm(ua + ub)
        e_p = np.cross(_Z, e_b)
        half = 0.5 * np.arccos(np.clip(ua @ ub, -1, 1))
        cot = 1.0 / np.tan(half)
        w = max(2.0, 1.95 * d_max * cot)  # curvature radius (2/3) w tan(half) at the rounded corner
        xa, xb = -np.linalg.norm(ra) * np.sin(half), np.linalg.norm(rb) * np.sin(half)
        if min(-xa, xb) < w + 2.0:
            raise InputError("the Y's arms are too short for its rounded centre; use a larger ring, a smaller "
                             "commissure_inset_mm or a smaller opening.")
        hi = c[j] + (2 * np.pi if j == 0 else 0.0)
        out.append((_ContactCurve("corner", centre, e_p, e_b, xa, xb, cot=cot, w=w), (c[i], hi),
                    (z_top[i], z_top[j])))
    return out


# ================================================================ truth
def _as_chart(s, t):
    s, t = np.broadcast_arrays(np.asarray(s, float), np.asarray(t, float))
    return s, t


@dataclass
class LeafletTruth:
    """Exact geometry of one leaflet, in the phantom's (possibly moved) coordinates (mm).

    Functions of the chart (s, t) broadcast their arguments and return arrays of that shape
    (points and normals with a trailing axis of 3).
    """

    name: str
    neighbours: tuple
    _geom: _LeafletGeometry = field(repr=False)
    _rotation: np.ndarray = field(repr=False)
    _translation: np.ndarray = field(repr=False)
    closure: float = 1.0
    vertex_s: np.ndarray = field(default_factory=lambda: np.empty(0))
    vertex_t: np.ndarray = field(default_factory=lambda: np.empty(0))
    vertex_region: np.ndarray = field(default_factory=lambda: np.empty(0, np.int8))  # 0 atrial, 1 ventricular, 2 cap
    face_region: np.ndarray = field(default_factory=lambda: np.empty(0, np.int8))
    _area: float | None = field(default=None, repr=False)

    def _pose(self, p):
        return p @ self._rotation.T + self._translation

    def mid_sheet(self, s, t) -> np.ndarray:
        """Mid-sheet points M(s, t), (..., 3)."""
        return self._pose(self._geom.point(*_as_chart(s, t)))

    def normal(self, s, t) -> np.ndarray:
        """Unit mid-sheet normal N(s, t), towards the atrium over the body (..., 3)."""
        return self._geom.normal(*_as_chart(s, t)) @ self._rotation.T

    def thickness(self, s, t) -> np.ndarray:
        """Leaflet thickness T(s, t) (mm), measured along N."""
        s, t = _as_chart(s, t)
        return self._geom.shape.thickness(s, t)

    def atrial(self, s, t) -> np.ndarray:
        """Atrial side M + (T/2) N."""
        return self.mid_sheet(s, t) + 0.5 * self.thickness(s, t)[..., None] * self.normal(s, t)

    def ventricular(self, s, t) -> np.ndarray:
        """Ventricular side M - (T/2) N."""
        return self.mid_sheet(s, t) - 0.5 * self.thickness(s, t)[..., None] * self.normal(s, t)

    def band_start(self, t) -> np.ndarray:
        """s where the coaptation band (below the fold) starts, at chart t."""
        return self._geom.band_start(t)

    def band_height(self, t) -> np.ndarray:
        """Height (mm) of the leaflet's band, the vertical part hanging from its contact curve."""
        return self._geom.band_frame(np.atleast_1d(np.asarray(t, float)))[2]

    def coaptation_height(self, t) -> np.ndarray:
        """Height (mm) over which this leaflet touches a neighbour at chart t: the band
        height when closure = 1 and no gap (central or commissural) parts the bands there,
        else 0."""
        t = np.atleast_1d(np.asarray(t, float))
        touching = (self.closure >= 1.0) & (self._geom.retreat(t) == 0.0)
        return self.band_height(t) * touching

    def annulus_arc(self, n: int = 200) -> np.ndarray:
        """The s = 0 curve, (n, 3), ordered from the t = 0 commissure to the t = 1 one."""
        return self.mid_sheet(0.0, np.linspace(0.0, 1.0, n))

    def free_edge(self, n: int = 200) -> np.ndarray:
        """The s = 1 curve of the mid-sheet, (n, 3), t = 0 to 1."""
        return self.mid_sheet(1.0, np.linspace(0.0, 1.0, n))

    @property
    def commissures(self) -> np.ndarray:
        """(2, 3) the annulus arc's ends (t = 0, t = 1)."""
        return self.mid_sheet(0.0, np.array([0.0, 1.0]))

    def _conormal(self, s, t, along, inward, h):
        """Unit outward conormal at (s, t) of the edge running along chart direction
        ``along`` (in the sheet, square to the edge; ``inward`` points into the chart)."""
        m = self.mid_sheet(s, t)
        b = np.cross(self.mid_sheet(s + h * along[0], t + h * along[1]) - m, self.normal(s, t))
        b /= np.linalg.norm(b, axis=-1, keepdims=True)
        into = self.mid_sheet(s + h * inward[0], t + h * inward[1]) - m
        return np.where((np.einsum("...i,...i->...", b, into) > 0)[..., None], -b, b)

    def tip_arc(self, n: int = 2000, n_corner: int = 24) -> np.ndarray:
        """The annulus arc on the tip of the leaflet's rounded edge, as the package traces
        rims: half a thickness out from the mid-sheet's edge along its outward conormal
        (the cap lies in the plane of the normal and the conormal; chart lines need not
        cross the edge square). At each commissure the cap turns round the leaflet's
        corner from the annulus' conormal to the commissural edge's; the arc runs round
        it to the diagonal, where the two edges meet. (n + 2 (n_corner - 1), 3), t = 0 to 1."""
        h = 1e-4
        t = np.linspace(0, 1 - h, n)
        zero = np.zeros(n)
        arc = self.mid_sheet(zero, t) + 0.5 * self.thickness(zero, t)[:, None] * \
            self._conormal(zero, t, (0.0, 1.0), (1.0, 0.0), h)

        def corner(t0, side):
            s0, t0 = np.zeros(1), np.array([t0])
            out_s = self._conormal(s0, t0, (0.0, 1.0), (1.0, 0.0), h)[0]  # the annulus edge's
            out_t = self._conormal(s0, t0, (1.0, 0.0), (0.0, -side), h)[0]  # the commissural edge's
            angle = np.linspace(0.0, 0.25 * np.pi, n_corner)[1:, None]  # annulus conormal to the diagonal
            d = np.cos(angle) * out_s + np.sin(angle) * out_t
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            return self.mid_sheet(s0, t0)[0] + 0.5 * self.thickness(s0, t0)[0] * d

        return np.vstack([corner(0.0, -1.0)[::-1], arc, corner(1.0 - h, 1.0)])

    @property
    def area(self) -> float:
        """Mid-sheet area (mm^2), midpoint rule on a 400 x 400 chart grid (~1e-5 relative)."""
        if self._area is None:
            k = 400
            c = (np.arange(k) + 0.5) / k
            s, t = np.meshgrid(c, c, indexing="ij")
            g = self._geom
            ms = (g.point(s + _FD, t) - g.point(s - _FD, t)) / (2 * _FD)
            mt = (g.point(s, t + _FD) - g.point(s, t - _FD)) / (2 * _FD)
            self._area = float(np.linalg.norm(np.cross(ms, mt), axis=-1).mean())
        return self._area


@dataclass
class ClosedValveTruth:
    """Exact geometry of the whole valve, in the phantom's (possibly moved) coordinates."""

    shape: ClosedValveShape
    leaflets: dict  # name -> LeafletTruth
    rotation: np.ndarray  # rigid motion applied: x_out = rotation @ x_valve + translation
    translation: np.ndarray
    noise_mm: float = 0.0

    @property
    def names(self) -> tuple:
        return tuple(self.leaflets)

    @property
    def frame(self) -> np.ndarray:
        """(3, 3) valve frame, columns x (commissural), y (anterior), z (to the atrium)."""
        return self.rotation.copy()

    @property
    def centre(self) -> np.ndarray:
        """Origin of the valve frame: the centre of the ring formula."""
        return self.translation.copy()

    @property
    def atrial_direction(self) -> np.ndarray:
        return self.rotation[:, 2].copy()

    def to_valve(self, points) -> np.ndarray:
        """Points in valve-frame coordinates."""
        return (np.asarray(points, float) - self.translation) @ self.rotation

    def annulus_ring(self, n: int = 720) -> np.ndarray:
        """The whole saddle ring, (n, 3), closed (last point not repeated), anticlockwise."""
        phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        return self.shape.ring(phi) @ self.rotation.T + self.translation

    def ring_measurements(self, n: int = 2000) -> dict:
        from .measures import ring_measurements

        return ring_measurements(self.annulus_ring(n), frame=self.frame)

    def tip_ring(self, n: int = 2000) -> np.ndarray:
        """The annulus ring as the package traces it from leaflets given apart: the
        leaflets' `LeafletTruth.tip_arc` joined (`measures.join_arcs`), closed (last point
        not repeated). It lies about half a thickness outside `annulus_ring`, the
        mid-sheet's edge."""
        from .measures import join_arcs

        return join_arcs([self.leaflets[k].tip_arc(n) for k in self.names], max_gap_fraction=0.25)

    @property
    def neighbours(self) -> list:
        """Pairs of leaflet names whose sides meet along a contact curve."""
        names = self.names
        if len(names) == 2:
            return [(names[0], names[1])]
        return [(names[i], names[(i + 1) % len(names)]) for i in range(len(names))]

    def coaptation_height(self, name: str, t) -> np.ndarray:
        """Height of the band over which leaflet ``name`` touches a neighbour at chart t (mm)."""
        return self.leaflets[name].coaptation_height(t)

    def contact_columns(self, name: str, neighbour: str, tolerance_mm: float, n_t: int = 2000) -> np.ndarray:
        """The chart t (sorted, of ``n_t`` evenly spaced) at which leaflet ``name``'s band
        lies within ``tolerance_mm`` of ``neighbour``'s atrial side, on the part of its
        contact curve it shares with that neighbour; empty unless closure = 1.

        With two leaflets that is the whole band. With three each band hangs from two arms
        of the Y, rounded into its own sector at the centre, where neighbours part side by
        side: the gap there grows with the cube of the distance from where the arm stops
        being straight, so where the contact ends depends on the tolerance, as it does
        for a contact found from surfaces. Measured along the neighbour's side normal from
        its nearest sample (samples at most 0.1 mm apart over its band: off a plane so
        flat by far less than 0.01 mm).
        """
        from scipy.spatial import cKDTree

        leaf, other = self.leaflets[name], self.leaflets[neighbour]
        if neighbour not in leaf.neighbours:
            raise InputError(f"leaflets {name!r} and {neighbour!r} are not neighbours; pairs: {self.neighbours}.")
        t = np.linspace(0.0, 1.0, n_t)
        if leaf.closure < 1.0:
            return t[:0]
        if len(self.names) > 2:
            _, end = leaf._geom.curve.rho(leaf._geom.xi(t))
            t = t[np.asarray(leaf.neighbours)[end] == neighbour]
        band = leaf.band_start(t)
        v = np.linspace(0.0, 1.0, 24)[:, None]
        S = band[None, :] + v * (1.0 - band[None, :])
        P = leaf.atrial(S, np.broadcast_to(t, S.shape)).reshape(-1, 3)
        t_o = np.linspace(0.0, 1.0, 1500)
        band_o = other.band_start(t_o)
        S_o = np.clip(band_o[None, :] + np.linspace(-0.1, 1.0, 90)[:, None] * (1.0 - band_o[None, :]), 0.0, 1.0)
        T_o = np.broadcast_to(t_o, S_o.shape)
        Q, N = other.atrial(S_o, T_o).reshape(-1, 3), other.normal(S_o, T_o).reshape(-1, 3)
        _, i = cKDTree(Q).query(P)
        gap = np.abs(np.einsum("ij,ij->i", P - Q[i], N[i])).reshape(S.shape)
        return t[gap.min(axis=0) <= tolerance_mm]


@dataclass
class ClosedPhantom:
    """A closed-valve phantom: its leaflets (closed thin solids) and their truth."""

    leaflets: dict  # name -> Mesh, each one closed leaflet solid
    truth: ClosedValveTruth
    shape: ClosedValveShape


# ================================================================ meshes
def resolution_for(n_triangles: int, n_cap: int = 4) -> dict:
    """Grid counts (n_s, n_t, n_cap) giving about ``n_triangles`` triangles per leaflet."""
    if n_triangles < 200:
        raise InputError(f"ask for at least 200 triangles per leaflet, got {n_triangles}.")
    # triangles = 4 (n_s - 1)(n_t - 1) + 4 n_cap (n_s + n_t - 2) with n_t = 2 n_s
    a, b, c = 8.0, -12.0 + 12.0 * n_cap, 4.0 - 8.0 * n_cap - n_triangles
    n_s = int(round((-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)))
    n_s = max(n_s, 5)
    return {"n_s": n_s, "n_t": 2 * n_s, "n_cap": n_cap}


def _leaflet_mesh(geom: _LeafletGeometry, n_s: int, n_t: int, n_cap: int):
    s = np.linspace(0.0, 1.0, n_s)
    t = np.linspace(0.0, 1.0, n_t)
    S, T = np.meshgrid(s, t, indexing="ij")
    M = geom.point(S, T).reshape(-1, 3)
    N = geom.normal(S, T).reshape(-1, 3)
    half = 0.5 * geom.shape.thickness(S, T).ravel()[:, None]
    atrial, ventricular = M + half * N, M - half * N
    n_grid = n_s * n_t
    grid = grid_faces(n_s, n_t)  # rows s, columns t: counter-clockwise around M_t x M_s
    idx = np.arange(n_grid).reshape(n_s, n_t)
    loop = np.concatenate([idx[0, :-1], idx[:-1, -1], idx[-1, :0:-1], idx[:0:-1, 0]])
    L = len(loop)
    # cap: half circles around the rim, in the plane of N and the outward conormal
    tangent = M[np.roll(loop, -1)] - M[np.roll(loop, 1)]
    b = np.cross(tangent, N[loop])
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    theta = np.pi * np.arange(1, n_cap) / n_cap
    ring_pts = (M[loop][None] + half[loop][None] * (np.cos(theta)[:, None, None] * N[loop][None]
                                                     + np.sin(theta)[:, None, None] * b[None]))
    points = np.vstack([atrial, ventricular, ring_pts.reshape(-1, 3)])
    rings = [loop] + [2 * n_grid + k * L + np.arange(L) for k in range(n_cap - 1)] + [n_grid + loop]
    rings = np.stack(rings)  # (n_cap + 1, L)
    nxt = np.roll(np.arange(L), -1)
    a0, a1 = rings[:-1], rings[:-1][:, nxt]
    b0, b1 = rings[1:], rings[1:][:, nxt]
    # the atrial rim edge loop[k] -> loop[k+1] is used by the grid in the opposite sense
    # to the cap strip's (a0, b1, a1) winding, which closes the surface consistently
    cap = np.concatenate([np.stack([a0, b1, a1], -1).reshape(-1, 3), np.stack([a0, b0, b1], -1).reshape(-1, 3)])
    faces = np.vstack([grid, grid[:, ::-1] + n_grid, cap])
    mesh = Mesh(points, faces)
    v_s = np.concatenate([S.ravel(), S.ravel(), np.tile(S.ravel()[loop], n_cap - 1)])
    v_t = np.concatenate([T.ravel(), T.ravel(), np.tile(T.ravel()[loop], n_cap - 1)])
    v_region = np.concatenate([np.full(n_grid, ATRIAL), np.full(n_grid, VENTRICULAR),
                               np.full((n_cap - 1) * L, CAP)]).astype(np.int8)
    f_region = np.concatenate([np.full(len(grid), ATRIAL), np.full(len(grid), VENTRICULAR),
                               np.full(len(cap), CAP)]).astype(np.int8)
    return mesh, v_s, v_t, v_region, f_region


def make_closed_phantom(shape: ClosedValveShape | None = None, *, n_s: int = 24, n_t: int = 48,
                        n_cap: int = 4, noise_mm: float = 0.0, transform=None,
                        seed: int = 0) -> ClosedPhantom:
    """Build the closed-valve phantom: one closed mesh per leaflet and the exact truth.

    Parameters
    ----------
    shape : ClosedValveShape, optional
    n_s, n_t : int
        Vertices of each side's grid from annulus to free edge and from commissure to
        commissure (`resolution_for` picks them for a triangle budget).
    n_cap : int
        Segments of the half-circle cap around the rim (>= 2).
    noise_mm : float
        Standard deviation (mm) of Gaussian noise added to each vertex coordinate (the truth
        stays noiseless).
    transform : None, "random", or (rotation (3,3), translation (3,))
        Rigid motion applied to meshes and truth alike.
    seed : int
        Seed of the noise and the random motion.
    """
    shape = (shape or ClosedValveShape()).validate()
    if n_s < 4 or n_t < 4 or n_cap < 2:
        raise InputError(f"need n_s >= 4, n_t >= 4 and n_cap >= 2, got n_s={n_s}, n_t={n_t}, n_cap={n_cap}.")
    if noise_mm < 0:
        raise InputError(f"noise_mm must be >= 0, got {noise_mm}.")
    rng = np.random.default_rng(seed)
    rotation, translation = rigid_motion(transform, rng)

    names = shape.leaflet_names()
    curves = _contact_curves(shape)
    meshes, truths = {}, {}
    for i, (name, (curve, ends, zs)) in enumerate(zip(names, curves, strict=True)):
        geom = _LeafletGeometry(shape, curve, ends, zs)
        bend, bs, bt = _max_bend(geom)
        if bend > 0.8:
            raise InputError(f"leaflet {name!r} bends too sharply for its thickness near chart (s={bs:.2f}, "
                             f"t={bt:.2f}): radius of curvature {0.5 * float(shape.thickness(bs, bt)) / bend:.2f} mm "
                             "against half a thickness; lengthen the commissural edges (commissure_inset_mm, "
                             "commissure_drop_mm), flatten the saddle or thin the leaflet.")
        mesh, v_s, v_t, v_region, f_region = _leaflet_mesh(geom, n_s, n_t, n_cap)
        if noise_mm > 0:
            mesh.points = mesh.points + rng.normal(scale=noise_mm, size=mesh.points.shape)
        meshes[name] = mesh.transformed(rotation, translation)
        nb = (names[1 - i],) if len(names) == 2 else (names[i - 1], names[(i + 1) % 3])
        truths[name] = LeafletTruth(name, nb, geom, rotation, translation, shape.closure,
                                    v_s, v_t, v_region, f_region)
    truth = ClosedValveTruth(shape, truths, rotation, translation, noise_mm)
    return ClosedPhantom(meshes, truth, shape)


def closed_phantom_family() -> list[tuple[str, ClosedValveShape]]:
    """Named shapes spanning size, saddle, coaptation, symmetry, billow, leaflet count and
    closure."""
    base = ClosedValveShape()
    return [
        ("default", base),
        ("small", replace(base, commissural_diameter_mm=26.0, ap_diameter_mm=21.0, coaptation_height_mm=4.0,
                          coaptation_depth_mm=5.0, coaptation_offset_mm=2.5)),
        ("large", replace(base, commissural_diameter_mm=40.0, ap_diameter_mm=33.0, coaptation_height_mm=6.0,
                          coaptation_depth_mm=7.5, coaptation_offset_mm=4.0, saddle_height_mm=5.0)),
        ("flat_saddle", replace(base, saddle_height_mm=0.0)),
        ("high_saddle", replace(base, saddle_height_mm=8.0, coaptation_depth_mm=7.0)),
        ("short_coaptation", replace(base, coaptation_height_mm=2.5)),
        ("tall_coaptation", replace(base, coaptation_height_mm=8.5)),
        ("symmetric", replace(base, asymmetry=0.0, coaptation_offset_mm=0.0)),
        ("asymmetric", replace(base, asymmetry=0.35, coaptation_offset_mm=5.0)),
        ("billowing", replace(base, billow_mm=5.0)),
        ("three_leaflet", replace(base, n_leaflets=3, coaptation_offset_mm=1.5, commissure_inset_mm=3.0,
                                  commissure_drop_mm=4.0)),
        ("partly_open", replace(base, closure=0.5)),
        ("open", replace(base, closure=0.0)),
    ]


def closed_phantom_labelmap(phantom: ClosedPhantom, spacing: float = 0.5, margin: float = 2.0):
    """Label image of the leaflets on one grid: (SimpleITK uint8 image, {name: label}).

    Labels are 1, 2, ... in the phantom's leaflet order. Each leaflet is voxelised alone
    (voxel centres inside its closed surface); a voxel claimed by two touching leaflets
    keeps the first leaflet's label. The image has identity direction, in the meshes'
    coordinates.
    """
    import SimpleITK as sitk

    if not spacing > 0:
        raise InputError(f"spacing must be a positive voxel size in mm, got {spacing}.")
    meshes = list(phantom.leaflets.items())
    lo = np.min([m.points.min(axis=0) for _, m in meshes], axis=0)
    hi = np.max([m.points.max(axis=0) for _, m in meshes], axis=0)
    labels, out, ref = {}, None, None
    for value, (name, m) in enumerate(meshes, start=1):
        # two unused corner points give every leaflet the common bounding box, hence one grid
        padded = Mesh(np.vstack([m.points, lo, hi]), m.faces)
        img = voxelize(padded, spacing, margin)
        arr = sitk.GetArrayFromImage(img)
        if out is None:
            out, ref = np.zeros_like(arr, np.uint8), img
        out[(arr > 0) & (out == 0)] = value
        labels[name] = value
    label_img = sitk.GetImageFromArray(out)
    label_img.CopyInformation(ref)
    return label_img, labels
