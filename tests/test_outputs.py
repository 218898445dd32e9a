"""What the batch commands write never overwrites what they read, and a rerun leaves no output of
an earlier run where a downstream command would take it for the new input's."""
import json

import pytest
import torch

from torchmorph.cli import main
from torchmorph.data import procedural_faces
from torchmorph.io import save_landmarks, save_mesh, save_model
from torchmorph.model import fit_pca

from conftest import write_scan_folder

BROKEN = b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2"


@pytest.fixture
def pop():
    return procedural_faces(6, seed=3, resolution=40)


def _model(pop, path):
    t = pop.topology
    save_model(path, fit_pca(pop.vertices, t.faces, landmark_ids=torch.as_tensor(t.landmark_ids),
                             landmark_names=t.landmark_names))
    return path


def _files(folder):
    return {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_an_output_folder_that_holds_the_inputs_is_refused_before_any_work(tmp_path, pop, capsys):
    """``clean raw --out raw`` replaced each raw PLY scan by its cleaned copy; now every batch
    command whose outputs would land among its inputs, or in another command's output folder,
    stops first, naming the folder, and no file changes."""
    raw = tmp_path / "raw"
    write_scan_folder(raw, pop, [1, 2, 3])
    write_scan_folder(tmp_path / "b" / "cleaned", pop, [1, 2, 3])      # build writes OUT/cleaned
    model = _model(pop, tmp_path / "model.pt")
    save_mesh(tmp_path / "ref.ply", pop.mesh(0))
    save_landmarks(tmp_path / "ref.json", pop.landmarks(0))
    (tmp_path / "lm").mkdir()
    (tmp_path / "fit" / "landmarks").mkdir(parents=True)
    write_scan_folder(tmp_path / "lm2" / "landmarks", pop, [1])           # fit --write-landmarks writes OUT/landmarks
    before = _files(tmp_path)
    for argv, what in (
            (["clean", str(raw), "--out", str(raw)], "input scans"),
            (["clean", str(raw / "f1.ply"), "--out", str(raw / ".." / "raw" / ".")], "input scans"),
            (["clean", str(raw), "--out", str(tmp_path / "lm"), "--landmarks", str(tmp_path / "lm")],
             "landmark files (--landmarks)"),
            (["correspond", "--reference", str(tmp_path / "ref.ply"), "--scans", str(raw), "--out", str(raw)],
             "scans (--scans)"),
            (["fit", str(raw / "f2.ply"), "--model", str(model), "--out", str(raw)], "input scans"),
            (["fit", str(raw), "--model", str(model), "--out", str(tmp_path / "fit"), "--write-landmarks",
              "--landmarks", str(tmp_path / "fit" / "landmarks")], "landmark files (--landmarks)"),
            (["fit", str(tmp_path / "lm2" / "landmarks" / "f1.ply"), "--model", str(model), "--out",
              str(tmp_path / "lm2"), "--write-landmarks"], "input scans and their landmark files"),
            (["build", "--scans", str(tmp_path / "b" / "cleaned"), "--out", str(tmp_path / "b")], "scans (--scans)")):
        assert main(argv + ["--no-progress"]) == 2, argv
        err = capsys.readouterr().err
        assert "the command writes its outputs there, and it is the folder of the " + what in err, argv
        assert _files(tmp_path) == before, argv
    # another command's output folder: its summary would take the other's records
    assert main(["correspond", "--reference", str(tmp_path / "ref.ply"), "--scans", str(raw), "--out",
                 str(tmp_path / "corr"), "--no-progress"]) == 0
    before = _files(tmp_path)
    for argv in (["fit", str(raw), "--model", str(model)], ["clean", str(raw)]):
        assert main(argv + ["--out", str(tmp_path / "corr"), "--no-progress"]) == 2
        assert "summary.json: is the summary of `torchmorph correspond`, not of " \
               f"`{argv[0]}`: their outputs would mix" in capsys.readouterr().err
        assert _files(tmp_path) == before
    # an output folder beside the inputs is fine, and leaves them as they were
    assert main(["clean", str(raw), "--out", str(tmp_path / "cleaned"), "--no-progress"]) == 0
    assert {p: b for p, b in _files(tmp_path).items() if p.parent != tmp_path / "cleaned"} == before
    assert len(list((tmp_path / "cleaned").glob("*.ply"))) == 3


def _record(out, stem):
    return json.loads((out / "summary.json").read_text())["scans"].get(stem)


def test_a_failed_rerun_sets_the_earlier_outputs_aside(tmp_path, pop, capsys):
    """correspond, fit and clean: a scan changed into a broken file fails on the rerun; its
    outputs of the earlier run, made from the old scan, move to OUT/stale/ (its summary record
    is dropped, the failure says where they went), so that ``build`` or ``correspond`` reading OUT
    does not take them for the new scan's; the other scans' outputs stay."""
    scans = tmp_path / "scans"
    write_scan_folder(scans, pop, [1, 2, 3])
    model = _model(pop, tmp_path / "model.pt")
    save_mesh(tmp_path / "ref.ply", pop.mesh(0))
    save_landmarks(tmp_path / "ref.json", pop.landmarks(0))
    runs = {
        "correspond": (["correspond", "--reference", str(tmp_path / "ref.ply"), "--scans", str(scans)],
                       ["f2.npz", "f2_corresponded.ply"]),
        "fit": (["fit", str(scans), "--model", str(model), "--write-landmarks"],
                ["f2.npz", "f2_fit.ply", "landmarks/f2.json"]),
        "clean": (["clean", str(scans)], ["f2.ply", "f2_landmarks.json", "f2.report.json"]),
    }
    for name, (argv, outputs) in runs.items():
        out = tmp_path / name
        assert main(argv + ["--out", str(out), "--no-progress"]) == 0
        assert all((out / f).is_file() for f in outputs)
    good = (scans / "f2.ply").read_bytes()
    (scans / "f2.ply").write_bytes(BROKEN)
    capsys.readouterr()
    for name, (argv, outputs) in runs.items():
        out = tmp_path / name
        made = {f: (out / f).read_bytes() for f in outputs}
        others = {p: b for p, b in _files(out).items() if "f2" not in p.name and p.name != "summary.json"}
        assert main(argv + ["--out", str(out), "--no-progress"]) == 1, name
        err = capsys.readouterr().err
        assert f"its outputs of an earlier run, made from other input or options, are moved to {out / 'stale'}: " \
               f"{', '.join(outputs)}" in err, name
        assert not any((out / f).exists() for f in outputs), name
        assert {f: (out / "stale" / f).read_bytes() for f in outputs} == made, name      # kept, aside
        assert {p: b for p, b in _files(out).items() if "stale" not in p.parts and p.name != "summary.json"} \
            == others, name
        s = json.loads((out / "summary.json").read_text())
        assert "f2" not in s["scans"] and set(s["scans"]) == {"f1", "f3"}, name
        assert "moved to" in s["failed"][0]["message"] and s["failed"][0]["file"].endswith("f2.ply"), name
        # failing again: nothing more to set aside, what is aside stays
        assert main(argv + ["--out", str(out), "--no-progress"]) == 1
        assert "moved to" not in capsys.readouterr().err
        assert {f: (out / "stale" / f).read_bytes() for f in outputs} == made, name
    # the scan restored: done again, in place
    (scans / "f2.ply").write_bytes(good)
    for name, (argv, outputs) in runs.items():
        out = tmp_path / name
        assert main(argv + ["--out", str(out), "--no-progress"]) == 0
        assert all((out / f).is_file() for f in outputs) and "1 done, 2 already done" in capsys.readouterr().err


def test_a_failure_under_the_same_input_keeps_the_outputs_in_place(tmp_path, pop, capsys, monkeypatch):
    """``--overwrite`` redoes a scan whose outputs match its input: a failure then (out of
    memory, say) leaves them where they are, and its record too."""
    scans = tmp_path / "scans"
    write_scan_folder(scans, pop, [1, 2])
    model = _model(pop, tmp_path / "model.pt")
    argv = ["fit", str(scans), "--model", str(model), "--out", str(tmp_path / "fit"), "--no-progress"]
    assert main(argv) == 0
    made = _files(tmp_path / "fit")
    import torchmorph.fit as fit

    def fail(*args, **kwargs):
        raise MemoryError("no room")

    monkeypatch.setattr(fit, "fit_scan", fail)
    assert main(argv + ["--overwrite"]) == 1
    err = capsys.readouterr().err
    assert "MemoryError: no room" in err and "moved to" not in err
    assert not (tmp_path / "fit" / "stale").exists()
    after = _files(tmp_path / "fit")
    summary = tmp_path / "fit" / "summary.json"
    assert {p: b for p, b in after.items() if p != summary} == {p: b for p, b in made.items() if p != summary}
    assert set(json.loads(summary.read_text())["scans"]) == {"f1", "f2"}


def test_a_rerun_that_writes_fewer_outputs_sets_the_rest_aside(tmp_path, pop, capsys):
    """fit without ``--write-landmarks`` after a run with it, clean of a scan whose landmark file
    is gone: the earlier run's landmark files are not this run's; they move to OUT/stale/ and the
    record or report says so."""
    scans = tmp_path / "scans"
    write_scan_folder(scans, pop, [1, 2])
    model = _model(pop, tmp_path / "model.pt")
    fit_out, clean_out = tmp_path / "fit", tmp_path / "clean"
    assert main(["fit", str(scans), "--model", str(model), "--out", str(fit_out), "--write-landmarks",
                 "--no-progress"]) == 0
    assert main(["clean", str(scans), "--out", str(clean_out), "--no-progress"]) == 0
    lm = {s: (fit_out / "landmarks" / f"{s}.json").read_bytes() for s in ("f1", "f2")}
    assert main(["fit", str(scans), "--model", str(model), "--out", str(fit_out), "--no-progress"]) == 0
    for s in ("f1", "f2"):
        assert not (fit_out / "landmarks" / f"{s}.json").exists()
        assert (fit_out / "stale" / "landmarks" / f"{s}.json").read_bytes() == lm[s]
        assert any(f"landmarks/{s}.json of an earlier run moved to" in w for w in _record(fit_out, s)["warnings"])
    cleaned_lm = (clean_out / "f1_landmarks.json").read_bytes()
    (scans / "f1.json").unlink()
    assert main(["clean", str(scans / "f1.ply"), "--out", str(clean_out), "--no-progress"]) == 0
    assert not (clean_out / "f1_landmarks.json").exists()
    assert (clean_out / "stale" / "f1_landmarks.json").read_bytes() == cleaned_lm
    rep = json.loads((clean_out / "f1.report.json").read_text())
    assert rep["landmarks"] is None and rep["set_aside"] == [str(clean_out / "stale" / "f1_landmarks.json")]
    assert (clean_out / "f2_landmarks.json").is_file()                 # the other scan's stay


def test_processes_writing_into_one_folder_at_once_keep_each_others_records(tmp_path, pop):
    """Two ``fit`` commands at once into one OUT (array jobs on a cluster), each on its own scans:
    the summary ends with every scan's record and the one failure; a later run of only some
    scans keeps the failure of a scan it did not try, and a rerun that does it clears it."""
    import subprocess
    import sys

    scans = tmp_path / "scans"
    write_scan_folder(scans, pop, [0, 1, 2, 3, 4, 5])
    (scans / "f6.ply").write_bytes(BROKEN)
    model = _model(pop, tmp_path / "model.pt")
    out = tmp_path / "fit"

    def fit(files):
        return [sys.executable, "-m", "torchmorph", "fit", *[str(scans / f"f{i}.ply") for i in files], "--model",
                str(model), "--out", str(out), "--no-progress"]

    procs = [subprocess.Popen(fit(files), stderr=subprocess.PIPE, text=True) for files in ([0, 2, 4, 6], [1, 3, 5])]
    codes = [p.wait() for p in procs]
    assert codes == [1, 0], [p.stderr.read() for p in procs]
    s = json.loads((out / "summary.json").read_text())
    assert set(s["scans"]) == {f"f{i}" for i in range(6)}
    assert [f["file"] for f in s["failed"]] == [str(scans / "f6.ply")]
    assert all((out / f"f{i}.npz").is_file() for i in range(6))
    assert main(fit([0, 1])[3:]) == 0                                      # only some: f6 still failed
    assert [f["file"] for f in json.loads((out / "summary.json").read_text())["failed"]] == [str(scans / "f6.ply")]
    (scans / "f6.ply").unlink()
    write_scan_folder(scans, pop, [5], stem="f6-")
    (scans / "f6-5.ply").rename(scans / "f6.ply")
    (scans / "f6-5.json").rename(scans / "f6.json")
    assert main(fit([6])[3:]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["failed"] == [] and set(s["scans"]) == {f"f{i}" for i in range(7)}



def test_summary_records_go_through_a_journal_that_loses_nothing(tmp_path, monkeypatch):
    """A scan's record is a line appended to ``.summary.journal`` (not a rewrite of the whole
    summary); every reader sees it at once, a line cut short by a killed process is ignored, the
    journal is folded into ``summary.json`` once it is large and at the end, and a journal whose
    summary was deleted (to start over) is not taken for records."""
    from torchmorph._batch import BatchSummary, SummaryFile

    path = tmp_path / "summary.json"
    journal = tmp_path / ".summary.journal"
    sf = SummaryFile(path, {"command": "fit"})
    assert json.loads(path.read_text()) == {"scans": {}, "command": "fit"}     # the command on disk before any work
    sf.set("a", {"stamp": "1"})
    sf.set("b", {"stamp": "2"})
    sf.set("b", None)                                                       # dropped again
    assert json.loads(path.read_text())["scans"] == {}                      # not rewritten per scan ...
    assert SummaryFile(path, {"command": "fit"}).data["scans"] == {"a": {"stamp": "1"}}   # ... yet seen by all
    with open(journal, "ab") as f:
        f.write(b'{"stem": "c", "rec')                                       # a writer killed mid-line
    sf.set("d", {"stamp": "4"})
    assert set(SummaryFile(path, {"command": "fit"}).data["scans"]) == {"a", "d"}
    monkeypatch.setattr(SummaryFile, "FOLD_MIN_BYTES", 200)
    for i in range(10):
        sf.set(f"e{i}", {"stamp": str(i)})
    folded = json.loads(path.read_text())["scans"]
    assert {"a", "d", "e0"} <= set(folded) and journal.stat().st_size < 200        # folded when large
    sf.close(BatchSummary(), [])
    assert not journal.exists()
    assert set(json.loads(path.read_text())["scans"]) == {"a", "d"} | {f"e{i}" for i in range(10)}
    sf.set("f", {"stamp": "6"})
    path.unlink()                                                           # the user starts over
    assert SummaryFile(path, {"command": "fit"}).data["scans"] == {}


def test_an_interrupted_batch_leaves_its_records_in_the_summary(tmp_path):
    """Ctrl-C in the third scan: the two done are in ``summary.json`` itself (the journal folded
    on the way out), and a rerun skips them."""
    from torchmorph._batch import BatchJob, run_recorded

    class Write(BatchJob):
        def __call__(self, p):
            if p.stem == "s2" and self.args["stop"]:
                raise KeyboardInterrupt
            self.outputs(p)[0].write_text("x")
            self.args["done"].append(p.stem)
            return {"file": str(p)}

        def outputs(self, p):
            return [self.args["out"] / f"{p.stem}.txt"]

    items = []
    for i in range(4):
        items.append(tmp_path / f"s{i}.in")
        items[-1].write_text(str(i))
    out = tmp_path / "out"
    out.mkdir()

    def run(stop):
        job = Write({"out": out, "stop": stop, "done": []})
        code = run_recorded(items, job, out=out, inputs_of=lambda p: [p], options={}, header={}, overwrite=False,
                            progress=False, desc="t")
        return code, job.args["done"]

    with pytest.raises(KeyboardInterrupt):
        run(True)
    assert set(json.loads((out / "summary.json").read_text())["scans"]) == {"s0", "s1"}
    assert not (out / ".summary.journal").exists()
    assert run(False) == (0, ["s2", "s3"])

def test_a_build_sets_aside_the_cache_of_a_scan_it_now_leaves_out(tmp_path, pop, capsys):
    """``build`` again after a scan became unreadable: its cleaned copy and correspondence of the
    earlier build move to OUT/stale/ (its stamps dropped, ``skipped`` says so); the others are
    reused; the scan restored is cleaned and corresponded again."""
    scans, out = tmp_path / "scans", tmp_path / "model"
    write_scan_folder(scans, pop, [0, 1, 2, 3])
    argv = ["build", "--scans", str(scans), "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    cached = {f: (out / f).read_bytes() for f in ("cleaned/f3.ply", "cleaned/f3_landmarks.npy", "correspondence/f3.npz")}
    kept = {p: p.stat().st_mtime_ns for p in (out / "cleaned").glob("f[0-2]*")}
    good = (scans / "f3.ply").read_bytes()
    (scans / "f3.ply").write_bytes(BROKEN)
    assert main(argv) == 0
    capsys.readouterr()
    m = json.loads((out / "metrics.json").read_text())
    assert m["scans"] == 3 and "moved to" in m["skipped"]["f3"] and "cleaned/f3.ply" in m["skipped"]["f3"]
    assert {f: (out / "stale" / f).read_bytes() for f in cached} == cached and not any((out / f).exists() for f in cached)
    stamps = json.loads((out / "stamps.json").read_text())
    assert "f3" not in stamps["clean"] and "f3" not in stamps["correspond"]
    assert {p: p.stat().st_mtime_ns for p in (out / "cleaned").glob("f[0-2]*")} == kept      # the others reused
    (scans / "f3.ply").write_bytes(good)
    assert main(argv) == 0
    assert json.loads((out / "metrics.json").read_text())["scans"] == 4 and (out / "cleaned" / "f3.ply").is_file()
    # a scan the cleaning now refuses (its landmarks shrunk onto the nose tip, off the surface)
    from torchmorph.io import load_landmarks

    lm = load_landmarks(scans / "f2.json")
    tip = lm.points[lm.names.index("nose_tip")]
    save_landmarks(scans / "f2.json", lm.with_points(tip + (lm.points - tip) / 1000))
    assert main(argv) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert "LandmarkError" in m["skipped"]["f2"] and "moved to" in m["skipped"]["f2"]
    assert (out / "stale" / "cleaned" / "f2.ply").is_file() and not (out / "cleaned" / "f2.ply").exists()
    assert (out / "stale" / "correspondence" / "f2.npz").is_file()



def test_a_second_build_into_a_folder_in_use_is_refused(tmp_path, pop, capsys):
    """While one build writes into OUT (here: its lock held, as that process would), another into
    the same OUT stops before any work, naming the folder; the first one's files stay as they were."""
    from torchmorph._batch import exclusive

    scans, out = tmp_path / "scans", tmp_path / "model"
    write_scan_folder(scans, pop, [0, 1, 2])
    argv = ["build", "--scans", str(scans), "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    before = _files(out)
    with exclusive(out / ".build.lock"):
        assert main(argv + ["--overwrite"]) == 2                           # would rewrite every file
    err = capsys.readouterr().err
    assert f"{out}: another build is writing into this folder now" in err
    assert _files(out) == before
    assert main(argv) == 0                                                  # the lock is free again

def test_outputs_in_another_topology_are_not_mixed_into_one_folder(tmp_path, pop, capsys):
    """``correspond`` with another reference mesh, ``fit`` with a model of another mesh, into an
    OUT made with the first: refused before any work (their outputs, in the reference's or the
    model's topology, would sit beside each other's); the same mesh with other landmarks or
    fewer components is a rerun like any other."""
    scans = tmp_path / "scans"
    write_scan_folder(scans, pop, [1, 2])
    coarse = procedural_faces(4, seed=3, resolution=30)
    for name, p in (("ref", pop), ("other", coarse)):
        save_mesh(tmp_path / f"{name}.ply", p.mesh(0))
        save_landmarks(tmp_path / f"{name}.json", p.landmarks(0))
    model, other = _model(pop, tmp_path / "model.pt"), _model(coarse, tmp_path / "other.pt")
    corr, fit = tmp_path / "corr", tmp_path / "fit"
    assert main(["correspond", "--reference", str(tmp_path / "ref.ply"), "--scans", str(scans), "--out", str(corr),
                 "--no-progress"]) == 0
    assert main(["fit", str(scans), "--model", str(model), "--out", str(fit), "--no-progress"]) == 0
    before = _files(tmp_path)
    for argv, of in ((["correspond", "--reference", str(tmp_path / "other.ply"), "--scans", str(scans), "--out",
                       str(corr)], "reference"),
                     (["fit", str(scans), "--model", str(other), "--out", str(fit)], "model")):
        assert main(argv + ["--no-progress"]) == 2
        err = capsys.readouterr().err
        assert f"summary.json: its scans' outputs are in the topology of another {of}" in err and "they would mix" in err
        assert _files(tmp_path) == before
    lm = pop.landmarks(0)
    save_landmarks(tmp_path / "ref.json", lm.with_points(lm.points + 0.5))
    assert main(["correspond", "--reference", str(tmp_path / "ref.ply"), "--scans", str(scans), "--out", str(corr),
                 "--no-progress"]) == 0
    assert main(["fit", str(scans), "--model", str(model), "--out", str(fit), "--components", "3",
                 "--no-progress"]) == 0
    assert capsys.readouterr().err.count("2 done, 0 already done") == 2          # both redone, in place


def test_an_export_sets_aside_the_meshes_of_an_earlier_one_it_does_not_rewrite(tmp_path, pop, capsys):
    model, out = _model(pop, tmp_path / "model.pt"), tmp_path / "meshes"
    assert main(["export", str(model), "--out", str(out), "--modes", "3", "--samples", "2"]) == 0
    first = _files(out)
    assert len(first) == 1 + 6 + 2
    (out / "mean.txt").write_text("the user's own notes")                # not a mesh: stays
    assert main(["export", str(model), "--out", str(out), "--modes", "1"]) == 0
    assert sorted(p.name for p in out.iterdir() if p.is_file()) == ["mean.ply", "mean.txt", "mode_01_minus3sd.ply",
                                                                    "mode_01_plus3sd.ply"]
    aside = sorted(p.name for p in (out / "stale").iterdir())
    assert aside == sorted(p.name for p in first if not p.name.startswith(("mean", "mode_01")))
    assert all((out / "stale" / p.name).read_bytes() == b for p, b in first.items() if p.name in aside)
    assert "moved 6 meshes of an earlier export" in capsys.readouterr().out
    assert main(["export", str(model), "--out", str(out), "--modes", "1", "--format", "obj"]) == 0
    assert sorted(p.suffix for p in out.iterdir() if p.is_file()) == [".obj"] * 3 + [".txt"]
