import json
import re
from pathlib import Path

import pytest
import torch

from torchmorph.cli import main
from torchmorph.config import load_config
from torchmorph.errors import ConfigError
from torchmorph.io import load_model

from conftest import main_one_thread, untimed

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))

#: overrides that make each experiment small enough for CI
SMALL = {
    "demo": ["demo.scans=5", "demo.resolution=140", "demo.face_resolution=40"],
    "correspondence_benchmark": ["correspondence.scans=1", "correspondence.resolution=128",
                                 "correspondence.subdivision_levels=0", "correspondence.methods=[paper,refined]"],
    "model_quality": ["model.shapes=20", "model.components=5", "model.ks=[1,3]", "model.specificity_samples=10"],
    "partial_reconstruction": ["partial.faces=1", "partial.train_scans=5", "partial.train_resolution=160",
                               "partial.test_resolution=160", "partial.frontal_resolution=80",
                               "partial.subdivision_levels=0", "partial.components=4",
                               "partial.cuts=[left_half,frontal]", "partial.max_iter=5"],
    "registration": ["registration.refine=false"],
}


def test_there_are_the_required_configs():
    names = {p.stem for p in CONFIGS}
    assert {"base", "demo", "sfm_correspondence", "model_quality", "partial_reconstruction",
            "template_to_james"} <= names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_every_config_loads(path):
    cfg = load_config(path)
    assert cfg.seed == 0 and cfg.out_root == "runs"


@pytest.mark.parametrize("path", [p for p in CONFIGS if p.stem != "base"], ids=lambda p: p.stem)
def test_small_run_of_each_config(path, tmp_path, request):
    cfg = load_config(path)
    if cfg.experiment != "demo":
        request.getfixturevalue("data")                    # skips where the shared data is absent
    args = ["run", str(path), f"out_root={tmp_path}", *SMALL[cfg.experiment], "--no-progress"]
    assert main(args) == 0
    run_dir = next((tmp_path / cfg.name).iterdir())
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics and (run_dir / "config.yaml").is_file() and (run_dir / "DONE").is_file()
    assert "stage" in (run_dir / "log.txt").read_text() or cfg.experiment == "demo"


def test_interrupted_run_resumes(tmp_path, data, capsys):
    path = [p for p in CONFIGS if p.stem == "model_quality"][0]
    args = ["run", str(path), f"out_root={tmp_path}", *SMALL["model_quality"], "--no-progress"]
    assert main(args) == 0
    run_dir = next((tmp_path / "model_quality").iterdir())
    (run_dir / "DONE").unlink()                           # as if interrupted before the end
    (run_dir / "stages" / "missing.json").unlink()
    assert main(args + ["--resume"]) == 0
    out = capsys.readouterr().out
    assert "stage complete: reused" in out and "stage missing: reused" not in out
    assert len(list((tmp_path / "model_quality").iterdir())) == 1
    # resuming under another config would mix stages made under two: refused, naming the key
    (run_dir / "DONE").unlink()
    assert main(args[:-1] + ["seed=7", "--no-progress", "--resume"]) == 2
    assert "cannot resume" in capsys.readouterr().err
    # a run made on a GPU resumes on the CPU: the device is not what the stages hold
    saved = run_dir / "config.yaml"
    saved.write_text(saved.read_text().replace("device: cpu", "device: cuda"))
    assert "device: cuda" in saved.read_text()
    assert main(args + ["--resume"]) == 0
    assert "stage complete: reused" in capsys.readouterr().out


def test_bad_configs_fail_before_work(tmp_path):
    (tmp_path / "base.yaml").write_text("seed: 0\n")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nexperiment: demo\ndemo:\n  scanz: 3\n")
    with pytest.raises(ConfigError, match=r"bad.yaml.*'demo.scanz'"):
        load_config(bad)
    bad.write_text("name: x\nexperiment: demo\ndemo:\n  &scans: 3\n")          # a YAML anchor, no key: named too
    with pytest.raises(ConfigError, match=r"bad.yaml: unknown key 'demo.None'"):
        load_config(bad)
    bad.write_text("name: x\nexperiment: demo\ndemo:\n  scans: many\n")
    with pytest.raises(ConfigError, match=r"bad.yaml.*'demo.scans' must be int"):
        load_config(bad)
    with pytest.raises(ConfigError, match="missing.yaml.*does not exist"):
        load_config(tmp_path / "missing.yaml")
    bad.write_text("name: x\nexperiment: demo\ndata_dir: /no/such/folder\n")
    with pytest.raises(ConfigError, match="'data_dir'"):
        load_config(bad)
    bad.write_text("name: x\nexperiment: dance\n")
    with pytest.raises(ConfigError, match="'experiment'"):
        load_config(bad)
    ok = tmp_path / "ok.yaml"
    ok.write_text("name: x\nexperiment: demo\n")
    with pytest.raises(ConfigError, match="'demo.nope'"):
        load_config(ok, ["demo.nope=1"])
    assert load_config(ok).device == "cpu" and load_config(ok, ["device=cpu"]).device == "cpu"
    with pytest.raises(ConfigError, match=r"ok.yaml.*key 'device'"):
        load_config(ok, ["device=nonsense"])
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match=r"ok.yaml.*key 'device': 'cuda': CUDA is not available"):
            load_config(ok, ["device=cuda"])
    assert main(["run", str(bad), f"out_root={tmp_path / 'runs'}"]) == 2
    assert not (tmp_path / "runs").exists()                # nothing was started
    # worker processes on a GPU: refused, naming the key (whether or not this machine has CUDA)
    import torchmorph.config as config

    with pytest.MonkeyPatch.context() as m:
        m.setattr(config, "_check_device", lambda name, source: None)
        with pytest.raises(ConfigError, match=r"ok.yaml.*key 'jobs' is 2 with device 'cuda:0'"):
            load_config(ok, ["device=cuda:0", "jobs=2"])
        assert load_config(ok, ["device=cuda:0", "jobs=1"]).jobs == 1



@pytest.mark.parametrize("key, bad, good, says", [
    ("seed", "-1", "0", "must be at least 0, got -1"),
    ("jobs", "0", "2", "must be at least 1, got 0"),
    ("demo.scans", "2", "3", "must be at least 3"),
    ("correspondence.methods", "[paper,tps]", "[surface]", "must be a non-empty list of ['paper'"),
    ("correspondence.methods", "[]", "[paper,refined]", "must be a non-empty list"),
    ("correspondence.relative_threshold", "0", "0.001", "must be positive"),
    ("model.missing_fraction", "1.0", "0.0", "must be in [0, 1)"),
    ("model.ks", "[1,0]", "[1]", "must be a non-empty list of integers >= 1"),
    ("partial.cuts", "[left_half,top_half]", "[frontal,blobs]", "must be a non-empty list of ['complete'"),
    ("partial.noise_std", "0", "0.01", "must be positive, got 0.0"),
    ("partial.pipeline_noise_std", ".nan", "1", "must be positive, got nan"),
    ("partial.max_iter", "0", "1", "must be at least 1"),
    ("registration.control_landmarks", "[0,1,2,3]", "[0,1,2,3,67]", "must be empty"),
    ("registration.control_landmarks", "[0,1,2,3,68]", "[]", "must be empty"),
    ("registration.control_landmarks", "[0,1,2,3,3]", "[3,2,1,0,4]", "must be empty"),
])
def test_values_no_run_can_use_fail_before_any_work(tmp_path, capsys, key, bad, good, says):
    """A value of the right type that would fail (or divide by zero) only when its stage comes:
    an error naming the key and the file, and no run folder; the nearest usable value passes."""
    cfg = Path(__file__).parent.parent / "configs" / "demo.yaml"
    with pytest.raises(ConfigError, match=re.escape(f"key {key!r} {says}")):
        load_config(cfg, [f"{key}={bad}"])
    assert main(["run", str(cfg), f"{key}={bad}", f"out_root={tmp_path / 'runs'}"]) == 2
    assert "demo.yaml" in capsys.readouterr().err and not (tmp_path / "runs").exists()
    load_config(cfg, [f"{key}={good}"])


@pytest.mark.parametrize("config, first", [("sfm_correspondence", "sfm/sfm_shape_3448.npz"),
                                           ("template_to_james", "menpo3d/template.ply")])
def test_missing_data_fails_before_the_run_folder_is_made(tmp_path, capsys, monkeypatch, config, first):
    (tmp_path / "data").mkdir()                           # a data folder without the files
    monkeypatch.setenv("TORCHMORPH_DATA", str(tmp_path / "data"))
    cfg = Path(__file__).parent.parent / "configs" / f"{config}.yaml"
    assert main(["run", str(cfg), f"out_root={tmp_path / 'runs'}", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'data' / first}: face data file of the" in err and "$TORCHMORPH_DATA" in err
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("name", ["partial_reconstruction", "sfm_correspondence"])
def test_a_run_in_worker_processes_gives_what_one_process_gives(name, tmp_path, data):
    """``jobs=2``: the partial experiment's training scans and held-out faces, the benchmark's
    scans in two workers; every stage, the metrics and the saved models equal one process's
    (times aside). Resumed in workers after an interrupt, only the missing stages are redone."""
    path = [p for p in CONFIGS if p.stem == name][0]
    exp = load_config(path).experiment
    small = SMALL[exp] + (["partial.faces=2"] if exp == "partial_reconstruction" else ["correspondence.scans=3"])
    dirs = {}
    for jobs in (1, 2):
        p = main_one_thread(["run", str(path), f"out_root={tmp_path / str(jobs)}", f"jobs={jobs}", *small,
                             "--no-progress"])
        assert p.returncode == 0, p.stderr
        out = p.stdout
        assert ("2 worker processes of 1 torch thread each" in out) == (jobs == 2)
        dirs[jobs] = next((tmp_path / str(jobs) / name).iterdir())
    one, two = dirs[1], dirs[2]
    stages = sorted(p.name for p in (one / "stages").iterdir())
    assert stages == sorted(p.name for p in (two / "stages").iterdir()) and len(stages) >= 3
    for f in stages:
        assert untimed(json.loads((one / "stages" / f).read_text())) == \
            untimed(json.loads((two / "stages" / f).read_text())), f
    assert untimed(json.loads((one / "metrics.json").read_text())) == \
        untimed(json.loads((two / "metrics.json").read_text()))
    models = sorted((one / "models").glob("*.pt")) if exp == "partial_reconstruction" else []
    assert len(models) == (2 if exp == "partial_reconstruction" else 0)
    for m in models:
        a, b = load_model(m).state_dict(), load_model(two / "models" / m.name).state_dict()
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), m.name
    # interrupted after the first stages: resumed in workers, the rest is redone alike
    gone = stages[:1] if exp == "correspondence_benchmark" else [s for s in stages if s.startswith("cut_")]
    kept = {f: (two / "stages" / f).stat().st_mtime_ns for f in stages if f not in gone}
    (two / "DONE").unlink()
    for f in gone:
        (two / "stages" / f).unlink()
    p = main_one_thread(["run", str(path), f"out_root={tmp_path / '2'}", "jobs=2", *small, "--no-progress",
                         "--resume"])
    assert p.returncode == 0, p.stderr
    out = p.stdout
    assert all(f"stage {f[:-5]}: reused" in out for f in kept) and not any(f"{f[:-5]}: reused" in out for f in gone)
    assert {f: (two / "stages" / f).stat().st_mtime_ns for f in kept} == kept
    for f in gone:
        assert untimed(json.loads((one / "stages" / f).read_text())) == \
            untimed(json.loads((two / "stages" / f).read_text())), f


def test_the_demo_run_passes_jobs_on(tmp_path, monkeypatch):
    import torchmorph.workflow as workflow

    seen = {}
    monkeypatch.setattr(workflow, "run_demo", lambda *a, **k: seen.update(k) or {})
    path = [p for p in CONFIGS if p.stem == "demo"][0]
    assert main(["run", str(path), f"out_root={tmp_path}", "jobs=3", "--no-progress"]) == 0
    assert seen["jobs"] == 3 and seen["device"] == "cpu"
