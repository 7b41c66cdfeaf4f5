import subprocess
import sys

import numpy as np

import MitralGeomLib as mg
from MitralGeomLib.cli import main


def test_every_command_has_help(capsys):
    for cmd in ["analyze", "demo", "phantom", "segment", "average", "export"]:
        try:
            main([cmd, "--help"])
        except SystemExit as exc:
            assert exc.code == 0
        assert "usage: mitralgeom " + cmd in capsys.readouterr().out


def test_phantom_command_writes_a_mesh_with_truth_labels(tmp_path):
    out = tmp_path / "v.vtp"
    assert main(["phantom", "--out", str(out), "--triangles", "20000", "--noise", "0.05"]) == 0
    m = mg.read_mesh(out)
    assert 15000 < m.n_faces < 25000
    assert set(np.unique(m.cell_data["truth_label"])) == {0, 1, 2}


def test_bad_input_exits_2_with_message(tmp_path, capsys):
    assert main(["phantom", "--out", str(tmp_path / "v.xyz")]) == 2
    assert "unknown mesh file extension" in capsys.readouterr().err


def test_module_entry_point_runs():
    r = subprocess.run([sys.executable, "-m", "MitralGeomLib", "--version"], capture_output=True, encoding="utf-8")
    assert r.returncode == 0 and "MitralGeom" in r.stdout
