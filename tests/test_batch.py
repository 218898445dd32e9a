"""Batch commands in worker processes (``--jobs``): the same outputs as one process, a dead
worker fails only its own item, an interrupt leaves no half-written file."""
import json
import os
import time

import numpy as np
import pytest
import torch

from torchmorph._batch import BatchJob, run_batch
from torchmorph.cli import main
from torchmorph.data import procedural_faces
from torchmorph.io import atomic_path, save_landmarks, save_mesh

from conftest import main_one_thread, untimed, write_scan_folder


def _records(out):
    s = json.loads((out / "summary.json").read_text())
    scans = {k: {f: v for f, v in r.items() if f != "seconds"} for k, r in s["scans"].items()}
    return list(s["scans"]), scans, [(f["file"], f["error"]) for f in s["failed"]]


def test_jobs_give_what_one_process_gives(tmp_path, capsys):
    """clean, correspond and fit with ``--jobs 2`` (or as many as this process has threads, so
    that each worker has one): every output file equal to the one-process run's on one thread,
    the summaries too (scans in input order), a failing scan failed alike."""
    pop = procedural_faces(5, seed=2, resolution=40)
    ref_dir, scans = tmp_path / "ref", tmp_path / "scans"
    save_mesh(ref_dir / "ref.ply", pop.mesh(0))
    save_landmarks(ref_dir / "ref.json", pop.landmarks(0))
    write_scan_folder(scans, pop, [1, 2, 3, 4])
    (scans / "f0_broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2")
    from torchmorph.io import save_model
    from torchmorph.model import fit_pca

    t = pop.topology
    save_model(tmp_path / "model.pt", fit_pca(pop.vertices, t.faces, landmark_ids=torch.as_tensor(t.landmark_ids),
                                              landmark_names=t.landmark_names))
    runs = {
        "clean": lambda out, j: ["clean", str(scans), "--out", str(out), "--no-progress", "--jobs", j],
        "correspond": lambda out, j: ["correspond", "--reference", str(ref_dir / "ref.ply"), "--scans", str(scans),
                                      "--out", str(out), "--no-progress", "--jobs", j],
        "fit": lambda out, j: ["fit", str(scans), "--model", str(tmp_path / "model.pt"), "--out", str(out),
                               "--no-progress", "--jobs", j],
    }
    jobs = max(2, torch.get_num_threads())                 # this process's threads // jobs = 1 per worker
    for name, argv in runs.items():
        one, two = tmp_path / f"{name}_1", tmp_path / f"{name}_2"
        assert main_one_thread(argv(one, "1")).returncode == 1
        assert main(argv(two, str(jobs))) == 1            # here: its workers on one thread each
        err = capsys.readouterr().err
        assert err.count("f0_broken.ply") >= 2 and "4 done, 0 already done (skipped), 1 failed" in err, name
        files = sorted(p.name for p in one.rglob("*") if p.is_file())
        assert files == sorted(p.name for p in two.rglob("*") if p.is_file()) and len(files) >= 8, name
        for f in files:
            a, b = one / f, two / f
            if f.endswith(".npz"):
                da, db = np.load(a), np.load(b)
                assert set(da.files) == set(db.files), f
                for k in da.files:
                    assert np.array_equal(da[k], db[k], equal_nan=da[k].dtype.kind == "f"), (f, k)
            elif f == "summary.json":
                assert _records(one) == _records(two), name
                assert _records(two)[0] == ["f1", "f2", "f3", "f4"]            # input order, whatever finished first
            elif f.endswith(".report.json"):                                 # clean's: all but the timings
                assert untimed(json.loads(a.read_text())) == untimed(json.loads(b.read_text())), f
            else:
                assert a.read_bytes() == b.read_bytes(), f
        # resumed alike: nothing redone
        assert main(argv(two, str(jobs))) == 1
        assert "0 done, 4 already done (skipped), 1 failed" in capsys.readouterr().err, name


def test_jobs_on_a_gpu_or_below_one_fail_before_any_work(tmp_path, capsys):
    out = tmp_path / "out"
    base = ["correspond", "--reference", "r.ply", "--scans", str(tmp_path), "--out", str(out), "--no-progress"]
    with pytest.raises(SystemExit):
        main(base + ["--jobs", "0"])
    assert "--jobs: must be at least 1, got 0" in capsys.readouterr().err
    pop = procedural_faces(2, seed=2, resolution=32)
    write_scan_folder(tmp_path / "s", pop, [1])
    rc = main(["correspond", "--reference", "r.ply", "--scans", str(tmp_path / "s"), "--out", str(out),
               "--jobs", "2", "--device", "cuda", "--no-progress"])
    assert rc == 2 and "--jobs 2 with --device cuda: worker processes run on the CPU" in capsys.readouterr().err
    assert not out.exists()


class _Job(BatchJob):
    """A test job: ``die`` kills its worker, ``slow`` holds a temporary file open until stopped,
    ``fast`` waits for ``slow`` to be under way, ``bad`` raises, ``unpicklable`` returns what cannot
    travel back; others return their name and the process they ran in."""

    def __call__(self, item):
        folder = self.args["folder"]
        if item == "die":
            os._exit(3)
        if item == "slow":
            with atomic_path(folder / "slow.txt") as tmp:
                tmp.write_text("half")
                (folder / "started").write_text("")
                time.sleep(60)
        if item == "fast":
            for _ in range(600):
                if (folder / "started").exists():
                    break
                time.sleep(0.05)
        if item == "bad":
            raise ValueError("bad item")
        if item == "unpicklable":
            return lambda: None
        return (item, os.getpid())


def test_a_dead_worker_fails_only_its_own_item(tmp_path):
    got = {}
    s = run_batch(["a", "die", "b", "bad", "c", "unpicklable", "d"], _Job({"folder": tmp_path}),
                  lambda item: item == "d", desc="t", progress=False, jobs=2,
                  on_done=lambda item, r: got.setdefault(item, r))
    assert sorted(s.done) == ["a", "b", "c"] and s.skipped == ["d"]
    kinds, texts = ({i: k for i, k, _ in s.failed}, {i: t for i, _, t in s.failed})
    assert sorted(kinds) == ["bad", "die", "unpicklable"]
    assert kinds["bad"] == "ValueError" and kinds["die"] == "WorkerDied" and "out of memory?" in texts["die"]
    assert "could not be sent back from the worker" in texts["unpicklable"]        # a result that cannot travel
    assert {k: v[0] for k, v in got.items()} == {"a": "a", "b": "b", "c": "c"}
    assert os.getpid() not in {v[1] for v in got.values()}                 # worked elsewhere


def test_an_interrupt_stops_the_workers_and_leaves_no_half_written_file(tmp_path):
    def stop(item, result):
        raise KeyboardInterrupt

    t = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        run_batch(["slow", "fast", "a"], _Job({"folder": tmp_path}), lambda item: False, desc="t", progress=False,
                  jobs=2, on_done=stop)
    assert time.perf_counter() - t < 40                                     # slow was stopped, not waited for
    assert sorted(p.name for p in tmp_path.iterdir()) == ["started"]       # its temporary file removed


@pytest.mark.filterwarnings("ignore:missing-data PCA stopped")   # few scans: imputation may not settle
def test_build_with_jobs_builds_the_model_one_process_builds(tmp_path, capsys):
    """``build --jobs 2`` cleans and corresponds in workers: the same cleaned scans,
    correspondences, stamps, model and metrics as one process; an unreadable scan left out alike;
    a rerun reuses everything."""
    from torchmorph.io import load_model

    pop = procedural_faces(5, seed=4, resolution=40)
    scans = tmp_path / "scans"
    write_scan_folder(scans, pop, range(5))
    (scans / "f9.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2")
    save_landmarks(scans / "f9.json", pop.landmarks(0))
    outs = {j: tmp_path / f"model_{j}" for j in ("1", "2")}
    for j, out in outs.items():
        assert main_one_thread(["build", "--scans", str(scans), "--out", str(out), "--no-progress", "--jobs",
                                j]).returncode == 0
    capsys.readouterr()
    one, two = outs["1"], outs["2"]
    a, b = load_model(one / "model.pt"), load_model(two / "model.pt")
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    ma, mb = (untimed(json.loads((o / "metrics.json").read_text())) for o in (one, two))
    ma.pop("timings_s"), mb.pop("timings_s")
    assert ma == mb and "f9" in ma["skipped"] and ma["scans"] == 5
    assert (one / "stamps.json").read_text() == (two / "stamps.json").read_text()
    for d in ("cleaned", "correspondence"):
        names = sorted(p.name for p in (one / d).iterdir())
        assert names == sorted(p.name for p in (two / d).iterdir()) and len(names) >= 5
        for n in names:
            if n.endswith(".npz"):
                x, y = np.load(one / d / n), np.load(two / d / n)
                assert all(np.array_equal(x[k], y[k], equal_nan=x[k].dtype.kind == "f") for k in x.files), n
            else:
                assert (one / d / n).read_bytes() == (two / d / n).read_bytes(), n
    before = {p: p.stat().st_mtime_ns for p in two.rglob("*.np*")}
    assert main(["build", "--scans", str(scans), "--out", str(two), "--no-progress", "--jobs", "2"]) == 0
    assert {p: p.stat().st_mtime_ns for p in two.rglob("*.np*")} == before


def test_a_script_without_a_main_guard_is_told_so(tmp_path):
    """Spawned workers import the script that started them: one that runs ``--jobs`` work at its
    top level cannot start them. The command stops with an error saying what to do."""
    import subprocess
    import sys

    pop = procedural_faces(3, seed=2, resolution=32)
    write_scan_folder(tmp_path / "s", pop, [1, 2])
    script = tmp_path / "unguarded.py"
    script.write_text("import sys\nfrom torchmorph.cli import main\n"
                      f"sys.exit(main(['clean', {str(tmp_path / 's')!r}, '--out', {str(tmp_path / 'o')!r}, "
                      f"'--no-progress', '--jobs', '2']))\n")
    p = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 2
    assert "a worker process could not start" in p.stderr and "if __name__ == '__main__':" in p.stderr
    assert not list((tmp_path / "o").glob("*.ply"))
