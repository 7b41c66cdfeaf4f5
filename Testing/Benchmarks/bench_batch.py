"""Batch of 16 phantom valves: 2 worker processes against 1 (target: >= 1.7x on 2 cores).

    python Testing/Benchmarks/bench_batch.py [n_valves]      (default 16)
"""

import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import compare  # noqa: E402

import MitralGeomLib as mg  # noqa: E402
from MitralGeomLib.cli import main  # noqa: E402

n = int(sys.argv[1]) if len(sys.argv) > 1 else 16
work = Path(tempfile.mkdtemp(prefix="mitralgeom-batch-"))
inputs = [str(mg.write_mesh(mg.make_phantom(transform="random", seed=i).mesh, work / f"v{i:02d}.vtp")) for i in range(n)]


def run(workers):
    def go():
        out = work / f"out{workers}"
        shutil.rmtree(out, ignore_errors=True)  # no resuming: every valve is analysed
        assert main(["batch", *inputs, "--out", str(out), "--workers", str(workers)]) == 0
    return go


a, b = compare(f"batch of {n} valves: 2 workers (ours) vs 1 worker (baseline)", run(2), run(1), repeat=1)
print(f"  target >= 1.7x; measured {b.median_s / a.median_s:.2f}x")
shutil.rmtree(work, ignore_errors=True)
