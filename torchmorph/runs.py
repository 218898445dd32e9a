"""Config-driven runs: ``torchmorph run CONFIG.yaml [key=value ...]``.

A run writes to ``<out_root>/<name>/<timestamp>/``: ``config.yaml`` (resolved), ``log.txt``,
``metrics.json``, ``figures/`` and per-stage results under ``stages/``. With ``resume=True`` the
newest unfinished run of that name is continued and finished stages are not redone. Seeds make
runs reproducible.
"""
from __future__ import annotations

import json
import time
from datetime import datetime
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .config import RunConfig, to_dict
from .errors import MissingFileError
from .io import atomic_write_text
from .structures import Mesh


class Run:
    """The folder of one run, its log and its stage cache."""

    def __init__(self, cfg: RunConfig, resume: bool = False):
        root = Path(cfg.out_root) / cfg.name
        prev = sorted(p for p in root.glob("*") if p.is_dir() and not (p / "DONE").exists()) if resume else []
        self.dir = prev[-1] if prev else root / datetime.now().strftime("%Y%m%d-%H%M%S-%f")
        (self.dir / "stages").mkdir(parents=True, exist_ok=True)
        import yaml

        atomic_write_text(self.dir / "config.yaml", yaml.safe_dump(to_dict(cfg), sort_keys=False))
        self.cfg = cfg

    def log(self, msg: str) -> None:
        print(msg)
        with open(self.dir / "log.txt", "a", encoding="utf-8") as f:
            f.write(msg + "\n")

    def stage(self, key: str, fn: Callable[[], dict]) -> dict:
        """``fn()``'s JSON result, computed once: a finished stage is read back, not redone."""
        path = self.dir / "stages" / f"{key}.json"
        if path.is_file():
            self.log(f"stage {key}: reused")
            return json.loads(path.read_text())
        t = time.perf_counter()
        res = fn()
        atomic_write_text(path, json.dumps(res, indent=1))
        self.log(f"stage {key}: {time.perf_counter() - t:.1f} s")
        return res

    def finish(self, metrics: dict) -> Path:
        atomic_write_text(self.dir / "metrics.json", json.dumps(metrics, indent=1))
        atomic_write_text(self.dir / "DONE", "")
        self.log(f"finished: {self.dir / 'metrics.json'}")
        return self.dir


def _data(cfg: RunConfig) -> Path:
    from .data import data_dir

    d = Path(cfg.data_dir) if cfg.data_dir else data_dir()
    if not (d / "sfm" / "sfm_shape_3448.npz").is_file():
        raise MissingFileError(d, "face data folder (set data_dir or $TORCHMORPH_DATA)")
    return d


def run_config(cfg: RunConfig, resume: bool = False, progress: bool = True) -> Path:
    """Execute ``cfg``; returns the run folder."""
    torch.manual_seed(cfg.seed)
    run = Run(cfg, resume)
    run.log(f"run {cfg.name} ({cfg.experiment}) in {run.dir}")
    metrics = {"demo": _demo, "correspondence_benchmark": _correspondence, "model_quality": _model_quality,
               "partial_reconstruction": _partial, "registration": _registration}[cfg.experiment](run, progress)
    return run.finish(metrics)


def _demo(run: Run, progress: bool) -> dict:
    from .workflow import run_demo

    c = run.cfg.demo
    return run_demo(run.dir / "demo", c.scans, c.resolution, c.face_resolution, run.cfg.seed, progress=progress,
                    log=run.log)


def _sfm(run: Run):
    from .data import load_sfm

    return load_sfm(_data(run.cfg) / "sfm" / "sfm_shape_3448.npz")


def _correspondence(run: Run, progress: bool) -> dict:
    from .correspond import RefineConfig, correspond, prepare_reference
    from .data import midpoint_subdivision
    from .evaluate.correspondence import HEADER, format_row, make_case, score, summarize

    c, seed = run.cfg.correspondence, run.cfg.seed
    sfm = _sfm(run)
    sub = midpoint_subdivision(sfm.faces, sfm.mean.shape[0], levels=c.subdivision_levels)
    ref_v = sub(sfm.sample(1, seed=seed + 999_999)[0])
    reference = Mesh(ref_v, sub.faces)
    ref_lm = sfm.control_landmarks(ref_v).points
    methods = {"paper": dict(target="vertex", localize="inverse_tps"),
               "surface": dict(target="surface", localize="barycentric"), "refined": dict(refine="tps")}
    prepared = prepare_reference(reference.vertices, reference.faces, ref_lm, RefineConfig(seed=seed))
    rows = {m: [] for m in c.methods}
    times = {m: [] for m in c.methods}
    for i in range(c.scans):
        def one(i=i):
            face = sub(sfm.sample(1, seed=seed + i)[0])
            case = make_case(face, sub.faces, sfm.control_landmarks(face), c.resolution, seed=10_000 + seed + i)
            out = {}
            for m in c.methods:
                t = time.perf_counter()
                corr = correspond(reference, ref_lm, case.scan, case.landmarks, relative_threshold=c.relative_threshold,
                                  prepared=prepared if m == "refined" else None, **methods[m])
                r = score(case, corr, reference.num_vertices)
                r["err"] = r["err"].tolist()
                out[m] = dict(r, seconds=time.perf_counter() - t)
            return out
        res = run.stage(f"scan_{i:03d}", one)
        for m in c.methods:
            r = dict(res[m])
            times[m].append(r.pop("seconds"))
            r["err"] = np.asarray(r["err"])
            rows[m].append(r)
    summary = {m: summarize(rows[m], times[m]) for m in c.methods}
    run.log(HEADER)
    for m in c.methods:
        run.log(format_row(m, summary[m]))
    return {"methods": summary, "scans": c.scans, "resolution": c.resolution}


def _model_quality(run: Run, progress: bool) -> dict:
    from .evaluate import compactness, generalization, specificity
    from .evaluate.figures import plot_curves
    from .io import load_sfm_model
    from .model import fit_pca

    c, seed = run.cfg.model, run.cfg.seed
    sfm = load_sfm_model(_data(run.cfg) / "sfm" / "sfm_shape_3448.npz")
    g = torch.Generator().manual_seed(seed)
    X = sfm.sample(c.shapes, generator=g) + 0.5 * torch.randn(c.shapes, sfm.num_vertices, 3, generator=g)
    ks = [k for k in c.ks if k <= min(c.components, c.shapes - 2)]

    def evaluate(missing: float):
        mask = torch.rand(c.shapes, sfm.num_vertices, generator=torch.Generator().manual_seed(seed + 1)) >= missing
        t = time.perf_counter()
        m = fit_pca(torch.where(mask[..., None], X, torch.nan), mask=mask, n_components=c.components)
        fit_s = time.perf_counter() - t
        return {"fit_seconds": fit_s, "compactness": compactness(m).tolist(), "ks": ks,
                "generalization_mm": generalization(X, ks).tolist(),
                "specificity_mm": specificity(m, X, ks, n_samples=c.specificity_samples, seed=seed).tolist(),
                "stddev": m.stddev.tolist(), "true_stddev": sfm.stddev[:c.components].tolist(),
                "missing_fraction": m.fit_report["missing_fraction"]}

    complete = run.stage("complete", lambda: evaluate(0.0))
    missing = run.stage("missing", lambda: evaluate(c.missing_fraction))
    plot_curves(run.dir / "figures" / "model_quality.png", {
        "compactness": (np.arange(1, len(complete["compactness"]) + 1), complete["compactness"], "cumulative variance"),
        "generalization": (ks, complete["generalization_mm"], "mm"),
        "specificity": (ks, complete["specificity_mm"], "mm")})
    run.log(f"complete data: generalization {complete['generalization_mm']} mm, specificity "
            f"{complete['specificity_mm']} mm")
    return {"complete": complete, "missing": missing}


def _cut_faces(x: torch.Tensor, faces: torch.Tensor, cut: str) -> torch.Tensor:
    """Observed faces of a partial scan of shape ``x`` (model frame: +x subject's left, +y up)."""
    fx = x[faces].mean(1)
    if cut == "left_half":
        return faces[fx[:, 0] < 0]
    if cut == "right_half":
        return faces[fx[:, 0] > 0]
    if cut == "lower_face":
        return faces[fx[:, 1] > -30]
    raise ValueError(f"unknown cut {cut!r}; expected left_half, right_half or lower_face")


def _partial(run: Run, progress: bool) -> dict:
    from .fit import fit_scan
    from .io import load_sfm_model
    from .structures import Mesh

    c, seed = run.cfg.partial, run.cfg.seed
    model = load_sfm_model(_data(run.cfg) / "sfm" / "sfm_shape_3448.npz").truncate(c.components)
    results = {}
    for cut in c.cuts:
        def one(cut=cut):
            out = {"fit_observed": [], "fit_missing": [], "mean_missing": [], "oracle_missing": [], "seconds": []}
            for i in range(c.faces):
                g = torch.Generator().manual_seed(seed + 100 + i)
                x = model(torch.randn(1, model.num_components, generator=g))[0]
                obs_faces = _cut_faces(x, model.faces, cut)
                obs = torch.zeros(model.num_vertices, dtype=torch.bool)
                obs[obs_faces.reshape(-1)] = True
                scan = Mesh(x + c.noise_std * torch.randn(x.shape, generator=g), obs_faces)
                lm_ok = obs[model.landmark_ids]
                t = time.perf_counter()
                r = fit_scan(model, scan, scan.vertices[model.landmark_ids[lm_ok]], model.landmark_ids[lm_ok],
                             noise_std=c.noise_std, max_iter=c.max_iter)
                out["seconds"].append(time.perf_counter() - t)
                e = (r.reconstruction - x).norm(dim=-1)
                out["fit_observed"].append(float(e[obs].mean()))
                out["fit_missing"].append(float(e[~obs].mean()))
                out["mean_missing"].append(float((model.mean - x).norm(dim=-1)[~obs].mean()))
                ids = torch.nonzero(obs).reshape(-1)
                post = model.posterior(ids, scan.vertices[ids], c.noise_std ** 2)
                out["oracle_missing"].append(float((post.mean - x).norm(dim=-1)[~obs].mean()))
            return out
        res = run.stage(f"cut_{cut}", one)
        results[cut] = {k: float(np.mean(v)) for k, v in res.items()}
        r = results[cut]
        run.log(f"{cut:<12} fit: observed {r['fit_observed']:.2f} mm, missing {r['fit_missing']:.2f} mm | "
                f"oracle posterior {r['oracle_missing']:.2f} | mean shape {r['mean_missing']:.2f} | "
                f"{r['seconds']:.2f} s/fit")
    return {"cuts": results}


def _registration(run: Run, progress: bool) -> dict:
    from .clean import clean_mesh
    from .data import IBUG_CONTROL_23
    from .evaluate.correspondence import held_out_landmark_error
    from .io import load_landmarks, load_mesh

    d = _data(run.cfg)
    c = run.cfg.registration
    template = load_mesh(d / "menpo3d" / "template.ply")
    james = clean_mesh(load_mesh(d / "menpo3d" / "james.obj")).mesh
    lt = load_landmarks(d / "menpo3d" / "template_landmarks_ibug68.npy").points
    lj = load_landmarks(d / "menpo3d" / "james_landmarks_ibug68.npy").points
    ctrl = torch.tensor(c.control_landmarks or list(IBUG_CONTROL_23))

    def one():
        return held_out_landmark_error(template, lt, james, lj, ctrl.tolist(), target="surface",
                                       refine="tps" if c.refine else None)

    res = run.stage("register", one)
    run.log(f"template -> james: held-out landmark error mean {res['mean']:.2f} mm "
            f"({res['found']}/{res['held_out']} found), {res['seconds']:.1f} s")
    return res
