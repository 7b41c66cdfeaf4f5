"""Spectral fit: Toeplitz FISTA vs FISTA with two NUFFTs per iteration (targets: >= 30x
at 500k samples, K=32, L=64; whole fit of 1M samples < 2 s; a 1000 x 1000 evaluation < 0.5 s).

    python Testing/Benchmarks/bench_spectral.py
"""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import compare, report_single  # noqa: E402

from MitralGeomLib.spectral import SpectralField, SpectralSettings, fit_field  # noqa: E402

rng = np.random.default_rng(0)
K, L = 32, 64
truth = SpectralField.from_modes(K, L, {(0, 0): 0.2, (1, 2): 0.1 + 0.05j, (5, -7): 0.03, (12, 30): 0.01j})


def band(n):
    eta = rng.uniform(-1.0, -0.3, n)
    omega = rng.uniform(-np.pi, np.pi, n)
    return eta, omega, truth.evaluate(eta, omega) + rng.normal(scale=0.01, size=n), rng.uniform(0.5, 1.5, n)


eta, omega, d, w = band(500_000)
fixed = SpectralSettings(K=K, L=L, tol=0.0, max_iter=100, debias=False)
a, b = compare("FISTA, 500k samples, K=32 L=64, 100 iterations each",
               lambda: fit_field(eta, omega, d, w, fixed, method="toeplitz"),
               lambda: fit_field(eta, omega, d, w, fixed, method="direct"), repeat=3, baseline_repeat=1)
diff = np.linalg.norm(a.result.coefficients - b.result.coefficients) / np.linalg.norm(b.result.coefficients)
print(f"  same coefficients: relative difference {diff:.1e}; target >= 30x, measured {b.median_s / a.median_s:.0f}x")

eta, omega, d, w = band(1_000_000)
t = report_single("whole fit of 1M samples, K=32 L=64 (defaults: tol 1e-6, debias)",
                  lambda: fit_field(eta, omega, d, w, SpectralSettings(K=K, L=L)), repeat=1, limit_s=2.0)
print(f"  {t.result.report.iterations} iterations, converged {t.result.report.converged}, "
      f"{t.result.report.nonzeros} nonzeros, weighted RMS {t.result.report.weighted_rms_mm:.4f} mm")
E, W = np.meshgrid(np.linspace(-1, -0.3, 1000), np.linspace(-np.pi, np.pi, 1000), indexing="ij")
report_single("evaluation on a 1000 x 1000 grid", lambda: truth.evaluate(E, W), repeat=3, limit_s=0.5)
