"""Partition of a 1M-triangle phantom (< 3 s) and analyze() on it (< 15 s, < 2.5 GB peak).

    python Testing/Benchmarks/bench_pipeline.py [n_triangles]      (default 1000000)
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import report_single  # noqa: E402

import MitralGeomLib as mg  # noqa: E402
from MitralGeomLib.partition import partition  # noqa: E402
from MitralGeomLib.phantom import resolution_for  # noqa: E402
from MitralGeomLib.superquadric import fit  # noqa: E402

n = int(sys.argv[1]) if len(sys.argv) > 1 else 1_000_000
ph = mg.make_phantom(**resolution_for(n))
mesh = ph.mesh
print(f"phantom: {mesh.n_faces} triangles")
sq, _ = fit(mesh.points, mesh.vertex_areas(), mode="free", refine="radial")
report_single(f"partition of {mesh.n_faces} triangles", lambda: partition(mesh, sq), repeat=3, limit_s=3.0)
report_single(f"analyze of {mesh.n_faces} triangles", lambda: mg.analyze(mesh), repeat=1,
              limit_s=15.0, limit_mb=2500)
