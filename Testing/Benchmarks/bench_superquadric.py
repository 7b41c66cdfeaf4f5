"""Superquadric fit and projection at scale (targets: 1M-vertex fit < 3 s and >= 10x
faster than scipy's least_squares with a finite-difference Jacobian on all points, same
optimum; projection of 1M points < 3 s).

    python Testing/Benchmarks/bench_superquadric.py [n_vertices]     (default 1000000)
"""

import sys
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import compare, report_single  # noqa: E402

import MitralGeomLib as mg  # noqa: E402
from MitralGeomLib.phantom import resolution_for  # noqa: E402
from MitralGeomLib.superquadric import Superquadric, _Model, fit  # noqa: E402

n_vertices = int(sys.argv[1]) if len(sys.argv) > 1 else 1_000_000
ph = mg.make_phantom(**resolution_for(2 * n_vertices), transform="random", seed=3)
X, w = ph.mesh.points, ph.mesh.vertex_areas()
print(f"phantom: {len(X)} vertices")

ours = lambda: fit(X, w, mode="free")  # noqa: E731
sq, rep = ours()
# Baseline: the same objective from the same start (the initial guess of the pose our
# multi-start chose; it has no multi-start of its own), plain TRF with a 2-point
# finite-difference Jacobian on all points and scipy's default tolerances.
start = Superquadric.from_parameters(rep.start)
model = _Model("free", "thesis", start.tilt)
p_start = np.array([start.a1, start.a2, start.a3, start.e1, start.e2, start.theta, *start.center, 0.0, 0.0])
sw = np.sqrt(w / w.mean())
lo, hi = model.bounds(20.0)


def baseline():
    return least_squares(lambda p: model.residuals(p, X, sw), p_start, jac="2-point", bounds=(lo, hi),
                         method="trf", x_scale="jac", max_nfev=200)


a, b = compare(f"superquadric fit, {len(X)} vertices (ours: subsample multi-start + TRF, "
               "normal-equation polish on all points)", ours, baseline, repeat=3, baseline_repeat=1)
theirs = model.superquadric(b.result.x).canonical()


def shape(q):
    return np.r_[q.a1, q.a2, q.a3, q.e1, q.e2, q.center]


rel = np.abs(shape(sq) - shape(theirs)) / np.maximum(np.abs(shape(theirs)), 1.0)
axis_deg = np.degrees(np.arccos(min(1.0, abs(float(sq.axis @ theirs.axis)))))
ours_model = _Model("free", "thesis", sq.tilt)
cost_ours = 0.5 * float(np.sum(ours_model.residuals(np.r_[shape(sq)[:5], sq.theta, sq.center, 0.0, 0.0], X, sw) ** 2))
cost_base = float(b.result.cost)
print(f"  objective: ours {cost_ours:.10g}, baseline {cost_base:.10g}, relative difference "
      f"{(cost_ours - cost_base) / cost_base:+.1e} (negative: ours is lower)")
print(f"  largest relative parameter difference to the baseline's optimum: {rel.max():.2e} "
      f"(a1 a2 a3 e1 e2 x0 y0 z0: {np.array2string(rel, precision=1)}), axes {axis_deg:.4f} deg apart")
print(f"  our fit: {rep.status}; baseline: {b.result.message} after {b.result.nfev} evaluations")
print(f"  target: < 3 s and >= 10x; measured {a.median_s:.2f} s, {b.median_s / a.median_s:.1f}x")

pts = ph.mesh.points
report_single(f"projection of {len(pts)} points", lambda: sq.project(pts), repeat=3, limit_s=3.0)
