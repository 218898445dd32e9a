import json
import re

import numpy as np
import pytest
import torch

from torchmorph.cli import main
from torchmorph.data import procedural_faces, simulate_scan
from torchmorph import Landmarks, Mesh
from torchmorph.io import load_landmarks, load_mesh, save_landmarks, save_mesh

from conftest import write_scan_folder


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
    summary = json.loads((out / "summary.json").read_text())         # what was done, what failed and why
    assert list(summary["scans"]) == ["face0", "face1"] and summary["scans"]["face0"]["report"] == "face0.report.json"
    assert summary["scans"]["face1"]["vertices"][1] == load_mesh(out / "face1.ply").num_vertices
    assert [(f["file"], f["error"]) for f in summary["failed"]] == [(files[0], "FileFormatError")]
    before = (out / "face0.ply").stat().st_mtime_ns
    good = [f for f in files if "broken" not in f]
    rc = main(["clean", *good, "--out", str(out), "--no-progress"])
    assert rc == 0 and "2 already done" in capsys.readouterr().err
    assert (out / "face0.ply").stat().st_mtime_ns == before
    assert len(json.loads((out / "summary.json").read_text())["failed"]) == 1      # broken.ply: not tried again
    # other steps, or a changed input: done again (the summary's stamp names what it was made from)
    rc = main(["clean", *good, "--out", str(out), "--spike-threshold", "8", "--no-progress"])
    assert rc == 0 and "2 done, 0 already done" in capsys.readouterr().err
    import os
    os.utime(good[0], ns=(os.stat(good[0]).st_atime_ns, os.stat(good[0]).st_mtime_ns + 10**9))
    rc = main(["clean", *good, "--out", str(out), "--spike-threshold", "8", "--no-progress"])
    assert rc == 0 and "2 already done" in capsys.readouterr().err        # touched, unchanged: kept
    stat = os.stat(good[0])
    m = load_mesh(good[0])
    save_mesh(good[0], m.with_vertices(m.vertices + 1e-3))               # changed: same size
    os.utime(good[0], ns=(stat.st_atime_ns, stat.st_mtime_ns))           # and the same time
    assert os.stat(good[0]).st_size == stat.st_size
    rc = main(["clean", *good, "--out", str(out), "--spike-threshold", "8", "--no-progress"])
    assert rc == 0 and "1 done, 1 already done" in capsys.readouterr().err


def test_info_errors_name_the_file(tmp_path, capsys):
    assert main(["info", str(tmp_path / "missing.obj")]) == 2
    assert "missing.obj" in capsys.readouterr().err
    (tmp_path / "scans.ply").mkdir()
    assert main(["info", str(tmp_path / "scans.ply")]) == 2
    assert "scans.ply: is a folder, not a mesh file" in capsys.readouterr().err


def test_folders_as_inputs_and_two_scans_of_one_stem(tmp_path, capsys):
    """clean / fit take folders among their inputs (their mesh files); two scans of one stem,
    whose outputs would overwrite each other, stop every batch command before any work."""
    pop = procedural_faces(2, seed=3, resolution=24)
    for i in range(2):
        save_mesh(tmp_path / "a" / f"f{i}.ply", pop.mesh(i))
        save_landmarks(tmp_path / "a" / f"f{i}.json", pop.landmarks(i))
    assert main(["clean", str(tmp_path / "a"), str(tmp_path / "a" / "f0.ply"), "--out", str(tmp_path / "c"),
                 "--no-progress"]) == 0                                   # f0 given twice: cleaned once
    assert "2 done" in capsys.readouterr().err and (tmp_path / "c" / "f1.ply").is_file()
    save_mesh(tmp_path / "b" / "f0.ply", pop.mesh(1))
    assert main(["clean", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "c2"),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'a' / 'f0.ply'} and {tmp_path / 'b' / 'f0.ply'}: two scans named 'f0'" in err
    assert not (tmp_path / "c2").exists()
    for cmd in (["clean", str(tmp_path / "a")], ["fit", str(tmp_path / "a"), "--model", "m.pt"],
                ["correspond", "--reference", str(tmp_path / "a" / "f1.ply"), "--scans", str(tmp_path / "a")],
                ["build", "--scans", str(tmp_path / "a")]):             # --landmarks that is no folder: once
        assert main([*cmd, "--landmarks", str(tmp_path / "nope"), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
        assert f"{tmp_path / 'nope'}: --landmarks: no such folder" in capsys.readouterr().err
        assert not (tmp_path / "o").exists()
    save_mesh(tmp_path / "a" / "f0.obj", pop.mesh(0))                     # same stem, another format
    assert main(["correspond", "--reference", str(tmp_path / "a" / "f1.ply"), "--scans", str(tmp_path / "a"),
                 "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    assert "two scans named 'f0'" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_info_says_how_far_landmarks_lie_off_the_surface(tmp_path, capsys):
    """``info MESH --landmarks FILE``: the landmarks' distances from the surface, and the median
    as a share of their size, the figure ``clean`` and ``correspond`` hold to 0.1."""
    pop = procedural_faces(1, seed=2, resolution=40)
    mesh, lm = pop.mesh(0), pop.landmarks(0)
    tip = lm.points[lm.names.index("nose_tip")]
    save_mesh(tmp_path / "f.ply", mesh.with_vertices(mesh.vertices - tip))
    got = {}
    for tag, k in (("mm", 1.0), ("cm", 10.0)):
        save_landmarks(tmp_path / f"{tag}.json", lm.with_points((lm.points - tip) / k))
        assert main(["info", str(tmp_path / "f.ply"), "--landmarks", str(tmp_path / f"{tag}.json")]) == 0
        got[tag] = json.loads(capsys.readouterr().out)["landmark_surface_distance"]
    assert got["mm"]["max"] < 1e-4 and got["mm"]["median_over_landmark_size"] < 1e-5     # on the mesh's vertices
    assert got["cm"]["median_over_landmark_size"] > 0.1


def test_info_describes_a_landmark_file(tmp_path, capsys):
    """``info FILE`` of a landmark file (any format, .lm3 too): count, names, extent; a file of
    vertex ids says to give it with its mesh, which then reads it."""
    pts = [[-52.5, 29.4, -36.3], [1.0, -5.0, 30.2], [-20.0, -40.0, 5.0], [20.0, -40.0, 5.0]]
    (tmp_path / "s.lm3").write_text("4 landmarks:\n" + "".join(f"p{i}\n{x} {y} {z}\n" for i, (x, y, z) in enumerate(pts)))
    assert main(["info", str(tmp_path / "s.lm3")]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["landmarks"] == 4 and got["landmark_names"] == ["p0", "p1", "p2", "p3"]
    assert got["bbox_min"] == [-52.5, -40.0, -36.3] and got["bbox_max"] == [20.0, 29.4, 30.2]
    c = np.mean(pts, 0)
    assert got["rms_distance_to_centroid"] == pytest.approx(float(np.sqrt(((np.array(pts) - c) ** 2).sum(1).mean())))
    np.save(tmp_path / "ids.npy", np.arange(5))
    assert main(["info", str(tmp_path / "ids.npy")]) == 2
    assert "ids.npy: holds vertex ids; give it with the mesh they index into: torchmorph info MESH --landmarks" in \
        capsys.readouterr().err
    pop = procedural_faces(1, seed=2, resolution=24)
    save_mesh(tmp_path / "f.ply", pop.mesh(0))
    assert main(["info", str(tmp_path / "f.ply"), "--landmarks", str(tmp_path / "ids.npy")]) == 0
    assert json.loads(capsys.readouterr().out)["landmarks"] == 5


def test_info_describes_a_model_file(tmp_path, capsys):
    import torch

    from torchmorph.io import save_model
    from torchmorph.model import fit_pca

    pop = procedural_faces(6, seed=2, resolution=24)
    t = pop.topology
    model = fit_pca(pop.vertices, t.faces, landmark_ids=torch.as_tensor(t.landmark_ids),
                    landmark_names=t.landmark_names)
    import importlib.util

    for ext in (".pt", ".npz") + ((".h5",) if importlib.util.find_spec("h5py") else ()):   # .h5: statismo's
        save_model(tmp_path / f"m{ext}", model)
        assert main(["info", str(tmp_path / f"m{ext}")]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["model"] and out["vertices"] == model.num_vertices and out["components"] == model.num_components
        assert out["faces"] == t.faces.shape[0] and out["landmark_names"] == list(t.landmark_names)
        share = model.explained_variance_ratio().cumsum(0)
        assert out["variance_explained_by_first"]["1"] == round(float(share[0]), 4)
        one_sd = (model(torch.eye(1, model.num_components)) - model.mean).square().sum(-1).mean().sqrt()
        assert abs(out["rms_vertex_displacement_first"][0] - float(one_sd)) < 1e-3     # mode 1 at +1 sd
    assert main(["info", str(tmp_path / "m.pt"), "--landmarks", "x.json"]) == 2
    assert "a model file carries its own landmarks" in capsys.readouterr().err
    # export: the mean, the modes at +-sd and samples as meshes of the model's topology
    assert main(["export", str(tmp_path / "m.npz"), "--out", str(tmp_path / "meshes"), "--modes", "2",
                 "--samples", "1", "--format", "obj"]) == 0
    assert "wrote 6 meshes" in capsys.readouterr().out
    names = sorted(p.name for p in (tmp_path / "meshes").iterdir())
    assert names == ["mean.obj", "mode_01_minus3sd.obj", "mode_01_plus3sd.obj", "mode_02_minus3sd.obj",
                     "mode_02_plus3sd.obj", "sample_000.obj"]
    plus = load_mesh(tmp_path / "meshes" / "mode_01_plus3sd.obj")
    assert torch.equal(plus.faces, t.faces) and torch.allclose(plus.vertices, model(3 * torch.eye(1, 1))[0], atol=1e-4)
    assert main(["export", str(tmp_path / "m.pt"), "--out", str(tmp_path / "m2"), "--modes", "99"]) == 2
    assert f"--modes 99: {tmp_path / 'm.pt'} has {model.num_components} components" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["export", str(tmp_path / "m.pt"), "--out", str(tmp_path / "m2"), "--sd", "0"])
    assert "--sd: must be above 0" in capsys.readouterr().err and not (tmp_path / "m2").exists()


def test_a_folder_without_scans_or_a_bad_output_fails_before_any_work(tmp_path, capsys):
    """correspond and build: a missing scans folder, or one without mesh files, is a one-line
    error naming it, and nothing is written; an output path that is a file is one too."""
    ref = tmp_path / "ref.ply"
    save_mesh(ref, procedural_faces(1, seed=1, resolution=24).mesh(0))
    (tmp_path / "empty").mkdir()
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "a.txt").write_text("not a scan")
    out = tmp_path / "out"
    (tmp_path / "afile").write_text("x")
    for scans, says in (("gone", "gone: folder of scans does not exist"),
                        ("afile", "afile: is a file, not a folder of scans"),
                        ("empty", "empty: no mesh file (.obj .ply .stl .off .wrl .abs .bnt, or one of them .gz) in this folder (it is empty)"),
                        ("notes", "notes: no mesh file (.obj .ply .stl .off .wrl .abs .bnt, or one of them .gz) in this folder (it holds only .txt)")):
        for cmd in (["correspond", "--reference", str(ref)], ["build"]):
            assert main([*cmd, "--scans", str(tmp_path / scans), "--out", str(out), "--no-progress"]) == 2
            err = capsys.readouterr().err
            assert says in err and "Traceback" not in err
            assert not out.exists()
    (tmp_path / "scans").mkdir()
    save_mesh(tmp_path / "scans" / "s.ply", procedural_faces(1, seed=1, resolution=24).mesh(0))
    save_landmarks(tmp_path / "ref.json", procedural_faces(1, seed=1, resolution=24).landmarks(0))
    out.write_text("a file")
    assert main(["correspond", "--reference", str(ref), "--scans", str(tmp_path / "scans"), "--out", str(out),
                 "--no-progress"]) == 2
    assert f"{out}: File exists" in capsys.readouterr().err


@pytest.mark.parametrize("argv, says", [
    (["correspond", "--reference", "r.ply", "--scans", "s", "--out", "o", "--threshold", "-1"],
     "argument --threshold: must be above 0, got -1"),
    (["correspond", "--reference", "r.ply", "--scans", "s", "--out", "o", "--relative-threshold", "inf"],
     "argument --relative-threshold: must be above 0, got inf"),
    (["fit", "s.ply", "--model", "m.pt", "--out", "o", "--noise-std", "0"], "argument --noise-std: must be above 0"),
    (["fit", "s.ply", "--model", "m.pt", "--out", "o", "--max-iter", "2.5"], "argument --max-iter: not an integer"),
    (["fit", "s.ply", "--model", "m.pt", "--out", "o", "--components", "0"],
     "argument --components: must be at least 1"),
    (["clean", "s.ply", "--out", "o", "--min-component-diameter", "1.5"],
     "argument --min-component-diameter: must be at most 1, got 1.5"),
    (["build", "--scans", "s", "--out", "o", "--components", "0"],
     "argument --components: must be a number of components (1, 2, ...) or a variance fraction in (0, 1), got 0"),
])
def test_options_no_scan_can_use_fail_before_any_work(tmp_path, capsys, monkeypatch, argv, says):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and says in capsys.readouterr().err and not (tmp_path / "o").exists()
    if argv[0] in ("correspond", "fit"):             # inf (no threshold) is accepted: the missing input fails
        rest = ["--threshold", "inf"] if argv[0] == "correspond" else ["--outlier-threshold", "inf"]
        assert main([*argv[:-2], *rest]) == 2
        assert "does not exist" in capsys.readouterr().err


def test_compressed_scans_go_by_their_stem_without_gz(tmp_path, capsys):
    """Scans stored gzip-compressed (``s1.ply.gz``, ``s2.obj.gz``; FRGC ships ``.abs.gz``) are found
    in a folder, find their landmark files (``s1.json``), write outputs named ``s1.npz`` and resume
    by that name; ``s1.ply`` beside ``s1.ply.gz`` is two scans of one stem."""
    import gzip

    pop = procedural_faces(3, seed=2, resolution=32)
    save_mesh(tmp_path / "ref.ply", pop.mesh(0))
    save_landmarks(tmp_path / "ref.json", pop.landmarks(0))
    scans = tmp_path / "scans"
    for i, ext in ((1, ".ply"), (2, ".obj")):
        save_mesh(tmp_path / f"s{i}{ext}", pop.mesh(i))
        (scans / f"s{i}{ext}.gz").parent.mkdir(exist_ok=True)
        (scans / f"s{i}{ext}.gz").write_bytes(gzip.compress((tmp_path / f"s{i}{ext}").read_bytes()))
        save_landmarks(scans / f"s{i}.json", pop.landmarks(i))
    base = ["correspond", "--reference", str(tmp_path / "ref.ply"), "--scans", str(scans), "--no-refine",
            "--no-progress", "--out"]
    assert main(base + [str(tmp_path / "out")]) == 0
    assert "2 done" in capsys.readouterr().err
    assert sorted(json.loads((tmp_path / "out" / "summary.json").read_text())["scans"]) == ["s1", "s2"]
    plain = tmp_path / "plain"                                # the same scans uncompressed: the same results
    for i, ext in ((1, ".ply"), (2, ".obj")):
        plain.mkdir(exist_ok=True)
        (plain / f"s{i}{ext}").write_bytes((tmp_path / f"s{i}{ext}").read_bytes())
        save_landmarks(plain / f"s{i}.json", pop.landmarks(i))
    assert main(base[:4] + [str(plain)] + base[5:] + [str(tmp_path / "out_plain")]) == 0
    for i in (1, 2):
        d, e = np.load(tmp_path / "out" / f"s{i}.npz"), np.load(tmp_path / "out_plain" / f"s{i}.npz")
        assert d["valid"].mean() > 0.5 and np.array_equal(d["points"], e["points"], equal_nan=True)
    assert main(base + [str(tmp_path / "out")]) == 0
    assert "2 already done" in capsys.readouterr().err
    (scans / "s1.ply").write_bytes((tmp_path / "s1.ply").read_bytes())
    assert main(base + [str(tmp_path / "o2")]) == 2
    assert f"{scans / 's1.ply'} and {scans / 's1.ply.gz'}: two scans named 's1'" in capsys.readouterr().err


def test_correspond_cli(tmp_path, capsys):
    pop = procedural_faces(4, seed=1, resolution=48)
    ref_dir, scans = tmp_path / "ref", tmp_path / "scans"
    save_mesh(ref_dir / "ref.ply", pop.mesh(0))
    save_landmarks(ref_dir / "ref.json", pop.landmarks(0))
    for i in (1, 2, 3):
        s = simulate_scan(pop.mesh(i), pop.landmarks(i), n_angles=128, n_heights=128, seed=i)
        k = 0.001 if i == 3 else 1.0                                    # s3 and its landmarks in metres
        save_mesh(scans / f"s{i}.ply", s.mesh.with_vertices(s.mesh.vertices * k))
        save_landmarks(scans / f"s{i}.json", s.landmarks.with_points(s.landmarks.points * k))
    save_mesh(scans / "nolm.ply", pop.mesh(1))                         # no landmark file: fails, others go on
    out = tmp_path / "out"
    rc = main(["correspond", "--reference", str(ref_dir / "ref.ply"), "--scans", str(scans), "--out", str(out),
               "--no-progress"])                                   # refinement is the default
    err = capsys.readouterr().err
    assert rc == 1 and "nolm" in err
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["scans"]) == {"s1", "s2", "s3"} and len(summary["failed"]) == 1
    # corresponded alike (a similarity), but a scan unlike the others in size is named
    assert set(summary["size_outliers"]) == {"s3"} and summary["size_outliers"]["s3"] == pytest.approx(1e-3, rel=0.2)
    assert "warning: s3 is 0.00" in err and "other units?" in err and summary["coverage_outliers"] == {}
    assert summary["scans"]["s3"]["coverage"] == pytest.approx(summary["scans"]["s1"]["coverage"], abs=0.2)
    fail = summary["failed"][0]
    assert fail["file"].endswith("nolm.ply") and fail["error"] == "MissingFileError" and "landmark" in fail["message"]
    assert "torchmorph fit --write-landmarks" in fail["message"]                 # how to get them without clicking
    assert str(scans / "nolm.*") in fail["message"]                       # where it looked
    ref_size = float((pop.mesh(0).vertices.max(0).values - pop.mesh(0).vertices.min(0).values).norm())
    assert summary["reference"]["bbox_diagonal"] == pytest.approx(ref_size, rel=1e-6)
    assert summary["reference"]["vertices"] == pop.topology.num_vertices
    d = np.load(out / "s1.npz")
    assert d["points"].shape == (pop.topology.num_vertices, 3) and d["valid"].mean() > 0.5
    m = load_mesh(out / "s1_corresponded.ply")
    assert m.num_vertices == pop.topology.num_vertices
    assert np.isfinite(m.vertices.numpy()).all()
    base = ["correspond", "--reference", str(ref_dir / "ref.ply"), "--scans", str(scans), "--out", str(out),
            "--no-progress"]
    main(base)
    assert "3 already done" in capsys.readouterr().err                  # same options: resumed
    main(base + ["--no-refine"])
    assert "3 done, 0 already done" in capsys.readouterr().err          # other options: redone
    # a summary that is not one (edited, or another tool's file): one line naming it, the file kept
    for text in ("{not json", "[1, 2]"):
        (out / "summary.json").write_text(text)
        assert main(base) == 2
        err = capsys.readouterr().err
        assert str(out / "summary.json") in err and "delete it to start over" in err
        assert (out / "summary.json").read_text() == text
    # a threshold far beyond the reference's size (mm on a reference in m?): said once, not per scan
    main(base[:-2] + [str(tmp_path / "wide"), "--threshold", "500", "--no-refine", "--no-progress"])
    err = capsys.readouterr().err
    assert err.count("threshold 500 is") == 1 and f"warning: {ref_dir / 'ref.ply'}: threshold 500 is" in err
    # an option the refinement cannot take: one line, before any work
    fresh = tmp_path / "fresh"
    assert main(base[:-2] + [str(fresh), "--localize", "inverse_tps", "--no-progress"]) == 2
    assert "--localize inverse_tps is the paper's path: add --no-refine" in capsys.readouterr().err
    assert not fresh.exists()
    # a device the machine lacks, or no device at all: one line, before any work
    missing = ["nonsense"] if torch.cuda.is_available() else ["cuda", "nonsense"]
    for device in missing:
        assert main(["correspond", "--reference", str(ref_dir / "ref.ply"), "--scans", str(scans), "--out", str(fresh),
                     "--device", device, "--no-progress"]) == 2
        assert f"--device {device}: " in capsys.readouterr().err and not fresh.exists()


def test_correspond_cli_refines_by_default():
    from torchmorph.cli import _build_parser

    base = ["correspond", "--reference", "r.ply", "--scans", "s", "--out", "o"]
    assert _build_parser().parse_args(base).refine is True
    assert _build_parser().parse_args(base + ["--refine"]).refine is True
    assert _build_parser().parse_args(base + ["--no-refine"]).refine is False


def test_fit_cli_reconstructs_scans_reports_failures_and_resumes(tmp_path, capsys):
    """A model of procedural faces (exact correspondences) fitted by ``torchmorph fit`` to a half
    scan posed by its landmarks and to a complete scan without landmarks (coarse alignment):
    the whole faces come back far closer to the truth than the mean shape is."""
    import torch

    from torchmorph.evaluate.reconstruction import cut_scan
    from torchmorph.io import save_model
    from torchmorph.model import fit_pca

    pop = procedural_faces(14, seed=3, resolution=40)
    t = pop.topology
    model = fit_pca(pop.vertices[:12], t.faces, landmark_ids=torch.as_tensor(t.landmark_ids),
                    landmark_names=t.landmark_names)
    save_model(tmp_path / "model.pt", model)
    scans, sims = tmp_path / "scans", {}
    for i in (12, 13):
        s = simulate_scan(pop.mesh(i), pop.landmarks(i), n_angles=160, n_heights=160, seed=i)
        mesh = s.mesh if i == 13 else cut_scan(s.mesh, s.true_points(pop.mesh(i)), "left_half")[0]
        save_mesh(scans / f"f{i}.ply", mesh)
        sims[i] = s
    save_landmarks(scans / "f12.json", sims[12].landmarks)             # f13 has none: coarse alignment
    (scans / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2")
    out = tmp_path / "fit"
    files = [str(p) for p in sorted(scans.glob("*.ply"))]
    rc = main(["fit", *files, "--model", str(tmp_path / "model.pt"), "--out", str(out), "--no-progress"])
    assert rc == 1 and "broken.ply" in capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scans"]["f12"]["pose"] == "landmarks" and summary["scans"]["f13"]["pose"] == "coarse_align"
    assert summary["scans"]["f12"]["coarse_pose"] is None and summary["scans"]["f13"]["coarse_pose"] == 0
    assert summary["scans"]["f12"]["warnings"] == summary["scans"]["f13"]["warnings"] == []
    assert summary["model_landmarks"] == len(t.landmark_ids)
    assert [f["file"].endswith("broken.ply") for f in summary["failed"]] == [True]
    for i in (12, 13):
        d = np.load(out / f"f{i}.npz")
        truth = pop.vertices[i]
        back = sims[i].transform.inverse().apply(torch.from_numpy(d["reconstruction"])[None])[0]
        err = (back - truth).norm(dim=-1)
        missing = truth[:, 0] > 0 if i == 12 else torch.ones(len(truth), dtype=torch.bool)
        mean_err = (model.mean - truth).norm(dim=-1)
        assert float(err[missing].mean()) < 0.2 * float(mean_err[missing].mean())
        assert d["reconstruction_stddev"].shape == (model.num_vertices,) and (d["reconstruction_stddev"] > 0).all()
        assert load_mesh(out / f"f{i}_fit.ply").num_vertices == model.num_vertices
    before = (out / "f12.npz").stat().st_mtime_ns
    rc = main(["fit", *files[1:], "--model", str(tmp_path / "model.pt"), "--out", str(out), "--no-progress"])
    assert rc == 0 and "2 already done" in capsys.readouterr().err
    assert (out / "f12.npz").stat().st_mtime_ns == before
    rc = main(["fit", *files[1:], "--model", str(tmp_path / "model.pt"), "--out", str(out), "--noise-std", "2",
               "--no-progress"])                                       # other options: fitted again
    assert rc == 0 and "2 done, 0 already done" in capsys.readouterr().err
    # --device cpu gives the same fit; a device that is not there is an error before any work
    rc = main(["fit", files[1], "--model", str(tmp_path / "model.pt"), "--out", str(tmp_path / "fit_cpu"),
               "--device", "cpu", "--noise-std", "2", "--no-progress"])
    assert rc == 0 and np.array_equal(np.load(tmp_path / "fit_cpu" / "f12.npz")["reconstruction"],
                                      np.load(out / "f12.npz")["reconstruction"])
    # the same model as a plain-NumPy .npz: the same fit
    save_model(tmp_path / "model.npz", model)
    rc = main(["fit", files[1], "--model", str(tmp_path / "model.npz"), "--out", str(tmp_path / "fit_npz"),
               "--noise-std", "2", "--no-progress"])
    assert rc == 0 and np.array_equal(np.load(tmp_path / "fit_npz" / "f12.npz")["reconstruction"],
                                      np.load(out / "f12.npz")["reconstruction"])
    rc = main(["fit", files[1], "--model", str(tmp_path / "model.pt"), "--out", str(tmp_path / "nowhere"),
               "--device", "nonsense", "--no-progress"])
    assert rc == 2 and "--device nonsense: " in capsys.readouterr().err and not (tmp_path / "nowhere").exists()
    pytest.importorskip("h5py", reason="statismo files need h5py")
    save_model(tmp_path / "model.h5", model)                           # statismo's format (float32 variances)
    rc = main(["fit", files[1], "--model", str(tmp_path / "model.h5"), "--out", str(tmp_path / "fit_h5"),
               "--noise-std", "2", "--no-progress"])
    assert rc == 0 and np.allclose(np.load(tmp_path / "fit_h5" / "f12.npz")["reconstruction"],
                                   np.load(out / "f12.npz")["reconstruction"], atol=1e-3)


def test_fit_cli_landmark_errors_name_the_file(tmp_path, capsys):
    import torch

    from torchmorph.io import save_model
    from torchmorph.model import fit_pca

    pop = procedural_faces(5, seed=4, resolution=24)
    t = pop.topology
    named = fit_pca(pop.vertices[:4], t.faces, landmark_ids=torch.as_tensor(t.landmark_ids),
                    landmark_names=t.landmark_names)
    save_model(tmp_path / "named.pt", named)
    save_model(tmp_path / "bare.pt", fit_pca(pop.vertices[:4], t.faces))
    save_mesh(tmp_path / "s" / "f.ply", pop.mesh(4))
    lm = pop.landmarks(4)
    save_landmarks(tmp_path / "s" / "f.json", lm.select(list(lm.names[:-1])))     # one landmark short
    rc = main(["fit", str(tmp_path / "s" / "f.ply"), "--model", str(tmp_path / "named.pt"), "--out",
               str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err                      # a partial set: fitted with those it names, and said so
    assert rc == 0 and "f.json: 1 of the model's 23 landmarks are not in the file" in err and repr(lm.names[-1]) in err
    rec = json.loads((tmp_path / "o" / "summary.json").read_text())["scans"]["f"]
    assert rec["landmarks_used"] == 22 and rec["pose"] == "landmarks"
    assert any("not in the file" in w for w in rec["warnings"])
    save_landmarks(tmp_path / "s" / "f.json", lm.select(list(lm.names[:2])))       # too few for a pose
    rc = main(["fit", str(tmp_path / "s" / "f.ply"), "--model", str(tmp_path / "named.pt"), "--out",
               str(tmp_path / "o3"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and "f.json: names 2 of the model's landmarks" in err and "the pose needs 3 or more" in err
    rc = main(["fit", str(tmp_path / "s" / "f.ply"), "--model", str(tmp_path / "bare.pt"), "--out",
               str(tmp_path / "o2"), "--landmarks", str(tmp_path / "s"), "--no-progress"])
    assert rc == 2 and "bare.pt" in capsys.readouterr().err and not (tmp_path / "o2").exists()


def test_correspond_fit_and_clean_name_the_landmark_file_that_is_wrong(tmp_path, capsys):
    """Landmarks in other units than their scan (metres on mm, cm on mm): the failure names the
    landmark file, not "scan landmarks"."""
    from torchmorph.io import save_model
    from torchmorph.model import fit_pca

    pop = procedural_faces(5, seed=4, resolution=24)
    t = pop.topology
    save_model(tmp_path / "named.pt", fit_pca(pop.vertices[:4], t.faces, landmark_ids=torch.as_tensor(t.landmark_ids),
                                              landmark_names=t.landmark_names))
    save_mesh(tmp_path / "ref" / "r.ply", pop.mesh(0))
    save_landmarks(tmp_path / "ref" / "r.json", pop.landmarks(0))
    s, lm = tmp_path / "s", pop.landmarks(4)
    save_mesh(s / "metres.ply", pop.mesh(4))
    save_landmarks(s / "metres.json", lm.with_points(lm.points / 1000))
    save_mesh(s / "cm.ply", pop.mesh(4))
    tip = lm.points[lm.names.index("nose_tip")]
    save_landmarks(s / "cm.json", lm.with_points(tip + (lm.points - tip) / 10))  # shrunk about a point on it
    assert main(["correspond", "--reference", str(tmp_path / "ref" / "r.ply"), "--scans", str(s), "--out",
                 str(tmp_path / "c"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert f"{s / 'metres.ply'}: LandmarkError: the landmarks of {s / 'metres.json'}: landmark " in err
    assert f"{s / 'cm.ply'}: LandmarkError: the landmarks of {s / 'cm.json'} lie off their mesh's surface" in err
    assert main(["fit", str(s / "metres.ply"), "--model", str(tmp_path / "named.pt"), "--out", str(tmp_path / "f"),
                 "--no-progress"]) == 1
    assert f"LandmarkError: the landmarks of {s / 'metres.json'} span " in capsys.readouterr().err
    assert main(["clean", str(s / "cm.ply"), "--out", str(tmp_path / "k")]) == 1
    assert f"{s / 'cm.ply'}: LandmarkError: {s / 'cm.json'}: the landmarks lie off" in capsys.readouterr().err


def test_build_cli_reports_and_leaves_out_unreadable_scans(tmp_path, capsys):
    from torchmorph.io import load_model

    pop = procedural_faces(4, seed=5, resolution=40)
    scans = tmp_path / "scans"
    for i in range(4):
        s = simulate_scan(pop.mesh(i), pop.landmarks(i), n_angles=128, n_heights=128, seed=i)
        k = 0.001 if i == 3 else 1.0                                    # f3 in metres, the others in mm
        save_mesh(scans / f"f{i}.ply", s.mesh.with_vertices(s.mesh.vertices * k))
        save_landmarks(scans / f"f{i}.json", s.landmarks.with_points(s.landmarks.points * k))
    (scans / "broken.ply").write_bytes(b"")
    save_mesh(scans / "nolm.ply", pop.mesh(0))
    s = simulate_scan(pop.mesh(1), pop.landmarks(1), n_angles=128, n_heights=128, seed=9)
    tip = s.landmarks.points[s.landmarks.names.index("nose_tip")]       # landmarks in metres on a scan in mm,
    save_mesh(scans / "shrunk.ply", s.mesh)                             # shrunk onto its nose tip: on its surface
    save_landmarks(scans / "shrunk.json", s.landmarks.with_points(tip + (s.landmarks.points - tip) / 1000))
    out = tmp_path / "model"
    assert main(["build", "--scans", str(scans), "--out", str(out), "--no-progress"]) == 0
    cap = capsys.readouterr()
    assert "skipped broken" in cap.err and "skipped nolm" in cap.err
    assert "skipped shrunk: LandmarkError: the landmarks lie off their mesh's surface" in cap.out   # cleaning said so
    m = json.loads((out / "metrics.json").read_text())
    # f3, in metres among millimetres, would be the model's first mode: left out, saying why
    assert m["scans"] == 3 and set(m["skipped"]) == {"broken", "nolm", "shrunk", "f3"}
    assert "empty" in m["skipped"]["broken"] and "landmark file" in m["skipped"]["nolm"]
    assert re.search(r"its landmarks span 0\.000\d+ times the median scan's \(other units\?", m["skipped"]["f3"])
    assert "--keep-size-outliers" in m["skipped"]["f3"] and "skipped f3: its landmarks span 0.000" in cap.out
    assert m["size_outliers"] == {} and load_model(out / "model.pt").metadata["scans"] == ["f0", "f1", "f2"]
    # kept on request: warned, with its size as given
    assert main(["build", "--scans", str(scans), "--out", str(out), "--no-progress", "--keep-size-outliers"]) == 0
    cap = capsys.readouterr()
    assert "warning: f3 is 0.00" in cap.out and "other units?" in cap.out
    m = json.loads((out / "metrics.json").read_text())
    assert m["scans"] == 4 and set(m["skipped"]) == {"broken", "nolm", "shrunk"}
    assert set(m["size_outliers"]) == {"f3"} and 0.0008 < m["size_outliers"]["f3"] < 0.0012   # warned: units
    assert m["coverage_outliers"] == {}                                 # f3 is only smaller: covered alike
    model = load_model(out / "model.pt")
    assert model.landmark_names == pop.topology.landmark_names
    assert model.metadata["scans"] == [f"f{i}" for i in range(4)]
    for p in scans.glob("f[0-2].*"):
        p.unlink()
    assert main(["build", "--scans", str(scans), "--out", str(tmp_path / "m2"), "--no-progress"]) == 2
    assert "scans: a model needs at least 3 readable scans with landmark files, found 2 of 4" in capsys.readouterr().err


def test_build_matches_landmarks_by_name_whatever_their_order_in_the_files(tmp_path, capsys):
    """The same scans with their landmark files in another order each (and one with an extra
    landmark) build the same model: rows are matched by name, not by position in the file."""
    import torch

    from torchmorph import Landmarks
    from torchmorph.io import load_model

    pop = procedural_faces(3, seed=6, resolution=40)
    sims = [simulate_scan(pop.mesh(i), pop.landmarks(i), n_angles=128, n_heights=128, seed=i) for i in range(3)]
    g = torch.Generator().manual_seed(0)
    for tag, shuffle in (("ordered", False), ("shuffled", True)):
        d = tmp_path / tag
        for i, s in enumerate(sims):
            lm = s.landmarks
            if shuffle:
                lm = lm.select(list(torch.randperm(len(lm), generator=g).tolist()))
                if i == 1:
                    lm = Landmarks(torch.cat([lm.points, lm.points[:1] + 1.0]), lm.names + ("extra",))
            save_mesh(d / f"f{i}.ply", s.mesh)
            save_landmarks(d / f"f{i}.json", lm)
        assert main(["build", "--scans", str(d), "--out", str(tmp_path / f"m_{tag}"), "--no-progress"]) == 0
    assert "landmark left out: 'extra' is not on f0, f2 (on 1 of 3 scans)" in capsys.readouterr().out
    a, b = load_model(tmp_path / "m_ordered" / "model.pt"), load_model(tmp_path / "m_shuffled" / "model.pt")
    assert a.num_components == b.num_components and torch.allclose(a.mean, b.mean, atol=1e-4)
    assert set(a.landmark_names) == set(b.landmark_names)
    assert all(int(a.landmark_ids[a.landmark_names.index(n)]) == int(b.landmark_ids[i])
               for i, n in enumerate(b.landmark_names))


@pytest.mark.filterwarnings("ignore:missing-data PCA stopped")   # 4 scans: imputation may not settle
def test_build_corresponds_each_scan_with_the_landmarks_it_has(tmp_path, capsys):
    """Landmark files that each lack some landmarks (occluded, not clicked): every scan is
    corresponded with the reference's landmarks it has, so a scan with all of them is corresponded
    exactly as in a build where no file lacks any (before, a name missing on one scan was left out
    for all), and a short scan exactly as ``correspond`` with the reference's of its names."""
    from torchmorph.correspond import RefineConfig, correspond
    from torchmorph.io import load_model

    pop = procedural_faces(4, seed=3, resolution=40)
    full, short = tmp_path / "full", tmp_path / "short"
    sims = write_scan_folder(full, pop, range(4))
    names = sims[0].landmarks.names
    lacks = {"f1": ["nose_tip"], "f2": ["chin", "left_ear"]}                  # in the reference's order
    for i, s in enumerate(sims):
        keep = [n for n in names if n not in lacks.get(f"f{i}", [])]
        save_mesh(short / f"f{i}.ply", s.mesh)
        save_landmarks(short / f"f{i}.json", s.landmarks.select(keep[::-1] if i in (1, 2) else keep))  # another order
    for d in (full, short):
        for run in range(2):                                     # the second reuses every stage
            assert main(["build", "--scans", str(d), "--out", str(tmp_path / f"m_{d.name}"), "--reference", "f0",
                         "--no-progress"]) == 0
            out, err = capsys.readouterr()
            metrics = json.loads((tmp_path / f"m_{d.name}" / "metrics.json").read_text())
            assert metrics["landmarks_missing"] == ({} if d == full else lacks) and metrics["skipped"] == {}
            if d == short:
                assert "landmark not on every scan: 'nose_tip' is not on f1 (on 3 of 4 scans); they are corresponded " \
                       "without it" in out
                assert ("warning: f2: its landmarks: 2 of the reference's 23 landmarks are not in the file; "
                        "corresponded with the other 21: missing ['chin', 'left_ear']") in err
    m_full, m_short = tmp_path / "m_full", tmp_path / "m_short"
    for name in ("f0", "f3"):                                    # all landmarks: as if no file lacked any
        a, b = np.load(m_full / "correspondence" / f"{name}.npz"), np.load(m_short / "correspondence" / f"{name}.npz")
        assert np.array_equal(a["valid"], b["valid"]) and np.array_equal(a["points"], b["points"], equal_nan=True)
    a, b = np.load(m_full / "correspondence" / "f2.npz"), np.load(m_short / "correspondence" / "f2.npz")
    assert not np.array_equal(a["points"], b["points"], equal_nan=True) and b["landmark_residuals"].shape == (21,)
    # the short scan: correspond() with the reference's landmarks of its names, on the cleaned scans
    ref = load_mesh(m_short / "cleaned" / "f0.ply")
    ref_lm = Landmarks(torch.from_numpy(np.load(m_short / "cleaned" / "f0_landmarks.npy")).float(), names)
    have = [n for n in names if n not in lacks["f2"]]            # the cache holds them in the build's order
    scan_lm = Landmarks(torch.from_numpy(np.load(m_short / "cleaned" / "f2_landmarks.npy")).float(), tuple(have))
    c = correspond(ref, ref_lm.select(have), load_mesh(m_short / "cleaned" / "f2.ply"), scan_lm.select(have),
                   relative_threshold=0.02, target="surface", refine=RefineConfig(seed=0))
    assert torch.equal(c.valid, torch.from_numpy(b["valid"]))
    assert torch.allclose(c.points[c.valid], torch.from_numpy(b["points"])[c.valid], atol=1e-5)
    # the model keeps all the reference's landmarks
    assert set(load_model(m_short / "model.pt").landmark_names) == set(names)
    # control points by name, some of them not on the reference (left out) or on a scan (it goes without)
    pick = ["nose_tip", "chin", *names[10:18]]
    assert main(["build", "--scans", str(short), "--out", str(tmp_path / "m_pick"), "--reference", "f1",
                 "--control-points", ",".join(pick), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "control points not on the reference f1, left out: ['nose_tip']" in out
    metrics = json.loads((tmp_path / "m_pick" / "metrics.json").read_text())
    assert metrics["landmarks_missing"] == {"f2": ["chin"]} and metrics["skipped"] == {}
    assert np.load(tmp_path / "m_pick" / "correspondence" / "f3.npz")["landmark_residuals"].shape == (9,)
    assert np.load(tmp_path / "m_pick" / "correspondence" / "f2.npz")["landmark_residuals"].shape == (8,)
    assert set(load_model(tmp_path / "m_pick" / "model.pt").landmark_names) == set(names) - {"nose_tip"}


@pytest.mark.filterwarnings("ignore:missing-data PCA stopped")   # 4 scans: imputation may not settle
def test_build_takes_landmark_files_without_a_name_on_every_scan(tmp_path, capsys):
    """No landmark is on every scan (each file lacks a different third): the scans are compared
    pair by pair and each corresponded with the reference's landmarks it has; a scan holding 4
    of them is left out, saying so (before, the build stopped: no name on every scan). The
    reference rule picks among the scans whose landmarks the others share most: the paper's rule
    alone would take the 4-landmark scan, the smallest, and every other scan would fail against it."""
    pop = procedural_faces(5, seed=8, resolution=40)
    d = tmp_path / "scans"
    sims = write_scan_folder(d, pop, range(5))
    names = sims[0].landmarks.names
    thirds = {"f1": names[:8], "f2": names[8:16], "f3": names[16:]}
    for i in range(1, 4):
        save_landmarks(d / f"f{i}.json", sims[i].landmarks.select([n for n in names if n not in thirds[f"f{i}"]]))
    small = simulate_scan(pop.mesh(4), pop.landmarks(4), n_angles=90, n_heights=128, seed=4)
    save_mesh(d / "f4.ply", small.mesh)
    save_landmarks(d / "f4.json", small.landmarks.select(list(names[:4])))
    assert small.mesh.num_vertices < min(s.mesh.num_vertices for s in sims[:4])
    assert main(["build", "--scans", str(d), "--out", str(tmp_path / "m"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert ("reference rule 'fewest_vertices' among the 1 of 5 scans whose landmarks the others share most (at least "
            "90% of the best)") in out
    metrics = json.loads((tmp_path / "m" / "metrics.json").read_text())
    assert metrics["reference"] == "f0" and metrics["scans"] == 4 and set(metrics["skipped"]) == {"f4"}
    assert "its landmarks: lacks the reference's landmarks (named landmarks are matched by name): it names 4" \
        in metrics["skipped"]["f4"] and "skipped f4: LandmarkError: its landmarks: lacks" in out
    assert metrics["landmarks_missing"] == {k: list(v) for k, v in thirds.items()}
    assert min(metrics["coverage_per_scan"]) > 0.9
    # given as the reference, the 4-landmark scan stops the build, naming it; a stem without a landmark file too
    assert main(["build", "--scans", str(d), "--out", str(tmp_path / "m4"), "--reference", "f4", "--no-progress"]) == 2
    assert "f4 (the reference) has 4 landmarks; the thin-plate spline needs 5 or more" in capsys.readouterr().err
    (d / "f3.json").unlink()
    assert main(["build", "--scans", str(d), "--out", str(tmp_path / "m5"), "--reference", "f3", "--no-progress"]) == 2
    assert "f3: --reference: not among the 4 scans with landmark files in" in capsys.readouterr().err


@pytest.mark.filterwarnings("ignore:missing-data PCA stopped")   # 4 scans: imputation may not settle
def test_build_lists_suspect_landmarks_also_when_resumed(tmp_path, capsys):
    """A scan whose landmark file swaps a left / right pair: ``build`` names it on stderr and in
    ``metrics.json``, and again when it reuses that correspondence."""
    from torchmorph import Landmarks

    pop = procedural_faces(4, seed=2, resolution=40)
    d = tmp_path / "scans"
    for i, s in enumerate(write_scan_folder(d, pop, range(4))):
        if i == 2:
            lm = s.landmarks
            a, b = lm.names.index("right_eye_outer"), lm.names.index("left_eye_outer")
            pts = lm.points.clone()
            pts[[a, b]] = pts[[b, a]]
            save_landmarks(d / "f2.json", Landmarks(pts, lm.names))
    for run in range(3):                                              # the later runs reuse every stage
        assert main(["build", "--scans", str(d), "--out", str(tmp_path / "m"), "--reference", "f0",
                     "--no-progress"]) == 0
        err = capsys.readouterr().err
        assert "warning: f2: scan landmarks: 2 lie far" in err and "fit once exchanged" in err
        metrics = json.loads((tmp_path / "m" / "metrics.json").read_text())
        assert metrics["reference"] == "f0"            # the first scan by name (index 0 was once taken for None)
        assert metrics["suspect_landmarks"] == {"f2": ["right_eye_outer", "left_eye_outer"]}
        if run == 1:                                   # a file from before residuals were saved: checked all the same
            f = tmp_path / "m" / "correspondence" / "f2.npz"
            arrays = dict(np.load(f))
            del arrays["landmark_residuals"]
            np.savez(f, **arrays)


def test_match_landmarks_rules():
    import torch

    from torchmorph import Landmarks
    from torchmorph.errors import LandmarkError
    from torchmorph.workflow import landmark_lines, match_landmarks, reference_candidates, shared_rows

    p = torch.arange(18.0).reshape(6, 3)
    a = Landmarks(p, ("a", "b", "c", "d", "e", "f"))
    b = Landmarks(p.flip(0), ("f", "e", "d", "c", "b", "a"))
    got = match_landmarks(["x", "y"], [a, b])
    assert torch.equal(got[1].points, p) and got[1].names == a.names
    # each scan keeps its own names, in one order (the first scan's, then the names others add);
    # the scans are compared on the names on all of them
    q = torch.arange(24.0).reshape(8, 3)
    x, y = Landmarks(q[:6], tuple("abcdef")), Landmarks(q[:7].flip(0), tuple("gfedcba"))
    z = Landmarks(q[[6, 1, 0, 2, 3, 4, 7]], tuple("gbacdeh"))
    got = match_landmarks(list("xyz"), [x, y, z])
    assert [lm.names for lm in got] == [tuple("abcdef"), tuple("abcdefg"), tuple("abcdegh")]
    assert torch.equal(got[1].points, q[:7]) and torch.equal(got[2].points, q[[0, 1, 2, 3, 4, 6, 7]])
    x_on_z, z_on_x = shared_rows(got[0], got[2])                  # compared on the names both have, z's order
    assert torch.equal(x_on_z, q[:5]) and torch.equal(z_on_x, q[:5])
    assert [r.shape[0] for r in shared_rows(got[2], got[1])] == [6, 6]
    lines = landmark_lines(list("xyz"), got, 1)     # one line per name not on every scan, naming the scans without it
    assert lines == ["landmark not on every scan: 'f' is not on z (on 2 of 3 scans); they are corresponded without it",
                     "landmark not on every scan: 'g' is not on x (on 2 of 3 scans); they are corresponded without it",
                     "landmark left out: 'h' is not on x, y (on 1 of 3 scans), the reference y among them (a "
                     "reference with it: --reference STEM)"]
    # the reference rules pick among the scans whose landmarks the others share most
    assert reference_candidates(got) == [0, 1, 2]              # the others share 11, 12, 11 of x's, y's, z's
    extra = Landmarks(torch.cat([q[:7], q[:1] + 1]), tuple("abcdefgz"))
    assert reference_candidates([y, y, extra]) == [0, 1, 2]    # a name no other scan has gains nothing
    assert reference_candidates([y, y, y, y.select(list("abcd"))]) == [0, 1, 2]
    assert reference_candidates([Landmarks(q), Landmarks(q)]) == [0, 1]
    many = match_landmarks(list("stuvw"), [a.select(["a", "b", "c", "d", "e"])] * 4 + [a])
    assert landmark_lines(list("stuvw"), many, 0) == [
        "landmark left out: 'f' is not on s, t, u and 1 more (on 1 of 5 scans), the reference s among them (a reference "
        "with it: --reference STEM)"]
    with pytest.raises(LandmarkError, match="y has 5 landmarks, x has 6"):
        match_landmarks(["x", "y"], [Landmarks(p), Landmarks(p[:5])])
    assert match_landmarks(["x", "y", "z"], [a, Landmarks(p), a])[1].names is None      # mixed: by order
    with pytest.raises(LandmarkError, match="z names its landmarks otherwise than x .*y's are unnamed"):
        match_landmarks(["x", "y", "z"], [a, Landmarks(p), b])        # b's order differs: rows would not match


def test_correspond_cli_matches_landmarks_by_name(tmp_path, capsys):
    import torch

    from torchmorph import Landmarks

    pop = procedural_faces(2, seed=1, resolution=40)
    save_mesh(tmp_path / "ref" / "ref.ply", pop.mesh(0))
    save_landmarks(tmp_path / "ref" / "ref.json", pop.landmarks(0))
    lm = pop.landmarks(1)
    scans = tmp_path / "scans"
    for stem in ("shuffled", "ordered", "short", "few", "swapped", "collinear"):
        save_mesh(scans / f"{stem}.ply", pop.mesh(1))
    line = lm.points[:1] + torch.linspace(0, 1, len(lm), dtype=lm.points.dtype)[:, None] * (lm.points[1] - lm.points[0])
    save_landmarks(scans / "collinear.json", lm.with_points(line))
    pts = lm.points.clone()
    i, j = lm.names.index("right_eye_outer"), lm.names.index("left_eye_outer")
    pts[[i, j]] = pts[[j, i]]
    save_landmarks(scans / "swapped.json", Landmarks(pts, lm.names))         # an annotation error
    shuffled = lm.select(list(reversed(lm.names)))
    save_landmarks(scans / "shuffled.json", Landmarks(torch.cat([shuffled.points, shuffled.points[:1]]),
                                                      shuffled.names + ("extra",)))
    save_landmarks(scans / "ordered.json", lm)
    save_landmarks(scans / "short.json", lm.select(list(lm.names[1:])))      # one not visible: the other 22
    save_landmarks(scans / "few.json", lm.select(list(lm.names[:4])))         # too few for a thin-plate spline
    out = tmp_path / "out"
    rc = main(["correspond", "--reference", str(tmp_path / "ref" / "ref.ply"), "--scans", str(scans), "--out",
               str(out), "--no-refine", "--no-progress"])
    assert rc == 1
    err = capsys.readouterr().err
    assert (f"warning: {scans / 'short.ply'}: {scans / 'short.json'}: 1 of the reference's {len(lm)} landmarks are not "
            f"in the file; corresponded with the other {len(lm) - 1}: missing [{lm.names[0]!r}]") in err
    assert "few.json: lacks the reference's landmarks (named landmarks are matched by name): it names 4 of them" in err
    # the short file's scan is corresponded as with a reference of those 22 landmarks alone
    save_landmarks(tmp_path / "ref" / "ref22.json", pop.landmarks(0).select(list(lm.names[1:])))
    (tmp_path / "one").mkdir()
    for f in ("ordered.ply", "ordered.json"):
        (tmp_path / "one" / f).write_bytes((scans / f).read_bytes())
    assert main(["correspond", "--reference", str(tmp_path / "ref" / "ref.ply"), "--reference-landmarks",
                 str(tmp_path / "ref" / "ref22.json"), "--scans", str(tmp_path / "one"), "--out", str(tmp_path / "out22"),
                 "--no-refine", "--no-progress"]) == 0
    capsys.readouterr()
    short, as22 = np.load(out / "short.npz"), np.load(tmp_path / "out22" / "ordered.npz")
    assert short["landmark_residuals"].shape == (len(lm) - 1,)
    assert np.array_equal(short["valid"], as22["valid"]) and np.array_equal(short["points"], as22["points"], equal_nan=True)
    assert f"{scans / 'collinear.json'}: the {len(lm)} points lie on a line" in err
    a, b = np.load(out / "ordered.npz"), np.load(out / "shuffled.npz")
    assert np.array_equal(a["valid"], b["valid"]) and np.allclose(a["points"][a["valid"]], b["points"][b["valid"]])
    # the swapped pair: named on stderr with its file, and in the summary; the others clean
    # (and, once all are done, as the scan that covers far less of the reference than the others)
    assert f"warning: {scans / 'swapped.ply'}: scan landmarks: 2 lie far" in err and err.count("warning:") == 3
    assert "warning: swapped covers 0." in err
    whole = json.loads((out / "summary.json").read_text())
    assert set(whole["coverage_outliers"]) == {"swapped"} and whole["size_outliers"] == {}
    summary = whole["scans"]
    assert summary["swapped"]["suspect_landmarks"] == ["right_eye_outer", "left_eye_outer"]
    assert summary["swapped"]["swapped_landmarks"] == [["right_eye_outer", "left_eye_outer"]]
    assert summary["ordered"]["suspect_landmarks"] == summary["shuffled"]["suspect_landmarks"] == []
    assert summary["short"]["landmarks_missing"] == [lm.names[0]] and summary["ordered"]["landmarks_missing"] == []
    assert np.load(out / "swapped.npz")["landmark_residuals"].shape == (len(lm.names),)
    # a reference with too few landmarks fails every scan alike: said once, before any work
    ref_lm = tmp_path / "ref" / "four.json"
    save_landmarks(ref_lm, pop.landmarks(0).select(list(lm.names[:4])))
    rc = main(["correspond", "--reference", str(tmp_path / "ref" / "ref.ply"), "--reference-landmarks", str(ref_lm),
               "--scans", str(scans), "--out", str(tmp_path / "out4"), "--no-progress"])
    assert rc == 2 and not (tmp_path / "out4").exists()
    assert f"{ref_lm}: correspondence needs at least 5 reference landmarks" in capsys.readouterr().err


def test_unit_outliers_are_scans_whose_landmarks_span_other_sizes():
    from torchmorph.structures import Landmarks
    from torchmorph.align import landmark_size
    from torchmorph.workflow import UNIT_FACTOR, unit_outliers

    base = torch.randn(23, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 40
    sizes = {"a": 1.0, "b": 1.1, "c": 0.9, "d": 1.05, "e": 0.95, "child": 0.6, "metres": 1e-3, "cm": 0.1,
             "inch": 1 / 2.54}
    lms = [Landmarks(base * k + torch.tensor([5.0, -3.0, 100.0]) * k) for k in sizes.values()]
    got = unit_outliers(list(sizes), lms)
    assert set(got) == {"metres", "cm", "inch"}                       # the median span is c's
    assert got["metres"] == pytest.approx(1e-3 / 0.9) and got["inch"] == pytest.approx(1 / 2.54 / 0.9)
    assert 1 / UNIT_FACTOR < 0.6 / 0.9 and unit_outliers(["a", "metres"], lms[:1] + lms[6:7]) == {}   # no median of 2
    # named sets that differ: each scan against the one with the most landmarks, on the names both
    # have; a scan holding only the landmarks of one side of the face spans less, but is in mm
    names = tuple(f"p{k}" for k in range(23))
    side = [k for k in range(23) if base[k, 0] < 0]
    named = [Landmarks(lm.points, names) for lm in lms]
    named[1] = named[1].select([names[k] for k in side])                 # "b": one side, in mm
    named[6] = named[6].select([names[k] for k in side])                 # "metres": one side, in m
    spread = landmark_size(named[1].points.double()) / landmark_size(lms[1].points.double())
    assert spread < 1 / 1.1 and len(side) >= 5                          # alone, its span would look smaller
    got = unit_outliers(list(sizes), named)
    assert set(got) == {"metres", "cm", "inch"} and got["metres"] == pytest.approx(1e-3 / 0.9)
    named[3] = named[3].select(list(names[:4]))                          # "d": 4 shared, not judged
    got = unit_outliers(list(sizes), named[:3] + [named[3].with_points(named[3].points * 1e-3)] + named[4:])
    assert "d" not in got and {"metres", "cm"} <= set(got)             # (the median is of the 8 judged)


def test_build_leaves_out_a_mirrored_scan_even_the_one_that_would_be_the_reference(tmp_path, capsys):
    """A scan mirrored with its landmarks, with the fewest vertices (the paper's reference rule
    would pick it, and every other scan would then fail as mirrored against it), is left out of
    build before the reference is chosen, saying why; ``correspond`` onto it as the reference
    fails the others and asks whether the reference is mirrored; mirrored_scans names the
    smaller side whichever scan it starts from."""
    from torchmorph.workflow import mirrored_scans

    pop = procedural_faces(5, seed=6, resolution=40)
    flip = torch.tensor([-1.0, 1.0, 1.0])
    scans = tmp_path / "scans"
    for i in range(5):
        s = simulate_scan(pop.mesh(i), pop.landmarks(i), n_angles=90 if i == 0 else 128, n_heights=128, seed=i)
        m, lm = s.mesh, s.landmarks
        if i == 0:                                                      # the smallest, and mirrored
            m, lm = Mesh(m.vertices * flip, m.faces.flip(-1)), lm.with_points(lm.points * flip)
        save_mesh(scans / f"f{i}.ply", m)
        save_landmarks(scans / f"f{i}.json", lm)
    out = tmp_path / "model"
    assert main(["build", "--scans", str(scans), "--out", str(out), "--no-progress"]) == 0
    cap = capsys.readouterr()
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["skipped"]) == {"f0"} and "mirror image of the other scans'" in m["skipped"]["f0"]
    assert "skipped f0: its landmarks are a mirror image" in cap.out and m["scans"] == 4 and m["reference"] != "f0"
    assert main(["correspond", "--reference", str(scans / "f0.ply"), "--scans", str(scans), "--out",
                 str(tmp_path / "corr"), "--no-progress"]) == 1                # onto the mirrored one: said so
    err = capsys.readouterr().err
    assert "warning: 4 of 5 scans fit a mirror image of the reference: is the reference" in err and "f0.ply" in err
    lms = [pop.landmarks(i) for i in range(5)]
    lms[0] = lms[0].with_points(lms[0].points * flip)
    for order in (range(5), [1, 0, 2, 3, 4]):
        got = mirrored_scans([f"f{i}" for i in order], [lms[i] for i in order])
        assert set(got) == {"f0"} and got["f0"] < 0.5
    assert mirrored_scans(["a", "b"], lms[:2]) == {} and mirrored_scans(["a", "b", "c"], lms[1:4]) == {}
    # files that each lack some landmarks: compared on the names both scans have
    names = lms[0].names
    partial = [lm.select([n for k, n in enumerate(names) if (k + i) % 4]) for i, lm in enumerate(lms)]
    for order in (range(5), [1, 0, 2, 3, 4]):
        got = mirrored_scans([f"f{i}" for i in order], [partial[i] for i in order])
        assert set(got) == {"f0"} and got["f0"] < 0.5


@pytest.mark.filterwarnings("ignore:missing-data PCA stopped")   # 4 scans: imputation may not settle
def test_build_keeps_the_reference_given_when_scans_before_it_are_left_out(tmp_path, capsys):
    """``--reference f3`` is f3 even where a scan before it is left out (the index of the input
    used to point at the next scan then); a reference given that is itself left out stops the
    build, saying why, instead of another scan taking its place."""
    from torchmorph.errors import TorchmorphError
    from torchmorph.workflow import BuildOptions, build_model

    pop = procedural_faces(5, seed=9, resolution=40)
    d = tmp_path / "scans"
    sims = write_scan_folder(d, pop, range(5))
    flip = torch.tensor([-1.0, 1.0, 1.0])
    m, lm = sims[1].mesh, sims[1].landmarks                            # f1 mirrored: left out before the reference
    save_mesh(d / "f1.ply", Mesh(m.vertices * flip, m.faces.flip(-1)))
    save_landmarks(d / "f1.json", lm.with_points(lm.points * flip))
    assert main(["build", "--scans", str(d), "--out", str(tmp_path / "m"), "--reference", "f3", "--no-progress"]) == 0
    out = capsys.readouterr().out
    metrics = json.loads((tmp_path / "m" / "metrics.json").read_text())
    assert metrics["reference"] == "f3" and set(metrics["skipped"]) == {"f1"} and "reference: f3 (" in out
    assert main(["build", "--scans", str(d), "--out", str(tmp_path / "m1"), "--reference", "f1", "--no-progress"]) != 0
    err = capsys.readouterr().err
    assert "the reference f1 was left out of the build (its landmarks are a mirror image" in err
    assert not (tmp_path / "m1" / "model.pt").exists()
    scans = [load_mesh(d / f"f{i}.ply") for i in range(5)]
    lms = [load_landmarks(d / f"f{i}.json") for i in range(5)]
    for bad, says in ((7, "reference index 7 out of range for 5 scans"), ("f9", "'f9' is neither a rule"),
                      (None, "reference None: a rule")):
        with pytest.raises(ValueError, match=re.escape(says)):
            build_model([f"f{i}" for i in range(5)], scans, lms, tmp_path / "x", BuildOptions(reference=bad))
    with pytest.raises(ValueError, match=re.escape("'medoid' is both a rule and a scan's name: rename that scan's "
                                                   "file, or give the scan by its index (2)")):
        build_model(["f0", "f1", "medoid", "f3", "f4"], scans, lms, tmp_path / "x", BuildOptions(reference="medoid"))
    assert not (tmp_path / "x").exists()                                 # before any work
    (d / "f4.ply").rename(d / "medoid.ply")
    (d / "f4.json").rename(d / "medoid.json")
    assert main(["build", "--scans", str(d), "--out", str(tmp_path / "x"), "--reference", "medoid"]) == 2
    assert f"--reference medoid: both a rule and the name of the scan {d / 'medoid.ply'}; rename that file" in \
        capsys.readouterr().err and not (tmp_path / "x").exists()
    with pytest.raises(TorchmorphError, match=re.escape("a model needs at least 3 scans; 2 of 4 given are left after "
                                                        "cleaning and the checks of units and mirroring (left out: "
                                                        "f3, f1; the reasons are above)")):
        build_model(["f0", "f1", "f2"], scans[:3], lms[:3], tmp_path / "y", skipped={"f3": "unreadable"},
                    log=lambda *a: None, progress=False)


def test_build_passes_over_a_partial_scan_as_the_reference(tmp_path, capsys):
    """The paper's rule takes the scan with the fewest vertices, which a partial scan (its
    forehead missing, its landmarks all there) has: its surface would be the model's. build
    passes over it, saying so, and keeps it in the model; --reference takes it anyway."""
    from torchmorph.workflow import REFERENCE_SURFACE_SHARE, surface_area, surface_share

    pop = procedural_faces(5, seed=9, resolution=40)
    d = tmp_path / "scans"
    sims = write_scan_folder(d, pop, range(5))
    v, f = sims[2].mesh.vertices, sims[2].mesh.faces
    cut = Mesh(v, f[(v[f][:, :, 1] < 40).all(1)])                       # the forehead above the brows gone
    save_mesh(d / "f2.ply", cut)
    others = [(surface_area(s.mesh), s.landmarks) for j, s in enumerate(sims) if j != 2]
    share = surface_share(surface_area(cut), sims[2].landmarks, others)
    assert 0.7 < share < REFERENCE_SURFACE_SHARE <= surface_share(surface_area(sims[2].mesh), sims[2].landmarks, others)
    lm = sims[0].landmarks                                               # sizes are relative: units do not matter
    assert surface_share(surface_area(sims[0].mesh) * 1e6, lm.with_points(lm.points * 1e3),
                         [(surface_area(sims[0].mesh), lm)]) == pytest.approx(1.0, rel=1e-6)
    assert main(["build", "--scans", str(d), "--out", str(tmp_path / "m"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    metrics = json.loads((tmp_path / "m" / "metrics.json").read_text())
    fewest = min(range(5), key=lambda i: load_mesh(tmp_path / "m" / "cleaned" / f"f{i}.ply").num_vertices)
    assert fewest == 2 and metrics["reference"] != "f2" and metrics["scans"] == 5 and not metrics["skipped"]
    assert list(metrics["reference_passed_over"]) == ["f2"] and metrics["reference_passed_over"]["f2"] < 0.85
    assert "reference rule 'fewest_vertices' passed over f2 (its surface 0." in out and "partial model" in out
    assert main(["build", "--scans", str(d), "--out", str(tmp_path / "m2"), "--reference", "f2", "--no-progress"]) == 0
    given = json.loads((tmp_path / "m2" / "metrics.json").read_text())
    assert given["reference"] == "f2" and given["reference_passed_over"] == {}


def test_build_crops_its_scans_as_clean_does(tmp_path, capsys):
    """build --crop-radius R --crop-center nose_tip keeps each scan within R of its nose tip (as
    clean does); a radius without a centre, or with --no-clean, is an error before any work."""
    pop = procedural_faces(4, seed=9, resolution=40)
    d = tmp_path / "scans"
    sims = write_scan_folder(d, pop, range(4))
    argv = ["build", "--scans", str(d), "--out", str(tmp_path / "m"), "--no-progress"]
    assert main(argv + ["--crop-radius", "110", "--crop-center", "nose_tip"]) == 0
    for i, s in enumerate(sims):
        tip = s.landmarks.points[s.landmarks.names.index("nose_tip")]
        kept = load_mesh(tmp_path / "m" / "cleaned" / f"f{i}.ply").vertices
        far = (s.mesh.vertices - tip).norm(dim=-1) > 110
        assert far.any() and float((kept - tip).norm(dim=-1).max()) <= 110 + 1e-3          # cropped, and only that
    capsys.readouterr()
    for extra, says in ((["--crop-radius", "110"], "--crop-radius and --crop-center go together"),
                        (["--crop-center", "nose_tip"], "--crop-radius and --crop-center go together"),
                        (["--crop-radius", "110", "--crop-center", "nose_tip", "--no-clean"],
                         "--crop-radius crops as the scans are cleaned")):
        out = tmp_path / "x"
        assert main(argv[:4] + [str(out), "--no-progress"] + extra) == 2
        assert says in capsys.readouterr().err and not out.exists()
    assert main(["clean", str(d / "f0.ply"), "--out", str(tmp_path / "c"), "--crop-radius", "50"]) == 2
    assert "--crop-radius and --crop-center go together" in capsys.readouterr().err and not (tmp_path / "c").exists()
    from torchmorph.clean import clean_mesh
    with pytest.raises(ValueError, match="crop_radius needs crop_center"):
        clean_mesh(sims[0].mesh, sims[0].landmarks, crop_radius=50.0)


def test_size_outliers_flag_scans_in_other_units():
    from torchmorph.workflow import size_outliers

    # scan -> reference scales: a scan in metres among millimetres has a scale near 1000
    got = size_outliers(["a", "b", "c", "metres", "half"], [1.0, 1.1, 0.93, 1000.0, 2.0])
    assert set(got) == {"metres", "half"}
    assert abs(got["metres"] - 1.1 / 1000) < 1e-9 and abs(got["half"] - 1.1 / 2) < 1e-9     # median 1.1
    assert size_outliers(["a", "b"], [1.0, 1.2]) == {}


def test_coverage_outliers_flag_scans_that_cover_little_of_the_reference():
    from torchmorph.workflow import COVERAGE_OUTLIER_FRACTION, coverage_outliers

    cov = [0.95, 0.9, 0.97, 0.25, 0.6]                 # median 0.9: 0.25 is flagged, 0.6 (2/3) is not
    assert COVERAGE_OUTLIER_FRACTION == 0.6
    assert coverage_outliers(list("abcde"), cov) == {"d": pytest.approx(0.25 / 0.9)}
    assert coverage_outliers(list("abcde"), cov, fraction=0.7) == {"d": pytest.approx(0.25 / 0.9),
                                                                   "e": pytest.approx(0.6 / 0.9)}
    assert coverage_outliers(["a", "b"], [0.9, 0.1]) == {}                   # fewer than 3: no median to speak of


@pytest.mark.filterwarnings("ignore:missing-data PCA stopped")   # 3 scans: imputation may not settle
def test_build_reuses_a_stage_only_for_the_same_inputs_and_options(tmp_path):
    """A rerun reuses cleaned scans and correspondences; other options redo the correspondence
    (not the cleaning); a changed scan is cleaned and corresponded again, the others are not."""
    pop = procedural_faces(3, seed=7, resolution=40)
    scans = tmp_path / "scans"
    write_scan_folder(scans, pop, range(3))
    out = tmp_path / "model"
    args = ["build", "--scans", str(scans), "--out", str(out), "--no-progress"]

    def stamps():
        return {p.relative_to(out).as_posix(): p.stat().st_mtime_ns
                for d in ("cleaned", "correspondence") for p in (out / d).iterdir()}

    assert main(args) == 0
    first = stamps()
    assert main(args) == 0
    assert stamps() == first                                          # same inputs and options: all reused
    assert main(args + ["--device", "cpu"]) == 0
    assert stamps() == first                                          # the device is not an input: reused
    assert main(["build", "--scans", str(scans), "--out", str(tmp_path / "no"), "--device", "nonsense",
                 "--no-progress"]) == 2 and not (tmp_path / "no").exists()      # refused before any work
    assert main(args + ["--no-refine"]) == 0
    second = stamps()
    assert all(second[k] == first[k] for k in first if k.startswith("cleaned/"))
    assert all(second[k] != first[k] for k in first if k.startswith("correspondence/"))
    s = simulate_scan(pop.mesh(2), pop.landmarks(2), n_angles=120, n_heights=120, seed=2)   # f2 rescanned
    save_mesh(scans / "f2.ply", s.mesh)
    save_landmarks(scans / "f2.json", s.landmarks)
    assert main(args + ["--no-refine"]) == 0
    third = stamps()
    assert third["cleaned/f2.ply"] != second["cleaned/f2.ply"]
    assert third["cleaned/f0.ply"] == second["cleaned/f0.ply"]
    ref = json.loads((out / "metrics.json").read_text())["reference"]
    redone = {k for k in second if k.startswith("correspondence/") and third[k] != second[k]}
    # f2's correspondence is redone; if f2 is the reference, every scan's is
    assert redone == ({k for k in second if k.startswith("correspondence/")} if ref == "f2"
                      else {"correspondence/f2.npz"})


@pytest.mark.filterwarnings("ignore:missing-data PCA stopped")   # few scans: imputation may not settle
def test_build_from_loaders_holds_one_raw_scan_at_a_time_and_equals_in_memory(tmp_path):
    """Scans given as loaders (what ``torchmorph build`` passes) build the same model as the same
    scans in memory; each raw scan is released before the next is loaded; a scan that cannot be
    loaded is left out and listed with its reason, the others go on."""
    import gc
    import weakref
    from functools import partial

    import torch

    from torchmorph.errors import FileFormatError
    from torchmorph.io import load_model
    from torchmorph.workflow import BuildOptions, build_model

    pop = procedural_faces(4, seed=8, resolution=40)
    sims = [simulate_scan(pop.mesh(i), pop.landmarks(i), n_angles=128, n_heights=128, seed=i) for i in range(4)]
    names = [f"f{i}" for i in range(4)]
    opts = BuildOptions(specificity_samples=10, modes_in_figure=1)
    with pytest.raises(ValueError, match="nonsense"):                  # a device it lacks: before any work
        build_model(names, [s.mesh for s in sims], [s.landmarks for s in sims], tmp_path / "no",
                    BuildOptions(device="nonsense"), progress=False, log=lambda *a: None)
    assert not (tmp_path / "no").exists()
    build_model(names, [s.mesh for s in sims], [s.landmarks for s in sims], tmp_path / "mem", opts, progress=False,
                log=lambda *a: None)
    alive = []

    def load(i):
        gc.collect()
        assert all(r() is None for r in alive), "a raw scan is still held when the next one is loaded"
        m = sims[i].mesh.with_vertices(sims[i].mesh.vertices.clone())     # a fresh copy, as a file read gives
        alive.append(weakref.ref(m))
        return m

    def unreadable():
        raise FileFormatError("f9.ply", "cannot parse as PLY (truncated)")

    m = build_model(names + ["f9"], [partial(load, i) for i in range(4)] + [unreadable],
                    [s.landmarks for s in sims] + [sims[0].landmarks], tmp_path / "lazy", opts, progress=False,
                    log=lambda *a: None)
    a, b = load_model(tmp_path / "mem" / "model.pt"), load_model(tmp_path / "lazy" / "model.pt")
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert m["scans"] == 4 and m["skipped"] == {"f9": "FileFormatError: f9.ply: cannot parse as PLY (truncated)"}


def test_fit_writes_predicted_landmarks_that_correspond_takes(tmp_path, capsys):
    """Scans without landmark files: ``fit --write-landmarks`` puts the model's landmarks on each
    scan (OUT/landmarks/<stem>.json), and ``correspond --landmarks OUT/landmarks`` uses them as
    the control points, as clicked ones would be. ``--landmarks-format .fcsv`` writes them for 3D
    Slicer instead, the earlier run's .json set aside (correspond would find it first)."""
    from torchmorph.io import save_model
    from torchmorph.model import fit_pca

    pop = procedural_faces(15, seed=3, resolution=40)
    t = pop.topology
    model = fit_pca(pop.vertices[:12], t.faces, landmark_ids=torch.as_tensor(t.landmark_ids),
                    landmark_names=t.landmark_names)
    save_model(tmp_path / "model.pt", model)
    scans = tmp_path / "scans"
    sims = {}
    for i in (12, 13, 14):
        sims[i] = simulate_scan(pop.mesh(i), pop.landmarks(i), n_angles=160, n_heights=160, seed=i)
        save_mesh(scans / f"f{i}.ply", sims[i].mesh)                   # no landmark files
    out = tmp_path / "fit"
    assert main(["fit", str(scans), "--model", str(tmp_path / "model.pt"), "--out", str(out), "--write-landmarks",
                 "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())["scans"]
    for i in (12, 13, 14):
        assert summary[f"f{i}"]["pose"] == "coarse_align" and summary[f"f{i}"]["predicted_off_scan"] == []
        got = load_landmarks(out / "landmarks" / f"f{i}.json")
        assert got.names == t.landmark_names and summary[f"f{i}"]["predicted_landmarks"].endswith(f"f{i}.json")
        truth = sims[i].transform.apply(pop.landmarks(i).points[None].double())[0]
        assert float((got.points.double() - truth).norm(dim=-1).mean()) < 1.0                 # mm
    ref = tmp_path / "ref"
    save_mesh(ref / "ref.ply", pop.mesh(0))
    save_landmarks(ref / "ref.json", pop.landmarks(0))
    assert main(["correspond", "--reference", str(ref / "ref.ply"), "--scans", str(scans), "--landmarks",
                 str(out / "landmarks"), "--out", str(tmp_path / "corr"), "--no-progress"]) == 0
    corr = json.loads((tmp_path / "corr" / "summary.json").read_text())
    assert corr["failed"] == [] and corr["mean_coverage"] > 0.7 and corr["coverage_outliers"] == {}
    capsys.readouterr()
    bare = fit_pca(pop.vertices[:12], t.faces)                         # a model without landmarks: said first
    save_model(tmp_path / "bare.pt", bare)
    assert main(["fit", str(scans), "--model", str(tmp_path / "bare.pt"), "--out", str(tmp_path / "fit2"),
                 "--write-landmarks", "--no-progress"]) == 2
    assert "the model has no landmarks, so --write-landmarks has none to write" in capsys.readouterr().err
    assert not (tmp_path / "fit2").exists()
    first = {i: load_landmarks(out / "landmarks" / f"f{i}.json") for i in (12, 13, 14)}
    assert main(["fit", str(scans), "--model", str(tmp_path / "model.pt"), "--out", str(out), "--write-landmarks",
                 "--landmarks-format", ".fcsv", "--no-progress"]) == 0          # for 3D Slicer: the fits redone
    for i in (12, 13, 14):
        got = load_landmarks(out / "landmarks" / f"f{i}.fcsv")
        assert got.names == t.landmark_names and torch.allclose(got.points, first[i].points, atol=1e-4)
        assert not (out / "landmarks" / f"f{i}.json").exists() and (out / "stale" / "landmarks" / f"f{i}.json").exists()


def test_a_fit_that_does_not_converge_says_so_and_what_to_try(tmp_path, capsys):
    """One iteration cannot settle a fit from the coarse pose: the scan's record and stderr say
    it did not converge, how far its last step moved the model, and to try a larger noise."""
    from torchmorph.io import save_model
    from torchmorph.model import fit_pca

    pop = procedural_faces(8, seed=3, resolution=40)
    save_model(tmp_path / "model.pt", fit_pca(pop.vertices[:7], pop.topology.faces))
    s = simulate_scan(pop.mesh(7), pop.landmarks(7), n_angles=128, n_heights=128, seed=7)
    save_mesh(tmp_path / "scans" / "f7.ply", s.mesh)
    out = tmp_path / "fit"
    argv = ["fit", str(tmp_path / "scans"), "--model", str(tmp_path / "model.pt"), "--out", str(out), "--no-progress"]
    assert main(argv + ["--max-iter", "1"]) == 0
    rec = json.loads((out / "summary.json").read_text())["scans"]["f7"]
    assert rec["converged"] is False
    says = "the fit did not converge in 1 iterations: its last steps would still move the model by up to "
    assert any(says in w and "try a larger one, or more --max-iter" in w for w in rec["warnings"])
    assert f"warning: {tmp_path / 'scans' / 'f7.ply'}: {says}" in capsys.readouterr().err
    assert main(argv + ["--overwrite"]) == 0                          # the default settles it: nothing said
    rec = json.loads((out / "summary.json").read_text())["scans"]["f7"]
    assert rec["converged"] is True and rec["warnings"] == [] and "did not converge" not in capsys.readouterr().err


def test_convert_writes_a_model_in_another_format_with_landmarks_given(tmp_path, capsys):
    """``convert`` between .pt, .npz and statismo .h5 keeps the model (float32 arrays; the
    variances through float32), and --model-landmarks stores landmarks of its mean in it."""
    import importlib.util

    import torch

    from torchmorph.io import load_any_model, save_model
    from torchmorph.model import fit_pca

    pop = procedural_faces(6, seed=2, resolution=24)
    t = pop.topology
    bare = fit_pca(pop.vertices, t.faces)
    save_model(tmp_path / "bare.pt", bare)
    chain = ["bare.pt", "m.npz"] + (["m.h5", "back.pt"] if importlib.util.find_spec("h5py") else ["back.pt"])
    for a, b in zip(chain, chain[1:]):
        assert main(["convert", str(tmp_path / a), str(tmp_path / b)]) == 0
        assert f"wrote {tmp_path / b}: {bare.num_vertices:,} vertices" in capsys.readouterr().out
    back = load_any_model(tmp_path / "back.pt")
    assert torch.equal(back.mean, bare.mean) and torch.equal(back.components, bare.components)
    assert torch.allclose(back.stddev, bare.stddev, rtol=1e-6) and torch.equal(back.faces, bare.faces)
    ids = torch.as_tensor(t.landmark_ids)
    save_landmarks(tmp_path / "lm.json", Landmarks(bare.mean[ids], t.landmark_names))
    assert main(["convert", str(tmp_path / "bare.pt"), str(tmp_path / "with.npz"), "--model-landmarks",
                 str(tmp_path / "lm.json")]) == 0
    with_lm = load_any_model(tmp_path / "with.npz")
    assert torch.equal(with_lm.landmark_ids, ids) and with_lm.landmark_names == tuple(t.landmark_names)
    capsys.readouterr()
    for argv, says in ((["bare.pt", "m.obj"], "m.obj: unknown model extension '.obj'"),
                       (["bare.pt", "bare.pt"], "bare.pt: is the input"),
                       (["nothere.pt", "x.pt"], "nothere.pt: model file does not exist")):
        assert main(["convert", *(str(tmp_path / x) for x in argv)]) == 2
        assert says in capsys.readouterr().err
    assert not (tmp_path / "m.obj").exists() and not (tmp_path / "x.pt").exists()


def test_convert_writes_scans_and_landmark_files_in_other_formats(tmp_path, capsys):
    """``convert`` of a mesh (a VRML scan to PLY) keeps its vertices and faces; of a landmark
    file (MeshLab .pp -> 3D Slicer .fcsv -> .mrk.json, vertex ids with --mesh) its points and
    names; an output of another kind, or an option for another kind, stops it before writing."""
    import torch

    from torchmorph.io import load_landmarks, load_mesh

    pop = procedural_faces(1, seed=2, resolution=24)
    m, lm = pop.mesh(0), pop.landmarks(0)
    save_mesh(tmp_path / "face.ply", m)
    assert main(["convert", str(tmp_path / "face.ply"), str(tmp_path / "face.obj")]) == 0
    back = load_mesh(tmp_path / "face.obj")
    assert torch.allclose(back.vertices, m.vertices, atol=1e-6) and torch.equal(back.faces, m.faces)
    save_landmarks(tmp_path / "lm.pp", lm)
    for a, b in (("lm.pp", "lm.fcsv"), ("lm.fcsv", "lm.mrk.json")):
        assert main(["convert", str(tmp_path / a), str(tmp_path / b)]) == 0
    got = load_landmarks(tmp_path / "lm.mrk.json")
    assert got.names == lm.names and torch.allclose(got.points, lm.points, atol=1e-5)
    save_landmarks(tmp_path / "ids.npy", lm, as_vertex_ids=True)
    assert main(["convert", str(tmp_path / "ids.npy"), str(tmp_path / "ids.txt"), "--mesh", str(tmp_path / "face.ply")]) == 0
    assert torch.allclose(load_landmarks(tmp_path / "ids.txt").points, lm.points, atol=1e-5)
    capsys.readouterr()
    for argv, says in ((["face.ply", "face.fcsv"], "face.fcsv: unknown mesh extension '.fcsv'"),
                       (["lm.pp", "lm.ply"], "lm.ply: not a landmark file name"),
                       (["face.ply", "face.wrl"], "face.wrl: unknown mesh extension '.wrl'"),
                       (["notes.doc", "x.ply"], "notes.doc: neither a model, a mesh nor a landmark file"),
                       (["face.ply", "f2.ply", "--mesh", "face.ply"], "--mesh for landmark files"),
                       (["ids.npy", "ids.json"], "ids.npy: holds vertex ids; pass the mesh")):
        assert main(["convert", *(x if x.startswith("--") else str(tmp_path / x) for x in argv)]) == 2
        assert says in capsys.readouterr().err
    assert not any((tmp_path / f).exists() for f in ("face.fcsv", "lm.ply", "face.wrl", "x.ply", "f2.ply", "ids.json"))


def test_fit_cli_model_landmarks_pose_a_model_without_its_own(tmp_path, capsys):
    """A model file without landmarks (a Basel Face Model's .h5, say) given the landmarks of its
    mean (positions, named, or vertex ids) poses scans by their landmark files: the fit of a
    model that carries those landmarks, bit for bit; landmarks off the mean stop it, named."""
    import torch

    from torchmorph.evaluate.reconstruction import cut_scan
    from torchmorph.io import save_model
    from torchmorph.model import fit_pca

    pop = procedural_faces(8, seed=3, resolution=40)
    t = pop.topology
    ids = torch.as_tensor(t.landmark_ids)
    bare = fit_pca(pop.vertices[:7], t.faces)
    save_model(tmp_path / "bare.pt", bare)
    save_model(tmp_path / "with.pt", bare.with_landmarks(ids, t.landmark_names))
    s = simulate_scan(pop.mesh(7), pop.landmarks(7), n_angles=128, n_heights=128, seed=7)
    save_mesh(tmp_path / "scans" / "f7.ply", cut_scan(s.mesh, s.true_points(pop.mesh(7)), "left_half")[0])
    save_landmarks(tmp_path / "scans" / "f7.json", s.landmarks)
    on_mean = bare.mean[ids] + 0.01 * torch.randn(len(ids), 3, generator=torch.Generator().manual_seed(0))
    save_landmarks(tmp_path / "mean_lm.json", Landmarks(on_mean, t.landmark_names))
    np.save(tmp_path / "mean_ids.npy", ids.numpy())                 # vertex ids, unnamed: matched by order
    argv = lambda model, out, *extra: ["fit", str(tmp_path / "scans"), "--model", str(tmp_path / model),  # noqa: E731
                                       "--out", str(tmp_path / out), "--no-progress", *extra]
    assert main(argv("with.pt", "fit_with")) == 0
    want = np.load(tmp_path / "fit_with" / "f7.npz")["reconstruction"]
    for out, f in (("fit_named", "mean_lm.json"), ("fit_ids", "mean_ids.npy")):
        assert main(argv("bare.pt", out, "--model-landmarks", str(tmp_path / f))) == 0
        rec = json.loads((tmp_path / out / "summary.json").read_text())["scans"]["f7"]
        assert rec["pose"] == "landmarks" and rec["landmarks_used"] == len(ids)
        assert np.array_equal(np.load(tmp_path / out / "f7.npz")["reconstruction"], want)
    assert main(argv("bare.pt", "fit_bare")) == 0                         # without them: coarse alignment
    assert json.loads((tmp_path / "fit_bare" / "summary.json").read_text())["scans"]["f7"]["pose"] == "coarse_align"
    save_landmarks(tmp_path / "off.json", Landmarks(on_mean + torch.tensor([0.0, 0.0, 50.0]), t.landmark_names))
    capsys.readouterr()
    assert main(argv("bare.pt", "fit_off", "--model-landmarks", str(tmp_path / "off.json"))) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'off.json'}: {len(ids)} of {len(ids)} lie off the model's mean" in err
    assert not (tmp_path / "fit_off").exists()


def test_fit_cli_defaults_follow_the_model_units(tmp_path, capsys):
    """A model and scans in metres fit as in millimetres (the default noise and cut are shares of
    the model's size, recorded in model units); a --noise-std in mm on it warns once, before any work."""
    import torch

    from torchmorph.io import save_model
    from torchmorph.model import fit_pca

    pop = procedural_faces(8, seed=3, resolution=40)
    t = pop.topology
    ids = torch.as_tensor(t.landmark_ids)
    for unit, f in (("mm", 1.0), ("m", 1e-3)):
        save_model(tmp_path / f"model_{unit}.pt", fit_pca(pop.vertices[:7] * f, t.faces, landmark_ids=ids,
                                                          landmark_names=t.landmark_names))
        s = simulate_scan(pop.mesh(7), pop.landmarks(7), n_angles=128, n_heights=128, seed=7)
        save_mesh(tmp_path / unit / "f7.ply", Mesh(s.mesh.vertices * f, s.mesh.faces))
        save_landmarks(tmp_path / unit / "f7.json", Landmarks(s.landmarks.points * f, s.landmarks.names))
        assert main(["fit", str(tmp_path / unit), "--model", str(tmp_path / f"model_{unit}.pt"), "--out",
                     str(tmp_path / f"fit_{unit}"), "--no-progress"]) == 0
    got = {u: np.load(tmp_path / f"fit_{u}" / "f7.npz")["reconstruction"] for u in ("mm", "m")}
    assert np.abs(got["m"] / 1e-3 - got["mm"]).max() < 0.01                          # mm
    diag = Mesh(pop.vertices[:7].mean(0) * 1e-3, t.faces).bounding_box_diagonal()
    opts = json.loads((tmp_path / "fit_m" / "summary.json").read_text())["scans"]["f7"]["options"]
    assert opts["noise_std"] == pytest.approx(0.004 * diag, rel=0.05) and opts["outlier_threshold"] == pytest.approx(
        0.04 * diag, rel=0.05)
    capsys.readouterr()
    assert main(["fit", str(tmp_path / "m"), "--model", str(tmp_path / "model_m.pt"), "--out", str(tmp_path / "fit_1"),
                 "--noise-std", "1", "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert err.count("noise_std 1 is") == 1 and f"warning: {tmp_path / 'model_m.pt'}: " in err


@pytest.mark.filterwarnings("ignore:missing-data PCA stopped")   # few scans: imputation may not settle
def test_model_from_a_correspond_folder_is_the_model_build_makes(tmp_path, capsys):
    """``correspond`` then ``model`` (correspondence elsewhere, here two array jobs of some scans
    each, the model here) gives the model ``build --no-clean`` gives on the same reference, bit
    for bit; a template that
    is none of the scans serves as the reference too, from any working directory and after the
    folder moved (``--reference``); a scan in other units is left out."""
    from torchmorph.io import load_model
    from torchmorph.structures import Mesh

    pop = procedural_faces(7, seed=3, resolution=40)
    scans = tmp_path / "scans"
    write_scan_folder(scans, pop, range(5))
    assert main(["build", "--scans", str(scans), "--out", str(tmp_path / "b"), "--no-clean", "--reference", "f0",
                 "--no-progress"]) == 0
    for part in ([1, 3], [0, 2, 4]):                     # two array jobs, some scans each, into one folder
        assert main(["correspond", "--reference", str(scans / "f0.ply"), "--scans",
                     *[str(scans / f"f{i}.ply") for i in part], "--out", str(tmp_path / "c"), "--no-progress"]) == 0
    assert main(["model", "--correspondences", str(tmp_path / "c"), "--out", str(tmp_path / "m")]) == 0
    a, b = load_model(tmp_path / "b" / "model.pt"), load_model(tmp_path / "m" / "model.pt")
    for k in ("mean", "components", "stddev", "faces", "landmark_ids"):
        assert torch.equal(getattr(a, k), getattr(b, k)), k
    assert a.landmark_names == b.landmark_names
    mb, mm = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("b", "m"))
    assert mm["scans"] == 5 and mm["generalization_mm"] == mb["generalization_mm"]
    assert "torchmorph model: 5 scans" in capsys.readouterr().out
    # records not yet folded into summary.json count (here one, as a `correspond` still running
    # would leave it, drops f4): the model reads the journal too
    (tmp_path / "c" / ".summary.journal").write_text(json.dumps({"stem": "f4", "record": None}) + "\n")
    assert main(["model", "--correspondences", str(tmp_path / "c"), "--out", str(tmp_path / "m4")]) == 0
    assert json.loads((tmp_path / "m4" / "metrics.json").read_text())["scans"] == 4
    (tmp_path / "c" / ".summary.journal").unlink()
    # a template (the population's mean face, none of the scans) as the reference; one scan in metres
    t = pop.topology
    tdir = tmp_path / "template"
    mean = pop.vertices[:6].mean(0)
    save_mesh(tdir / "mean.ply", Mesh(mean, t.faces))
    save_landmarks(tdir / "mean.json", pop.landmarks(0).with_points(mean[torch.as_tensor(t.landmark_ids)]))
    s5 = write_scan_folder(tmp_path / "tmp5", pop, [5])[0]
    save_mesh(scans / "f5.ply", Mesh(s5.mesh.vertices / 1000, s5.mesh.faces))
    save_landmarks(scans / "f5.json", s5.landmarks.with_points(s5.landmarks.points / 1000))
    assert main(["correspond", "--reference", str(tdir / "mean.ply"), "--scans", str(scans), "--out",
                 str(tmp_path / "ct"), "--no-progress"]) == 0
    capsys.readouterr()
    moved = tmp_path / "elsewhere"
    tdir.rename(moved)
    assert main(["model", "--correspondences", str(tmp_path / "ct"), "--out", str(tmp_path / "mt")]) == 2
    assert "mean.ply" in capsys.readouterr().err                          # the reference is gone
    assert main(["model", "--correspondences", str(tmp_path / "ct"), "--out", str(tmp_path / "mt"), "--reference",
                 str(moved / "mean.ply")]) == 0
    err = capsys.readouterr().err
    m = json.loads((tmp_path / "mt" / "metrics.json").read_text())
    assert m["scans"] == 5 and list(m["skipped"]) == ["f5"] and "other units" in err
    model = load_model(tmp_path / "mt" / "model.pt")
    assert model.faces.shape[0] <= t.faces.shape[0] and model.landmark_names == pop.landmarks(0).names
    # the template's topology kept, and in it the model's mean is the scanned faces' mean (the
    # faces share the template's topology: the ground truth), up to a rigid motion
    from torchmorph.align import procrustes

    assert model.num_vertices == mean.shape[0]
    truth = pop.vertices[:5].mean(0).to(model.mean.dtype)
    T = procrustes(model.mean[None], truth[None], scaling=False)
    err = (T.apply(model.mean[None])[0] - truth).norm(dim=-1)
    assert float(err.mean()) < 0.6             # 0.37 measured; the template itself lies 1.02 mm off, face 0 8.3

def test_model_command_names_what_is_wrong_with_its_folder(tmp_path, capsys):
    pop = procedural_faces(4, seed=3, resolution=40)
    scans = tmp_path / "scans"
    write_scan_folder(scans, pop, range(3))
    out = tmp_path / "m"
    assert main(["model", "--correspondences", str(scans), "--out", str(out)]) == 2
    assert "no summary.json: not an output folder of `torchmorph correspond`" in capsys.readouterr().err
    c = tmp_path / "c"
    assert main(["correspond", "--reference", str(scans / "f0.ply"), "--scans", str(scans), "--out", str(c),
                 "--no-progress"]) == 0
    (c / "f1.npz").write_bytes(b"PK\x03\x04 cut short")
    capsys.readouterr()
    assert main(["model", "--correspondences", str(c), "--out", str(out)]) == 2
    assert f"{c / 'f1.npz'}: cannot read as a correspondence (corrupt" in capsys.readouterr().err
    (c / "f1.npz").unlink()                                                 # two left: too few
    assert main(["model", "--correspondences", str(c), "--out", str(out)]) == 2
    assert "a model needs at least 3 corresponded scans, 2 of 3 recorded are left" in capsys.readouterr().err
    assert main(["model", "--correspondences", str(c), "--out", str(out), "--reference", str(scans / "f2.ply")]) == 2
    assert "is not the reference the correspondences" in capsys.readouterr().err
    # the reference changed in place since (same topology, one vertex moved): its correspondences are refused
    ref_bytes = (scans / "f0.ply").read_bytes()
    m0 = load_mesh(scans / "f0.ply")
    save_mesh(scans / "f0.ply", type(m0)(m0.vertices + torch.eye(3)[0] * (torch.arange(m0.num_vertices) == 0)[:, None],
                                         m0.faces))
    assert main(["model", "--correspondences", str(c), "--out", str(out)]) == 2
    assert "is not the file 2 of the 2 correspondences" in capsys.readouterr().err
    (scans / "f0.ply").write_bytes(ref_bytes)
    # f1 again, without refinement: two scans refined, one not
    assert main(["correspond", "--reference", str(scans / "f0.ply"), "--scans", str(scans / "f1.ply"), "--out",
                 str(c), "--no-progress", "--no-refine"]) == 0
    capsys.readouterr()
    assert main(["model", "--correspondences", str(c), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "its scans were corresponded with different options: 2 (f0, f2) with" in err and '"refine": false' in err
    s = json.loads((c / "summary.json").read_text())
    s["command"] = "fit"
    (c / "summary.json").write_text(json.dumps(s))
    assert main(["model", "--correspondences", str(c), "--out", str(out)]) == 2
    assert "is not the summary of `torchmorph correspond`" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())                       # nothing written


def test_control_points_pick_the_landmarks_the_correspondence_uses(tmp_path, capsys):
    """``--control-points`` (names or rows): ``correspond`` gives what ``correspond()`` gives with
    those landmarks alone, for named and unnamed files; changing them redoes the scans; ``build``
    corresponds with them and its model keeps all the reference's landmarks; a bad selection
    stops before any work, naming the file."""
    from torchmorph.correspond import RefineConfig, correspond
    from torchmorph.io import load_correspondence, load_model

    pop = procedural_faces(5, seed=3, resolution=40)
    scans = tmp_path / "scans"
    sims = write_scan_folder(scans, pop, range(4))
    names = list(sims[0].landmarks.names)
    pick = names[:3] + names[10:17]                                         # 10 of the 23
    rows = [names.index(n) for n in pick]
    out = tmp_path / "c"
    argv = ["correspond", "--reference", str(scans / "f0.ply"), "--scans", str(scans), "--out", str(out),
            "--no-progress"]
    assert main(argv + ["--control-points", ",".join(pick)]) == 0
    ref, ref_lm = load_mesh(scans / "f0.ply"), load_landmarks(scans / "f0.json")
    scan, scan_lm = load_mesh(scans / "f2.ply"), load_landmarks(scans / "f2.json")
    want = correspond(ref, ref_lm.select(pick), scan, scan_lm.select(pick), relative_threshold=0.02,
                      refine=RefineConfig())
    got = load_correspondence(out / "f2.npz")
    torch.testing.assert_close(got.points, want.points, rtol=0, atol=0, equal_nan=True)
    assert len(got.diagnostics["landmark_residuals"]) == 10
    assert main(argv) == 0 and "4 done, 0 already done" in capsys.readouterr().err   # all landmarks: redone
    # unnamed files: rows of both
    plain = tmp_path / "plain"
    for i in range(3):
        save_mesh(plain / f"f{i}.ply", load_mesh(scans / f"f{i}.ply"))
        np.save(plain / f"f{i}.npy", load_landmarks(scans / f"f{i}.json").points.numpy())
    assert main(["correspond", "--reference", str(plain / "f0.ply"), "--scans", str(plain), "--out",
                 str(tmp_path / "p"), "--no-progress", "--control-points", ",".join(map(str, rows))]) == 0
    torch.testing.assert_close(load_correspondence(tmp_path / "p" / "f2.npz").points, want.points, rtol=0, atol=0,
                               equal_nan=True)
    # build: corresponded with them, the model with all 23 landmarks
    assert main(["build", "--scans", str(scans), "--out", str(tmp_path / "b"), "--no-progress",
                 "--control-points", ",".join(pick)]) == 0
    assert load_model(tmp_path / "b" / "model.pt").landmark_names == tuple(names)
    assert len(load_correspondence(tmp_path / "b" / "correspondence" / "f1.npz").diagnostics["landmark_residuals"]) == 10
    capsys.readouterr()
    for bad, says in ((["--control-points", "ibug23"], "control points 'ibug23' are rows of iBUG-68 files; it has 23"),
                      (["--control-points", "nose_tip,nope,a,b,c"], "no landmark named 'nope'"),
                      (["--control-points", ",".join(pick[:4])], "4 control points; the thin-plate spline needs at least 5"),
                      (["--control-points", ",".join(pick + pick[:1])], "control points name a landmark twice")):
        assert main(argv[:-1] + ["--out", str(tmp_path / "x"), "--no-progress"] + bad) == 2, bad
        err = capsys.readouterr().err
        assert says in err and "f0.json" in err, err
    assert not (tmp_path / "x").exists()


def test_info_describes_correspondence_and_fit_files(tmp_path, capsys):
    """``info`` on a ``correspond`` or ``fit`` result file reports what the file holds (by its
    loader: coverage, control points, pose; convergence, iterations), not an error that it is
    no model."""
    from torchmorph.io import load_correspondence, load_fit, save_model
    from torchmorph.model import fit_pca

    pop = procedural_faces(5, seed=3, resolution=40)
    scans = tmp_path / "scans"
    write_scan_folder(scans, pop, range(3))
    assert main(["correspond", "--reference", str(scans / "f0.ply"), "--scans", str(scans), "--out",
                 str(tmp_path / "c"), "--no-progress"]) == 0
    t = pop.topology
    save_model(tmp_path / "m.pt", fit_pca(pop.vertices, t.faces, landmark_ids=torch.as_tensor(t.landmark_ids),
                                          landmark_names=t.landmark_names))
    assert main(["fit", str(scans / "f1.ply"), "--model", str(tmp_path / "m.pt"), "--out", str(tmp_path / "f"),
                 "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["info", str(tmp_path / "c" / "f1.npz")]) == 0
    got = json.loads(capsys.readouterr().out)
    c = load_correspondence(tmp_path / "c" / "f1.npz")
    assert got["correspondence"] and got["coverage"] == c.coverage and got["control_points"] == 23 and got["refined"]
    assert got["scan_to_reference"]["scale"] == pytest.approx(float(c.transform.scale[0]))
    assert main(["info", str(tmp_path / "f" / "f1.npz")]) == 0
    got = json.loads(capsys.readouterr().out)
    r = load_fit(tmp_path / "f" / "f1.npz")
    assert got["fit"] and got["converged"] == r.converged and got["iterations"] == len(r.history) > 0
    assert got["components"] == r.coefficients.numel()
    assert main(["info", str(tmp_path / "m.pt")]) == 0 and json.loads(capsys.readouterr().out)["model"]


def test_scan_inputs_follow_one_rule_in_every_batch_command(tmp_path, capsys):
    """``clean``, ``fit`` and ``correspond`` read their scan arguments alike (``scan_inputs``): a
    folder that does not exist or a file that is not a mesh stops the command before any work,
    naming it; a mesh file that is missing fails as its scan, the others go on."""
    pop = procedural_faces(4, seed=3, resolution=40)
    scans = tmp_path / "scans"
    write_scan_folder(scans, pop, range(2))
    (tmp_path / "notes.txt").write_text("not a scan")
    from torchmorph.io import save_model
    from torchmorph.model import fit_pca

    t = pop.topology
    save_model(tmp_path / "m.pt", fit_pca(pop.vertices, t.faces, landmark_ids=torch.as_tensor(t.landmark_ids),
                                          landmark_names=t.landmark_names))
    commands = {"clean": lambda given, out: ["clean", *given, "--out", out],
                "fit": lambda given, out: ["fit", *given, "--model", str(tmp_path / "m.pt"), "--out", out],
                "correspond": lambda given, out: ["correspond", "--reference", str(scans / "f0.ply"), "--scans", *given,
                                                  "--out", out]}
    for name, argv in commands.items():
        out = str(tmp_path / f"out_{name}")
        for given, says in (([str(tmp_path / "gone")], "gone: folder of scans does not exist"),
                            ([str(tmp_path / "notes.txt")], "notes.txt: is a file, not a folder of scans nor a mesh")):
            assert main(argv([str(scans / "f1.ply"), *given], out) + ["--no-progress"]) == 2, (name, given)
            assert says in capsys.readouterr().err
            assert not (tmp_path / f"out_{name}").exists()
        assert main(argv([str(scans / "f1.ply"), str(tmp_path / "missing.ply")], out) + ["--no-progress"]) == 1
        err = capsys.readouterr().err
        assert "missing.ply" in err and "1 done" in err, (name, err)
