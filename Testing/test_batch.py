import contextlib
import csv
import io
import json
import shutil

import numpy as np
import pytest
from conftest import sphere_mesh

import MitralGeomLib as mg
from MitralGeomLib.cli import main

#: small models (the batch machinery is under test, not the fit)
MODEL_OPTIONS = ["-K", "6", "-L", "12"]
BATCH_OPTIONS = ["--workers", "2", *MODEL_OPTIONS]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    paths = []
    for i in range(3):
        ph = mg.make_phantom(n_omega=100, n_s=16, transform="random", seed=i)
        paths.append(str(mg.write_mesh(ph.mesh, d / f"valve{i}.vtp")))
    paths.append(str(mg.write_mesh(sphere_mesh(10.0, 30), d / "blob.vtp")))
    (d / "broken.vtp").write_text("not a mesh", encoding="utf-8")
    paths.append(str(d / "broken.vtp"))
    return paths


@pytest.fixture(scope="module")
def batch_run(inputs, tmp_path_factory):
    """One batch over all the inputs on two local workers, shared by the tests that read its
    results: (output folder, exit code, what it printed to stderr)."""
    out = tmp_path_factory.mktemp("batch")
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(["batch", *inputs, "--out", str(out), *BATCH_OPTIONS])
    return out, code, err.getvalue()


def read_summary(out):
    with open(out / "summary.csv") as fh:
        return list(csv.DictReader(fh))


def test_batch_reports_failures_and_resumes(inputs, batch_run, tmp_path):
    out, code, err = batch_run
    assert code == 2  # some inputs failed
    rows = read_summary(out)
    status = {r["input"].split("/")[-1]: r["status"] for r in rows}
    assert status == {"valve0.vtp": "ok", "valve1.vtp": "ok", "valve2.vtp": "ok", "blob.vtp": "failed",
                      "broken.vtp": "failed"}
    errors = {r["input"].split("/")[-1]: r["error"] for r in rows}
    assert "no hole" in errors["blob.vtp"] and "no triangles" in errors["broken.vtp"]
    assert "failed: " in err
    # rerun (into a copy, the other tests read the first run): finished inputs are
    # skipped, failed ones tried again
    rerun = shutil.copytree(out, tmp_path / "rerun")
    assert main(["batch", *inputs, "--out", str(rerun), *BATCH_OPTIONS]) == 2
    again = {r["input"].split("/")[-1]: r["status"] for r in read_summary(rerun)}
    assert again["valve0.vtp"] == "skipped (done)" and again["blob.vtp"] == "failed"


def test_batch_on_a_local_dask_cluster_gives_identical_results(inputs, batch_run, tmp_path):
    """The same inputs on a dask cluster give what the local workers gave, byte for byte."""
    from dask.distributed import LocalCluster

    good = inputs[:2]
    local = batch_run[0]
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        dist = tmp_path / "dask"
        assert main(["batch", *good, "--out", str(dist), "--scheduler", cluster.scheduler_address,
                     *MODEL_OPTIONS]) == 0
    # both runs wrote one result per input, under the same names
    fields = sorted(p.relative_to(dist) for p in dist.glob("*/fields.npz"))
    assert len(fields) == len(good)
    assert all((local / rel).is_file() for rel in fields)
    for rel in fields:
        with np.load(local / rel) as za, np.load(dist / rel) as zb:
            assert za.files == zb.files and za.files
            for k in za.files:
                assert np.array_equal(za[k], zb[k])
    models = [rel.parent / "model.json" for rel in fields]
    ma = [json.loads((local / m).read_text(encoding="utf-8"))["leaflets"]["valve"]["measurements"] for m in models]
    mb = [json.loads((dist / m).read_text(encoding="utf-8"))["leaflets"]["valve"]["measurements"] for m in models]
    assert ma == mb and all(ma)


def test_average_command_writes_population_report(batch_run, tmp_path):
    out = batch_run[0]
    results = sorted(str(p.parent) for p in out.glob("*/model.json"))
    assert len(results) == 3
    mean = tmp_path / "mean"
    assert main(["average", *results, "--out", str(mean)]) == 0
    names = {p.name for p in mean.iterdir()}
    assert {"scree.png", "modes.png", "measurements.csv", "population.json", "model.json", "medial.vtp"} <= names
    rows = list(csv.reader(open(mean / "measurements.csv")))
    assert [r[0] for r in rows[1:]][-2:] == ["mean", "sd"] and len(rows) == 1 + 3 + 2


def test_batch_workers_after_a_report_in_the_same_process(inputs, tmp_path):
    """A process that has drawn a report (matplotlib's and FINUFFT's threads, with their
    locks) then runs a batch: the workers start clean and finish (forked ones hung)."""
    import subprocess
    import sys
    import textwrap

    script = textwrap.dedent(f"""
        import MitralGeomLib as mg
        from MitralGeomLib.cli import main
        from MitralGeomLib.report import write_report

        if __name__ == "__main__":
            model = mg.analyze(mg.read_mesh({inputs[0]!r}), mg.Settings(K=6, L=12))
            write_report(model, {str(tmp_path / "report")!r})
            raise SystemExit(main(["batch", {inputs[0]!r}, {inputs[1]!r}, "--out", {str(tmp_path / "out")!r},
                                   *{BATCH_OPTIONS!r}]))
    """)
    (tmp_path / "report").mkdir()
    (tmp_path / "run.py").write_text(script, encoding="utf-8")
    done = subprocess.run([sys.executable, str(tmp_path / "run.py")], capture_output=True, encoding="utf-8",
                          errors="replace", timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert len(list((tmp_path / "out").glob("*/model.json"))) == 2
