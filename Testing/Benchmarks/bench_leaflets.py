"""Leaflets given apart over charts of their own: two leaflets of a closed-valve phantom.

Targets: analysis < 10 s and < 2 GB peak for two leaflets of 500k triangles each; the
self-check (`ValveModel.quality`) < 15% of the analysis. The baseline is the same leaflets
over the shared superquadric (`leaflet_model="superquadric"`), the route the charts
replace for closed valves.

    python Testing/Benchmarks/bench_leaflets.py [triangles per leaflet]    (default 500000)
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import compare, measure  # noqa: E402

import MitralGeomLib as mg  # noqa: E402
from MitralGeomLib import leaflets  # noqa: E402
from MitralGeomLib.phantom_closed import make_closed_phantom, resolution_for  # noqa: E402

n = int(sys.argv[1]) if len(sys.argv) > 1 else 500_000
ph = make_closed_phantom(**resolution_for(n))
print(f"closed-valve phantom: {', '.join(f'{k} {m.n_faces} triangles' for k, m in ph.leaflets.items())}")

chart = mg.Settings(leaflet_model="chart")
ours, _ = compare("two leaflets given apart: charts (ours) vs the shared superquadric (baseline)",
                  lambda: mg.analyze(ph.leaflets, chart),
                  lambda: mg.analyze(ph.leaflets, mg.Settings(leaflet_model="superquadric")),
                  repeat=1)
verdict = [f"time {'ok' if ours.median_s <= 10 else 'MISSED'} (target 10 s)",
           f"memory {'ok' if ours.peak_mb <= 2048 else 'MISSED'} (target 2048 MB)"]
print("  " + "; ".join(verdict))
print(f"  warnings: {ours.result.warnings or 'none'}")

# the self-check alone, on the fitted leaflets, against the whole analysis
model = ours.result
check = measure("self-check", lambda: [leaflets.leaflet_quality(leaf, ph.leaflets[name], 0.0, chart)
                                       for name, leaf in model.leaflets.items()], repeat=1)
share = check.median_s / ours.median_s
print(f"\n== self-check: {check.median_s:.2f} s = {100 * share:.0f}% of the analysis "
      f"({'ok' if share <= 0.15 else 'MISSED'}, target 15%)")
