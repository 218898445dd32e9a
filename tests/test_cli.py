import json

import numpy as np
import pytest
import torch

from torchmorph.cli import main
from torchmorph.data import procedural_faces, simulate_scan
from torchmorph.io import load_landmarks, load_mesh, save_landmarks, save_mesh


def test_help_lists_commands(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out
    for cmd in ("clean", "info"):
        assert cmd in out


@pytest.fixture
def scan_dir(tmp_path):
    pop = procedural_faces(2, seed=0)
    d = tmp_path / "raw"
    for i in range(2):
        s = simulate_scan(pop.mesh(i), pop.landmarks(i), n_angles=160, n_heights=160, spikes=0.003, seed=i)
        save_mesh(d / f"face{i}.ply", s.mesh)
        save_landmarks(d / f"face{i}.json", s.landmarks)
    (d / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2")
    return d


def test_clean_batch_resumable_and_reports_failures(scan_dir, tmp_path, capsys):
    out = tmp_path / "clean"
    files = [str(p) for p in sorted(scan_dir.glob("*.ply"))]
    rc = main(["clean", *files, "--out", str(out), "--no-progress"])
    assert rc == 1                                                   # broken.ply failed ...
    err = capsys.readouterr().err
    assert "broken.ply" in err and "2 done" in err
    for i in range(2):                                               # ... the others were done
        m = load_mesh(out / f"face{i}.ply")
        lm = load_landmarks(out / f"face{i}_landmarks.json")
        rep = json.loads((out / f"face{i}.report.json").read_text())
        assert m.num_vertices == rep["steps"][-1]["vertices_after"]
        assert len(lm) == 23 and len(rep["landmark_displacement"]) == 23
    assert not (out / "broken.report.json").exists()
    before = (out / "face0.ply").stat().st_mtime_ns
    good = [f for f in files if "broken" not in f]
    rc = main(["clean", *good, "--out", str(out), "--no-progress"])
    assert rc == 0 and "2 already done" in capsys.readouterr().err
    assert (out / "face0.ply").stat().st_mtime_ns == before


def test_info_errors_name_the_file(tmp_path, capsys):
    assert main(["info", str(tmp_path / "missing.obj")]) == 2
    assert "missing.obj" in capsys.readouterr().err
