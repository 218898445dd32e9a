import json

import numpy as np
import pytest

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


def test_correspond_cli(tmp_path, capsys):
    pop = procedural_faces(3, seed=1, resolution=48)
    ref_dir, scans = tmp_path / "ref", tmp_path / "scans"
    save_mesh(ref_dir / "ref.ply", pop.mesh(0))
    save_landmarks(ref_dir / "ref.json", pop.landmarks(0))
    for i in (1, 2):
        s = simulate_scan(pop.mesh(i), pop.landmarks(i), n_angles=128, n_heights=128, seed=i)
        save_mesh(scans / f"s{i}.ply", s.mesh)
        save_landmarks(scans / f"s{i}.json", s.landmarks)
    save_mesh(scans / "nolm.ply", pop.mesh(1))                         # no landmark file: fails, others go on
    out = tmp_path / "out"
    rc = main(["correspond", "--reference", str(ref_dir / "ref.ply"), "--scans", str(scans), "--out", str(out),
               "--no-progress"])                                   # refinement is the default
    assert rc == 1 and "nolm" in capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["scans"]) == {"s1", "s2"} and len(summary["failed"]) == 1
    fail = summary["failed"][0]
    assert fail["file"].endswith("nolm.ply") and fail["error"] == "MissingFileError" and "landmark" in fail["message"]
    d = np.load(out / "s1.npz")
    assert d["points"].shape == (pop.topology.num_vertices, 3) and d["valid"].mean() > 0.5
    m = load_mesh(out / "s1_corresponded.ply")
    assert m.num_vertices == pop.topology.num_vertices
    assert np.isfinite(m.vertices.numpy()).all()


def test_correspond_cli_refines_by_default():
    from torchmorph.cli import _build_parser

    base = ["correspond", "--reference", "r.ply", "--scans", "s", "--out", "o"]
    assert _build_parser().parse_args(base).refine is True
    assert _build_parser().parse_args(base + ["--refine"]).refine is True
    assert _build_parser().parse_args(base + ["--no-refine"]).refine is False
