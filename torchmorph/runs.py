"""Config-driven runs: ``torchmorph run CONFIG.yaml [key=value ...]``.

A run writes to ``<out_root>/<name>/<timestamp>/``: ``config.yaml`` (resolved), ``log.txt``,
``metrics.json``, ``figures/`` and per-stage results under ``stages/``. With ``resume=True`` the
newest unfinished run of that name is continued and finished stages are not redone. Seeds make
runs reproducible. With ``jobs`` > 1 the per-scan work runs in that many worker processes
(:func:`torchmorph._batch.map_items`), each scan's work the same as in one process.
"""
from __future__ import annotations

import copy
import json
import time
from datetime import datetime
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ._batch import BatchJob, map_items
from .align import procrustes
from .config import RunConfig, to_dict
from .data import load_sfm
from .errors import ConfigError, MissingFileError, TorchmorphError
from .io import atomic_write_text
from .structures import Mesh


def _differences(a, b, prefix: str = "") -> list:
    """Dotted keys whose values differ between two config dicts, as ``'key' (was A, now B)``."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            out += _differences(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    if a == b or (isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and list(a) == list(b)):
        return []
    return [f"'{prefix[:-1]}' (was {a!r}, now {b!r})"]


class Run:
    """The folder of one run, its log and its stage cache."""

    def __init__(self, cfg: RunConfig, resume: bool = False):
        import yaml

        root = Path(cfg.out_root) / cfg.name
        prev = sorted(p for p in root.glob("*") if p.is_dir() and not (p / "DONE").exists()) if resume else []
        self.dir = prev[-1] if prev else root / datetime.now().strftime("%Y%m%d-%H%M%S-%f")
        if prev and (self.dir / "config.yaml").is_file():
            # its finished stages were made under its own config: resuming under another would mix them
            was = yaml.safe_load((self.dir / "config.yaml").read_text())
            was = was if isinstance(was, dict) else {"config.yaml": was}
            # the device and the worker count change where the stages run, not what they hold: a
            # GPU run resumes on the CPU, a run in 4 workers in one process
            where = ("device", "jobs")
            diff = _differences({k: v for k, v in was.items() if k not in where},
                                {k: v for k, v in to_dict(cfg).items() if k not in where})
            if diff:
                raise ConfigError(f"cannot resume {self.dir}: its config differs in {', '.join(diff)}; "
                                  f"run without --resume for a new run")
        (self.dir / "stages").mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.dir / "config.yaml", yaml.safe_dump(to_dict(cfg), sort_keys=False))
        self.cfg = cfg

    def log(self, msg: str) -> None:
        print(msg)
        with open(self.dir / "log.txt", "a", encoding="utf-8") as f:
            f.write(msg + "\n")

    def stage(self, key: str, fn: Callable[[], dict]) -> dict:
        """``fn()``'s JSON result, computed once: a finished stage is read back, not redone."""
        res = self.stored(key)
        if res is None:
            t = time.perf_counter()
            res = fn()
            self.store(key, res, time.perf_counter() - t)
        return res

    def stored(self, key: str):
        """Stage ``key``'s result when it is finished (logged as reused), else None."""
        path = self.dir / "stages" / f"{key}.json"
        if not path.is_file():
            return None
        self.log(f"stage {key}: reused")
        return json.loads(path.read_text())

    def store(self, key: str, res: dict, seconds: float) -> None:
        """Record stage ``key``'s result ``res`` (JSON-ready), made in ``seconds``."""
        atomic_write_text(self.dir / "stages" / f"{key}.json", json.dumps(res, indent=1))
        self.log(f"stage {key}: {seconds:.1f} s")

    def log_workers(self) -> None:
        """Say in the log how the run's ``jobs`` > 1 share the work (nothing for 1: this process)."""
        if self.cfg.jobs > 1:
            threads = max(1, torch.get_num_threads() // self.cfg.jobs)
            self.log(f"{self.cfg.jobs} worker processes of {threads} torch thread{'s' * (threads > 1)} each: the "
                     f"times per scan are a worker's")

    def finish(self, metrics: dict) -> Path:
        atomic_write_text(self.dir / "metrics.json", json.dumps(metrics, indent=1))
        atomic_write_text(self.dir / "DONE", "")
        self.log(f"finished: {self.dir / 'metrics.json'}")
        return self.dir


#: The shared data files each experiment reads, under the data folder (the demo needs none).
_SFM = "sfm/sfm_shape_3448.npz"
_JAMES = ("menpo3d/james.obj", "menpo3d/james_landmarks_ibug68.npy")
_DATA_FILES = {"correspondence_benchmark": (_SFM,), "model_quality": (_SFM,), "partial_reconstruction": (_SFM,),
               "registration": ("menpo3d/template.ply", "menpo3d/template_landmarks_ibug68.npy") + _JAMES}


def _data(cfg: RunConfig) -> Path:
    """The data folder of ``cfg`` (its ``data_dir``, else $TORCHMORPH_DATA or ``../shared/data``),
    holding every file its experiment reads, else a :class:`MissingFileError` naming the first
    missing one."""
    from .data import data_dir
    from .data.paths import ENV_VAR

    d = Path(cfg.data_dir) if cfg.data_dir else data_dir()
    need = _DATA_FILES.get(cfg.experiment, ()) + (_JAMES if cfg.experiment == "partial_reconstruction"
                                                   and cfg.partial.james else ())
    missing = [f for f in need if not (d / f).is_file()]
    if missing:
        how = "its data_dir" if cfg.data_dir else f"${ENV_VAR} or the config's data_dir"
        raise MissingFileError(d / missing[0], message=f"face data file of the {cfg.experiment} experiment does not "
                                                       f"exist ({len(missing)} of its {len(need)} files missing; point "
                                                       f"{how} to the data folder)")
    return d


def run_config(cfg: RunConfig, resume: bool = False, progress: bool = True) -> Path:
    """Execute ``cfg``; returns the run folder."""
    torch.manual_seed(cfg.seed)
    if cfg.experiment != "demo":
        _data(cfg)                                   # a missing data file: before the run folder is made
    run = Run(cfg, resume)
    run.log(f"run {cfg.name} ({cfg.experiment}) in {run.dir}")
    metrics = {"demo": _demo, "correspondence_benchmark": _correspondence, "model_quality": _model_quality,
               "partial_reconstruction": _partial, "registration": _registration}[cfg.experiment](run, progress)
    return run.finish(metrics)


def _demo(run: Run, progress: bool) -> dict:
    from .workflow import run_demo

    c = run.cfg.demo
    return run_demo(run.dir / "demo", c.scans, c.resolution, c.face_resolution, run.cfg.seed, progress=progress,
                    log=run.log, device=run.cfg.device, jobs=run.cfg.jobs)


def _sfm(run: Run):
    return load_sfm(_data(run.cfg) / _SFM)


def _correspondence(run: Run, progress: bool) -> dict:
    from .evaluate.correspondence import HEADER, format_row, summarize

    c = run.cfg.correspondence
    job = _BenchmarkScan(run.cfg)                     # the data and the reference, checked here first
    results = {i: res for i in range(c.scans) if (res := run.stored(f"scan_{i:03d}")) is not None}
    run.log_workers()

    def done(i: int, made: tuple) -> None:
        results[i] = made[0]
        run.store(f"scan_{i:03d}", made[0], made[1])

    map_items(job, [i for i in range(c.scans) if i not in results], run.cfg.jobs, done,
              label=lambda i: f"scan {i}")
    rows = {m: [] for m in c.methods}
    times = {m: [] for m in c.methods}
    for i in range(c.scans):
        for m in c.methods:
            r = dict(results[i][m])
            times[m].append(r.pop("seconds"))
            r["err"] = np.asarray(r["err"])
            rows[m].append(r)
    summary = {m: summarize(rows[m], times[m]) for m in c.methods}
    run.log(HEADER)
    for m in c.methods:
        run.log(format_row(m, summary[m]))
    return {"methods": summary, "scans": c.scans, "resolution": c.resolution}


class _SFMReferenceJob(BatchJob):
    """Work on simulated SFM scans against the run's reference (``args``: the :class:`RunConfig`):
    the SFM, the reference (subdivided ``levels(cfg)`` times) moved to the run's device and
    prepared for the refinement, built once per process."""

    @staticmethod
    def levels(cfg: RunConfig) -> int:
        raise NotImplementedError

    def setup(self) -> None:
        from .correspond import RefineConfig, prepare_reference
        from .evaluate.correspondence import sfm_reference

        cfg = self.args
        self.sfm = load_sfm(_data(cfg) / _SFM)
        self.sub, self.reference, ref_lm = sfm_reference(self.sfm, self.levels(cfg), cfg.seed)
        self.refine = RefineConfig(seed=cfg.seed)       # the run's seed for the reference's and the scans' samples
        dev = torch.device(cfg.device)
        self.ref_d, self.ref_lm_d = self.reference.to(dev), ref_lm.to(dev)    # the reference moved once
        self.prepared = prepare_reference(self.ref_d.vertices, self.ref_d.faces, self.ref_lm_d, self.refine)


class _BenchmarkScan(_SFMReferenceJob):
    """Scan ``i`` of the correspondence benchmark, corresponded by each method: ``({method: its
    scores and seconds}, seconds in all)``, JSON-ready."""

    @staticmethod
    def levels(cfg: RunConfig) -> int:
        return cfg.correspondence.subdivision_levels

    def __call__(self, i: int) -> tuple:
        from .correspond import correspond
        from .evaluate.correspondence import make_case, score

        cfg, c, dev = self.args, self.args.correspondence, torch.device(self.args.device)
        start = time.perf_counter()
        face = self.sub(self.sfm.sample(1, seed=cfg.seed + i)[0])
        case = make_case(face, self.sub.faces, self.sfm.control_landmarks(face), c.resolution,
                         seed=10_000 + cfg.seed + i)
        methods = {"paper": dict(target="vertex", localize="inverse_tps"),
                   "surface": dict(target="surface", localize="barycentric"), "refined": dict(refine=self.refine)}
        out = {}
        for m in c.methods:
            t = time.perf_counter()
            corr = correspond(self.ref_d, self.ref_lm_d, case.scan.to(dev), case.landmarks.to(dev),
                              relative_threshold=c.relative_threshold,
                              prepared=self.prepared if m == "refined" else None, **methods[m]).to("cpu")
            r = score(case, corr, self.reference.num_vertices)
            r["err"] = r["err"].tolist()
            r.pop("ids")                                # not used by the run; keeps the stage file small
            out[m] = dict(r, seconds=time.perf_counter() - t)
        return out, time.perf_counter() - start


def _model_quality(run: Run, progress: bool) -> dict:
    from .evaluate import compactness, generalization, specificity
    from .evaluate.figures import plot_curves
    from .io import load_sfm_model
    from .model import fit_pca

    c, seed = run.cfg.model, run.cfg.seed
    sfm = load_sfm_model(_data(run.cfg) / _SFM)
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


def _partial(run: Run, progress: bool) -> dict:
    """Partial-scan reconstruction: models from simulated training scans (the full pipeline, and
    ground-truth correspondences), fitted to cut scans of held-out faces; then the real scan."""
    c = run.cfg.partial
    mdir = run.dir / "models"
    run.log_workers()
    built = run.stage("models", lambda: _partial_models(run, mdir))
    run.log(f"models: {built['scans']} training scans corresponded (coverage {built['coverage']:.1%}, error "
            f"{built['correspondence_error_mm']:.2f} mm, {built['correspond_seconds']:.1f} s/scan); "
            f"{built['model_vertices']} vertices, {built['components']} components")
    rows = {cut: res["rows"] for cut in c.cuts if (res := run.stored(f"cut_{cut}")) is not None}
    todo = [(cut, i) for cut in c.cuts if cut not in rows for i in range(c.faces)]
    made = {cut: {} for cut, _ in todo}

    def done(item: tuple, result: tuple) -> None:
        (cut, i), (row, notes, seconds) = item, result
        for note in notes:
            run.log(note)
        made[cut][i] = row, seconds
        if len(made[cut]) == c.faces:                   # the cut's stage: all its faces, in order
            rows[cut] = [made[cut][k][0] for k in range(c.faces)]
            run.store(f"cut_{cut}", {"rows": rows[cut]}, sum(t for _, t in made[cut].values()))

    if todo:
        map_items(_HeldOutFace(dict(cfg=run.cfg, models=str(mdir), keep=built["keep"])), todo, run.cfg.jobs, done,
                  label=lambda it: f"held-out face {it[1]} ({it[0]})")
    results = {cut: {k: float(np.mean([r[k] for r in rows[cut]])) for k in rows[cut][0]} for cut in c.cuts}
    run.log(_partial_table(results))
    if c.james:
        results["james"] = run.stage("james", lambda: _partial_james(run))
        j = results["james"]
        run.log(f"james, subject's left half cut away ({j['missing_fraction']:.0%} of the scan; SFM, "
                f"{j['components']} components, {j['fit_landmarks']} landmarks in the fit):\n"
                f"  cut-away half, distance to the real surface: fit to the cut scan {j['cut_fit_mean']:.2f} mm "
                f"(p95 {j['cut_fit_p95']:.2f}) | fit to the complete scan {j['complete_fit_mean']:.2f} "
                f"(p95 {j['complete_fit_p95']:.2f}) | landmark-posed mean {j['mean_shape_mean']:.2f} "
                f"(p95 {j['mean_shape_p95']:.2f})\n"
                f"  its {j['held_out_landmarks']} annotated landmarks: {j['cut_fit_landmark_mean']:.2f} | "
                f"{j['complete_fit_landmark_mean']:.2f} | {j['mean_shape_landmark_mean']:.2f} mm; "
                f"{j['seconds']:.1f} s/fit")
    return {"cuts": results, "models": built}


def _on(model, device: torch.device):
    """``model`` itself where it already is on ``device``, else a copy there (``nn.Module.to``
    would move the caller's model in place, and the baselines beside a fit use it on the CPU)."""
    return model if model.mean.device == device else copy.deepcopy(model).to(device)


class _TrainingScan(_SFMReferenceJob):
    """Training scan ``j`` of the partial experiment, simulated and corresponded with refinement:
    ``{"points", "valid", "face"}`` (numpy arrays: the correspondence and the true face), its error
    against the truth and its seconds, or ``{"skipped": reason}``."""

    @staticmethod
    def levels(cfg: RunConfig) -> int:
        return cfg.partial.subdivision_levels

    def __call__(self, j: int) -> dict:
        from .correspond import correspond
        from .evaluate.correspondence import make_case

        cfg, dev = self.args, torch.device(self.args.device)
        face = self.sub(self.sfm.sample(1, seed=cfg.seed + 1000 + j)[0])
        # one scanner, one unit: training scans differ by a rigid motion only
        try:
            case = make_case(face, self.sub.faces, self.sfm.control_landmarks(face), cfg.partial.train_resolution,
                             seed=20_000 + cfg.seed + j, scale=(1.0, 1.0))
        except TorchmorphError as e:                                # as build_model: report, skip
            return {"skipped": str(e)}
        t = time.perf_counter()
        corr = correspond(self.ref_d, self.ref_lm_d, case.scan.to(dev), case.landmarks.to(dev), refine=self.refine,
                          prepared=self.prepared).to("cpu")
        seconds = time.perf_counter() - t
        truth = case.transform.to(torch.float64).apply(face.double()[None])[0]
        err = float((corr.points.double() - truth).norm(dim=-1)[corr.valid].mean())
        return {"points": corr.points.numpy(), "valid": corr.valid.numpy(), "face": face.numpy(), "error": err,
                "seconds": seconds}


def _partial_models(run: Run, mdir: Path) -> dict:
    """The partial experiment's two models, saved in ``mdir``: from the training scans' refined
    correspondences (the pipeline) and from their true correspondences."""
    from .io import save_model
    from .model import fit_pca
    from .workflow import model_from_correspondences

    c = run.cfg.partial
    job = _TrainingScan(run.cfg)                      # the data and the reference, checked here first
    made = {}
    map_items(job, list(range(c.train_scans)), run.cfg.jobs, made.__setitem__, label=lambda j: f"training scan {j}")
    pts, masks, truths, errs, secs, skipped = [], [], [], [], [], {}
    for j in range(c.train_scans):
        r = made[j]
        if "skipped" in r:
            run.log(f"training scan {j} skipped: {r['skipped']}")
            skipped[j] = r["skipped"]
            continue
        pts.append(torch.from_numpy(r["points"]))
        masks.append(torch.from_numpy(r["valid"]))
        truths.append(torch.from_numpy(r["face"]))
        errs.append(r["error"])
        secs.append(r["seconds"])
    pipeline, keep, _ = model_from_correspondences(job.reference, torch.stack(pts).float(), torch.stack(masks),
                                                   c.components)
    truth_model = fit_pca(torch.stack(truths)[:, keep], pipeline.faces, n_components=c.components, align="gpa")
    mdir.mkdir(exist_ok=True)
    save_model(mdir / "pipeline.pt", pipeline)
    save_model(mdir / "ground_truth.pt", truth_model)
    return {"keep": torch.nonzero(keep).reshape(-1).tolist(), "scans": len(pts),
            "coverage": float(torch.stack(masks).float().mean()),
            "correspondence_error_mm": float(np.mean(errs)), "correspond_seconds": float(np.mean(secs)),
            "model_vertices": pipeline.num_vertices, "components": pipeline.num_components, "skipped": skipped}


class _HeldOutFace(BatchJob):
    """Held-out face ``i`` of the partial experiment, an item ``(cut, i)``: scanned, cut and
    reconstructed by each model (``args``: ``cfg``, the :class:`RunConfig`; ``models``, the folder
    of the two saved models; ``keep``, the reference vertices they have). ``(row, log lines,
    seconds)``: its errors next to the oracle, surface-oracle and mean-shape baselines (one row of
    the experiment's table). The models, on the run's device for ``fit_scan``, are loaded once per process."""

    def setup(self) -> None:
        from .evaluate.correspondence import sfm_reference
        from .io import load_model

        cfg, mdir = self.args["cfg"], Path(self.args["models"])
        self.sfm = load_sfm(_data(cfg) / _SFM)
        self.sub, reference, _ = sfm_reference(self.sfm, cfg.partial.subdivision_levels, cfg.seed)
        self.models = {"pipeline": load_model(mdir / "pipeline.pt"), "ground_truth": load_model(mdir / "ground_truth.pt")}
        self.keep = torch.tensor(self.args["keep"])
        remap = torch.full((reference.num_vertices,), -1, dtype=torch.int64)
        remap[self.keep] = torch.arange(self.keep.numel())
        self.lm_ids = remap[self.sfm.control_vertex_ids()]          # subdivision keeps the original vertices first
        self.fitted = {k: _on(m, torch.device(cfg.device)) for k, m in self.models.items()}   # what fit_scan gets

    def __call__(self, item: tuple) -> tuple:
        from .evaluate.correspondence import make_case
        from .evaluate.reconstruction import (cut_scan, observed_vertices, oracle_posterior, posed_mean,
                                             split_errors, surface_oracle_posterior)
        from .fit import fit_scan
        from .ops import SurfaceIndex

        start, (cut, i) = time.perf_counter(), item
        cfg = self.args["cfg"]
        c, seed, dev, sub, notes = cfg.partial, cfg.seed, torch.device(cfg.device), self.sub, []
        face = sub(self.sfm.sample(1, seed=seed + 5000 + i)[0])
        frontal = cut == "frontal"
        for attempt in range(10):                   # a landmark in a scanner hole: scan again
            try:
                case = make_case(face, sub.faces, self.sfm.control_landmarks(face),
                                 c.frontal_resolution if frontal else c.test_resolution,
                                 seed=30_000 + seed + i + 1000 * attempt, view="frontal" if frontal else "cylindrical")
                break
            except TorchmorphError as e:
                notes.append(f"held-out face {i} ({cut}): scan rejected ({e}); scanning again")
        else:
            raise TorchmorphError(f"held-out face {i}: no usable scan in 10 attempts")
        T = case.transform.to(torch.float64)
        part, ids, info = cut_scan(case.scan, T.inverse().apply(case.true_points), "complete" if frontal else cut,
                                   seed=seed + i)
        truth = T.apply(face.double()[self.keep][None])[0]
        observed = observed_vertices(truth, Mesh(torch.nan_to_num(case.true_points[ids]), part.faces), case.spacing)
        obs_ids = torch.nonzero(observed).reshape(-1)
        # landmarks picked where the scan still is (those of a cut-away part are unknown)
        lm, lm_ids = case.landmarks.points, self.lm_ids
        lm_ok = (lm_ids >= 0) & observed_vertices(lm.double(), part, 2 * case.spacing)
        row = {"scan_vertices": part.num_vertices, "missing_fraction": info["missing_fraction"],
               "observed_model_vertices": float(observed.float().mean())}
        truth_surface = SurfaceIndex(truth, self.models["pipeline"].faces)   # both models share the topology
        for name, model in self.models.items():
            t = time.perf_counter()
            noise = c.pipeline_noise_std if name == "pipeline" else c.noise_std
            r = fit_scan(self.fitted[name], part.to(dev), lm[lm_ok].to(dev), lm_ids[lm_ok].to(dev), noise_std=noise,
                         max_iter=c.max_iter, seed=seed + i).to("cpu")
            row[f"{name}_seconds"] = time.perf_counter() - t
            row[f"{name}_iterations"] = len(r.history)
            for k, v in split_errors(r.reconstruction, truth, observed, T, truth_surface).items():
                row[f"{name}_fit_{k}"] = v
            for base, x in (("oracle", oracle_posterior(model, obs_ids, truth[obs_ids], noise)),
                            ("surface_oracle", surface_oracle_posterior(model, obs_ids, truth, noise)),
                            ("mean", posed_mean(model, obs_ids, truth[obs_ids]))):
                for k, v in split_errors(x, truth, observed, T, truth_surface).items():
                    row[f"{name}_{base}_{k}"] = v
        return row, notes, time.perf_counter() - start


def _partial_table(results: dict) -> str:
    """Observed and missing part: fit_scan, the oracle posterior (known correspondences), the
    surface oracle (the true surface, unknown correspondences), the posed mean; mean (p95) mm to
    the true vertices; then, on the missing part, the distance to the true surface."""
    head = (f"{'cut':<11} {'model':<13}| {'observed: fit':>13} {'oracle':>7} {'s-orc':>6} {'fit/orc':>7} "
            f"{'fit/s-orc':>9} | {'missing: fit':>12} {'p95':>6} {'oracle':>7} {'p95':>6} {'s-orc':>6} {'mean':>6} "
            f"{'fit/orc':>7} {'fit/s-orc':>9} {'mean/fit':>8} | {'to surface: fit':>15} {'oracle':>7} {'mean':>6} "
            f"{'mean/fit':>8} | {'s/fit':>5}  (mm)")
    lines = [head]
    for cut, r in results.items():
        if cut == "james":
            continue
        for m in ("pipeline", "ground_truth"):
            def g(k, m=m):
                return r.get(f"{m}_{k}", float("nan"))
            fo, fm = g("fit_observed_mean"), g("fit_missing_mean")
            lines.append(f"{cut:<11} {m:<13}| {fo:13.2f} {g('oracle_observed_mean'):7.2f} "
                         f"{g('surface_oracle_observed_mean'):6.2f} {fo / g('oracle_observed_mean'):7.2f} "
                         f"{fo / g('surface_oracle_observed_mean'):9.2f} | {fm:12.2f} {g('fit_missing_p95'):6.2f} "
                         f"{g('oracle_missing_mean'):7.2f} {g('oracle_missing_p95'):6.2f} "
                         f"{g('surface_oracle_missing_mean'):6.2f} {g('mean_missing_mean'):6.2f} "
                         f"{fm / g('oracle_missing_mean'):7.2f} {fm / g('surface_oracle_missing_mean'):9.2f} "
                         f"{g('mean_missing_mean') / fm:8.2f} | "
                         f"{g('fit_missing_surface_mean'):15.2f} {g('oracle_missing_surface_mean'):7.2f} "
                         f"{g('mean_missing_surface_mean'):6.2f} "
                         f"{g('mean_missing_surface_mean') / g('fit_missing_surface_mean'):8.2f} | {g('seconds'):5.2f}")
    return "\n".join(lines)


def _partial_james(run: Run) -> dict:
    """The real scan james, with the subject's left half of the face cut away, reconstructed by
    the SFM; scored at the annotated iBUG landmarks of the cut-away half (not used in the fit)
    and by the distance of the reconstructed cut-away half to the real (uncut) surface."""
    from .clean import clean_mesh
    from .data import IBUG_CONTROL_23
    from .evaluate.reconstruction import cut_scan, posed_mean
    from .fit import fit_scan
    from .io import load_landmarks, load_mesh
    from .ops import SurfaceIndex

    c, d, dev = run.cfg.partial, _data(run.cfg), torch.device(run.cfg.device)
    sfm = _sfm(run)
    model = sfm.model()
    james = clean_mesh(load_mesh(d / "menpo3d" / "james.obj")).mesh
    lj = load_landmarks(d / "menpo3d" / "james_landmarks_ibug68.npy").points.to(james.vertices.dtype)
    ctrl = torch.tensor(IBUG_CONTROL_23)
    # james -> SFM frame from the control landmarks decides the cut (x > 0: the subject's left)
    T0 = procrustes(lj[ctrl].double()[None], model.mean[sfm.control_vertex_ids()].double()[None])
    part, _, info = cut_scan(james, T0.apply(james.vertices.double()[None])[0], "left_half")   # x > 0 goes
    lm_x = T0.apply(lj.double()[None])[0][:, 0]
    fit_ctrl = ctrl[lm_x[ctrl] < 0]                                     # landmarks still on the scan
    gap = SurfaceIndex(part.vertices, part.faces).query(lj[fit_ctrl]).distances
    if bool((gap > 10.0).any()):                                        # the cut and the landmarks disagree
        raise TorchmorphError(f"james: fit landmarks up to {float(gap.max()):.1f} mm off the cut scan")
    defined = sfm.landmarks_ibug68 >= 0
    held = torch.tensor([r for r in range(68) if defined[r] and lm_x[r] > 5 and r not in set(ctrl.tolist())])
    ids_all, ids_fit = sfm.landmarks_ibug68, sfm.control_vertex_ids()[lm_x[ctrl] < 0]
    surface = SurfaceIndex(james.vertices, james.faces)
    out = {"components": model.num_components, "missing_fraction": info["missing_fraction"],
           "held_out_landmarks": len(held), "fit_landmarks": len(fit_ctrl)}
    fits, model_d = {}, _on(model, dev)
    for name, scan, lm_rows, lm_ids in (("complete", james, ctrl, sfm.control_vertex_ids()),
                                        ("cut", part, fit_ctrl, ids_fit)):
        t = time.perf_counter()
        fits[name] = fit_scan(model_d, scan.to(dev), lj[lm_rows].to(dev), lm_ids.to(dev),
                              noise_std=c.james_noise_std, max_iter=c.max_iter).to("cpu")
        out[f"{name}_seconds"] = time.perf_counter() - t
    out["seconds"] = out["cut_seconds"]
    mean_posed = posed_mean(model, ids_fit, lj[fit_ctrl])
    # the cut-away half of the face: model vertices on the subject's left, where the complete
    # fit lies on the real surface (not beyond the scan, e.g. under the chin)
    rec_c = fits["complete"].reconstruction
    d_c = surface.query(rec_c).distances
    region = (model.mean[:, 0] > 5) & (d_c < 5.0)
    out["region_vertices"] = int(region.sum())
    for name, x in (("complete_fit", rec_c), ("cut_fit", fits["cut"].reconstruction), ("mean_shape", mean_posed)):
        dist = surface.query(x[region].to(james.vertices.dtype)).distances.double()
        lm_err = (x[ids_all[held]].double() - lj[held].double()).norm(dim=-1)
        out[f"{name}_mean"], out[f"{name}_p95"] = float(dist.mean()), float(torch.quantile(dist, 0.95))
        out[f"{name}_landmark_mean"] = float(lm_err.mean())
    return out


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
                                       refine="tps" if c.refine else None, device=run.cfg.device)

    res = run.stage("register", one)
    run.log(f"template -> james: held-out landmark error mean {res['mean']:.2f} mm "
            f"({res['found']}/{res['held_out']} found), {res['seconds']:.1f} s")
    return res
