"""Typed run configurations: YAML -> dataclasses, shared defaults, dotted overrides.

A config file is merged over ``base.yaml`` from the same folder (when it exists), then the
command-line overrides ``key.sub=value`` are applied. Unknown keys and wrongly typed values are
errors that name the key and the file, raised before any work starts.
"""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

from .errors import ConfigError

EXPERIMENTS = ("demo", "correspondence_benchmark", "model_quality", "partial_reconstruction", "registration")
#: The correspondence benchmark's methods: the paper's (vertex, inverse TPS), + surface and
#: barycentric localisation, the refined one.
CORRESPONDENCE_METHODS = ("paper", "surface", "refined")


@dataclass
class DemoConfig:
    scans: int = 20
    resolution: int = 320
    face_resolution: int = 96


@dataclass
class CorrespondenceConfig:
    scans: int = 40
    resolution: int = 512
    methods: list = field(default_factory=lambda: ["paper", "surface", "refined"])
    relative_threshold: float = 0.02
    subdivision_levels: int = 2


@dataclass
class ModelConfig:
    shapes: int = 100
    components: int = 20
    ks: list = field(default_factory=lambda: [1, 2, 5, 10, 20])
    missing_fraction: float = 0.1
    specificity_samples: int = 100


@dataclass
class PartialConfig:
    faces: int = 10                       # held-out faces, each scanned and cut in every way
    train_scans: int = 100                # training faces: simulated scans -> correspondence -> model
    train_resolution: int = 256
    test_resolution: int = 512            # ~100k-vertex cylindrical scans
    frontal_resolution: int = 200         # columns across the face of the frontal depth view
    subdivision_levels: int = 1           # reference/model topology: the SFM mesh subdivided
    components: int = 60
    cuts: list = field(default_factory=lambda: ["complete", "left_half", "right_half", "lower_face", "blobs",
                                                "frontal"])
    # fit_scan's and the oracle's observation noise (mm), per model: about each model's mismatch
    # with a scan. The ground-truth model spans a held-out face to ~0.2 mm; the pipeline model's
    # vertices slide by its ~1.7 mm correspondence error. Chosen on 6 tuning faces (seeds 7000+,
    # neither training nor test faces): missing half of half scans, fit / oracle and mean / fit,
    # ground truth at 1.0 / 0.5 / 0.3 / 0.2 mm: 1.45 / 1.15 / 1.09 / 1.07 and 5.6 / 7.3 / 7.8 / 7.9
    # (left half); pipeline (the refinement's defaults) at 2 / 3 / 4 / 6 mm: mean / fit
    # 1.98 / 2.10 / 2.06 / 2.00 (left half), 3 / 4 mm: 2.22 / 2.15 (right half). With the earlier
    # refinement (1.9 mm correspondences) 4 mm was best: 1 / 2 / 4 / 6 / 8 mm gave 1.72 / 1.81 /
    # 1.95 / 1.91 / 1.84.
    noise_std: float = 0.3                # the ground-truth model's
    pipeline_noise_std: float = 3.0       # the pipeline model's
    max_iter: int = 30
    james: bool = True                    # also the real scan with half of the face cut away
    # fit_scan's noise on james: the SFM's own residual there (its landmark RMS after Procrustes
    # is 4.0 mm); with 1 mm the fit overfits the kept half and extrapolates worse than the mean
    james_noise_std: float = 4.0


@dataclass
class RegistrationConfig:
    control_landmarks: list = field(default_factory=list)    # empty: the 23-point iBUG set
    refine: bool = True


@dataclass
class RunConfig:
    """A run: which experiment, its parameters, where data and outputs go."""

    name: str = "run"
    experiment: str = "demo"
    seed: int = 0
    out_root: str = "runs"
    data_dir: Optional[str] = None
    device: str = "cpu"          # torch device of the correspondences and fits (e.g. cuda); scoring on the CPU
    # worker processes for the per-scan work (the demo's cleaning and correspondence, the
    # correspondence benchmark's scans, the partial experiment's training scans and held-out
    # faces), each with its share of torch's threads; CPU only. The other experiments have one item.
    jobs: int = 1
    demo: DemoConfig = field(default_factory=DemoConfig)
    correspondence: CorrespondenceConfig = field(default_factory=CorrespondenceConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    partial: PartialConfig = field(default_factory=PartialConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)


def _yaml_load(path: Path) -> dict:
    import yaml

    if not path.is_file():
        raise ConfigError(f"{path}: config file does not exist")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({e})") from e
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping, got {type(data).__name__}")
    return data


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _coerce(value: Any, tp, key: str, source: str):
    origin = typing.get_origin(tp)
    if origin is typing.Union:                                  # Optional[X]
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _coerce(value, args[0], key, source)
    if tp is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if tp in (int, str, bool) and isinstance(value, tp) and not (tp is int and isinstance(value, bool)):
        return value
    if tp is list and isinstance(value, list):
        return value
    raise ConfigError(f"{source}: key {key!r} must be {getattr(tp, '__name__', tp)}, got {value!r} "
                      f"({type(value).__name__})")


def _build(cls, data: dict, prefix: str, source: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for k in data:
        if k not in names:
            raise ConfigError(f"{source}: unknown key {prefix + str(k)!r} (known: {', '.join(sorted(names))})")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        tp = hints[f.name]
        v = data[f.name]
        if dataclasses.is_dataclass(tp):
            if not isinstance(v, dict):
                raise ConfigError(f"{source}: key {prefix + f.name!r} must be a mapping, got {v!r}")
            kwargs[f.name] = _build(tp, v, prefix + f.name + ".", source)
        else:
            kwargs[f.name] = _coerce(v, tp, prefix + f.name, source)
    return cls(**kwargs)


def _parse_override(text: str) -> tuple[list, Any]:
    import yaml

    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected key=value")
    key, raw = text.split("=", 1)
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError as e:
        raise ConfigError(f"override {text!r}: bad value ({e})") from e
    return key.strip().split("."), value


def load_config(path, overrides: Sequence[str] = ()) -> RunConfig:
    """Read ``path`` over ``base.yaml`` (same folder), apply ``overrides``; validate everything.

    Raises:
        ConfigError: missing file, bad YAML, unknown key, wrong type, unknown experiment, a value
            no run can use (a count below its minimum, a noise of 0, an unknown method or cut), a
            ``data_dir`` that does not exist or a ``device`` this machine lacks (naming the key and
            the file).
    """
    path = Path(path)
    data = _yaml_load(path)
    base = path.parent / "base.yaml"
    if base.is_file() and base.resolve() != path.resolve():
        data = _merge(_yaml_load(base), data)
    for ov in overrides:
        keys, value = _parse_override(ov)
        d = data
        for k in keys[:-1]:
            d = d.setdefault(k, {})
            if not isinstance(d, dict):
                raise ConfigError(f"override {ov!r}: {k!r} is not a section")
        d[keys[-1]] = value
    source = f"{path}" + (f" (with overrides {list(overrides)})" if overrides else "")
    cfg = _build(RunConfig, data, "", source)
    if cfg.experiment not in EXPERIMENTS:
        raise ConfigError(f"{source}: key 'experiment' must be one of {EXPERIMENTS}, got {cfg.experiment!r}")
    if cfg.data_dir is not None and not Path(cfg.data_dir).is_dir():
        raise ConfigError(f"{source}: key 'data_dir': folder {cfg.data_dir!r} does not exist")
    _check_values(cfg, source)
    _check_device(cfg.device, source)
    import torch

    if cfg.jobs > 1 and torch.device(cfg.device).type != "cpu":
        raise ConfigError(f"{source}: key 'jobs' is {cfg.jobs} with device {cfg.device!r}: worker processes run "
                          f"on the CPU (one GPU works through the scans one at a time); set jobs=1 or device=cpu")
    return cfg


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_values(cfg: RunConfig, source: str) -> None:
    """Values of the right type that no run can use (a fit with no noise divides by zero, an
    unknown cut fails when its stage comes): a :class:`ConfigError` naming the key and the file,
    before any work."""
    from .evaluate.reconstruction import CUTS

    def at_least(n):
        return lambda v: v >= n, f"at least {n}"

    positive = (lambda v: v > 0, "positive")                    # NaN fails it too

    def names_of(known):
        return lambda v: bool(v) and set(v) <= set(known), f"a non-empty list of {list(known)}"

    def ibug_rows(v):
        return not v or (len(v) >= 5 and len(set(v)) == len(v) and all(_is_int(r) and 0 <= r < 68 for r in v))

    rules = {
        "seed": at_least(0), "jobs": at_least(1),
        "demo.scans": at_least(3), "demo.resolution": at_least(1), "demo.face_resolution": at_least(19),
        "correspondence.scans": at_least(1), "correspondence.resolution": at_least(1),
        "correspondence.methods": names_of(CORRESPONDENCE_METHODS), "correspondence.relative_threshold": positive,
        "correspondence.subdivision_levels": at_least(0),
        "model.shapes": at_least(3), "model.components": at_least(1),
        "model.ks": (lambda v: bool(v) and all(_is_int(k) and k >= 1 for k in v), "a non-empty list of integers >= 1"),
        "model.missing_fraction": (lambda v: 0 <= v < 1, "in [0, 1)"), "model.specificity_samples": at_least(1),
        "partial.faces": at_least(1), "partial.train_scans": at_least(3), "partial.train_resolution": at_least(1),
        "partial.test_resolution": at_least(1), "partial.frontal_resolution": at_least(1),
        "partial.subdivision_levels": at_least(0), "partial.components": at_least(1),
        "partial.cuts": names_of(CUTS + ("frontal",)), "partial.noise_std": positive,
        "partial.pipeline_noise_std": positive, "partial.max_iter": at_least(1), "partial.james_noise_std": positive,
        "registration.control_landmarks": (ibug_rows, "empty (the 23-point set) or at least 5 distinct iBUG-68 rows "
                                                      "(integers in [0, 67])"),
    }
    for key, (ok, rule) in rules.items():
        section, _, name = key.rpartition(".")
        value = getattr(getattr(cfg, section) if section else cfg, name)
        if not ok(value):
            raise ConfigError(f"{source}: key {key!r} must be {rule}, got {value!r}")


def _check_device(name: str, source: str) -> None:
    """A ``device`` this machine has, or a :class:`ConfigError` naming the key and the file."""
    from ._checks import available_device

    try:
        available_device(name)
    except ValueError as e:
        raise ConfigError(f"{source}: key 'device': {name!r}: {e}") from e


def to_dict(cfg: RunConfig) -> dict:
    return dataclasses.asdict(cfg)
