"""End-to-end model building: clean -> reference -> correspond -> PCA -> evaluate -> files.

:func:`build_model` is what ``torchmorph build`` and ``torchmorph demo`` run. It calls the
stages with plain arguments, writes every result atomically, and resumes: a stage whose
output file exists is not redone (delete the file, or pass ``overwrite=True``, to redo it).
"""
from __future__ import annotations

import json
import time
from collections import Counter
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Callable, Optional, Sequence, Union

import numpy as np
import torch

from ._batch import BatchJob, exclusive, fingerprint, map_items, reported_warnings, set_aside, stale_note
from ._checks import available_device
from .clean import clean_mesh
from .align import aligned_residuals, check_landmarks, landmark_size, mirror_ratio, row_labels
from .align.outliers import MIRROR_RMS_SHARE
from .align.tps import MIN_CONTROL_POINTS
from .data.sfm import IBUG_CONTROL_23
from .correspond import RefineConfig, correspond, prepare_reference, select_reference
from .evaluate import compactness, generalization, specificity
from .evaluate.figures import plot_curves, plot_error_map, plot_modes
from .errors import LandmarkError, LandmarkWarning, TorchmorphError
from .io import atomic_write_text, load_mesh, save_correspondence, save_landmarks, save_mesh, save_model
from .io.meshes import mesh_file_counts
from .model import align_shapes, fit_pca
from .ops import nearest_neighbors
from .structures import Landmarks, Mesh, compute_face_normals


@dataclass
class BuildOptions:
    """Options of :func:`build_model` (each maps to a stage's keyword arguments)."""

    clean: bool = True
    clean_steps: dict = field(default_factory=dict)
    reference: object = "fewest_vertices"        # rule (see select_reference), a scan's name, or its index
    refine: bool = True
    relative_threshold: float = 0.02
    target: str = "surface"
    n_components: object = 0.98                  # int, variance fraction, or None
    align: str = "gpa"
    metric_ks: Sequence[int] = (1, 2, 3, 5, 8, 12, 16)
    specificity_samples: int = 100
    modes_in_figure: int = 3
    seed: int = 0
    overwrite: bool = False
    device: str = "cpu"                          # of the correspondence stage (cleaning and PCA: the CPU)
    jobs: int = 1                                # scans cleaned / corresponded at once, in worker processes
    keep_size_outliers: bool = False             # keep scans in other units (see unit_outliers)
    control_points: Optional[tuple] = None       # the landmarks the correspondence uses (parse_control_points)


def match_landmarks(names: Sequence[str], landmarks: Sequence[Landmarks]) -> list:
    """The scans' landmarks in one order, so that row ``i`` is the same point on every scan.

    Named landmarks are matched by name: every scan keeps the names it has, in one order (the
    first scan's, then the names the others add, in the order they come). A scan may lack some
    (an occluded ear, a file of the landmarks visible on it): it is corresponded with the
    reference's landmarks it has (:func:`landmarks_in_common`), and compared with the other
    scans (:func:`unit_outliers`, :func:`mirrored_scans`, the medoid reference) on the names
    both have. Unnamed ones are taken in file order, and their counts must agree; where some
    scans' are named and others' not, all are taken in order, and the named ones must agree on
    names and order.

    Raises:
        LandmarkError: (unnamed) counts that differ, or named ones that disagree among unnamed
        ones, naming the first scan that differs.
    """
    if not landmarks:
        return []
    if all(lm.names for lm in landmarks):
        order = _name_order(landmarks)
        return [lm.select([n for n in order if n in lm.names]) for lm in landmarks]
    named = [(name, lm.names) for name, lm in zip(names, landmarks) if lm.names]
    if named:                       # some named, some not: all by order, which the names must then agree on
        plain = next(name for name, lm in zip(names, landmarks) if not lm.names)
        for name, n in named[1:]:
            if n != named[0][1]:
                raise LandmarkError(f"{name} names its landmarks otherwise than {named[0][0]} (other names or "
                                    f"another order), and {plain}'s are unnamed, so all are matched by order; "
                                    f"name the landmarks of every scan, or of none")
    counts = [len(lm) for lm in landmarks]
    for name, n in zip(names, counts):
        if n != counts[0]:
            raise LandmarkError(f"{name} has {n} landmarks, {names[0]} has {counts[0]} (unnamed landmarks are "
                                f"matched by order, so their counts must agree; name them to match by name)")
    return list(landmarks)


def _name_order(landmarks: Sequence[Landmarks]) -> list:
    """All the names of named ``landmarks``, each once: the first set's order, then the names
    the others add, in the order they come (:func:`match_landmarks`' order)."""
    return list(dict.fromkeys(n for lm in landmarks for n in lm.names))


def _lacking(n: str, names: Sequence[str], landmarks: Sequence[Landmarks]) -> str:
    """Which of the scans ``names`` lack landmark ``n`` (the first three, and how many in all)."""
    lack = [name for name, lm in zip(names, landmarks) if n not in lm.names]
    who = ", ".join(map(str, lack[:3])) + (f" and {len(lack) - 3} more" if len(lack) > 3 else "")
    return f"{n!r} is not on {who} (on {len(landmarks) - len(lack)} of {len(landmarks)} scans)"


def shared_rows(landmarks: Landmarks, other: Landmarks) -> tuple:
    """``(points, other's points)`` row for row on the names both sets have, in ``other``'s
    order; unnamed on either side: both as they are (matched by order)."""
    if not (landmarks.names and other.names):
        return landmarks.points, other.points
    both = [n for n in other.names if n in landmarks.names]
    return landmarks.select(both).points, other.select(both).points


def _shared_counts(landmarks: Sequence[Landmarks]) -> list:
    """Per scan, how many of its landmark names the other scans have (summed over them); unnamed
    landmarks count as shared in full."""
    if not all(lm.names for lm in landmarks):
        return [len(landmarks[0]) * (len(landmarks) - 1)] * len(landmarks)
    on = Counter(n for lm in landmarks for n in lm.names)            # how many scans have each name
    return [sum(on[n] - 1 for n in lm.names) for lm in landmarks]    # O(scans x names), not pairs


def _anchor(landmarks: Sequence[Landmarks]) -> int:
    """The scan the others are compared with: the first of those whose landmarks the others
    share most (the first scan, where all files name the same landmarks)."""
    shared = _shared_counts(landmarks)
    return shared.index(max(shared))


def landmark_lines(names: Sequence[str], landmarks: Sequence[Landmarks], ref_i: int) -> list:
    """The log lines of named landmarks not on every scan (:func:`match_landmarks`' rows), given
    the reference ``ref_i``: left out where the reference lacks it, else which scans go without."""
    if not all(lm.names for lm in landmarks):
        return []
    ref = landmarks[ref_i]
    lines = []
    for n in _name_order(landmarks):
        if all(n in lm.names for lm in landmarks):
            continue
        if n not in ref.names:
            lines.append(f"landmark left out: {_lacking(n, names, landmarks)}, the reference {names[ref_i]} "
                         f"among them (a reference with it: --reference STEM)")
        else:
            lines.append(f"landmark not on every scan: {_lacking(n, names, landmarks)}; they are corresponded "
                         f"without it")
    return lines


def landmarks_in_common(ref_lm: Landmarks, lm: Landmarks, what) -> tuple:
    """``(the reference's landmarks, the scan's, the reference's names the scan lacks)``, row for
    row. A named file may hold only some of the reference's landmarks (a scan annotated where
    they are visible, as the Bosphorus database's files are): then the reference's that it names
    (in the reference's order, at least :data:`~torchmorph.align.tps.MIN_CONTROL_POINTS`) and
    the scan's of those names, the others named in a :class:`~torchmorph.errors.LandmarkWarning`
    starting with ``what`` (the scan's file or name); the scan's names the reference lacks are
    dropped. Unnamed on either side: both as they are (matched by order).

    Raises:
        LandmarkError: fewer than ``MIN_CONTROL_POINTS`` in common, starting with ``what``.
    """
    import warnings

    if not (lm.names and ref_lm.names):
        return ref_lm, lm, []
    have = [n for n in ref_lm.names if n in lm.names]
    missing = [n for n in ref_lm.names if n not in lm.names]
    if len(have) < MIN_CONTROL_POINTS:
        raise LandmarkError(f"{what}: lacks the reference's landmarks (named landmarks are matched by name): it "
                            f"names {len(have)} of them {have}, the thin-plate spline needs {MIN_CONTROL_POINTS} or "
                            f"more; missing {missing}")
    if missing:
        warnings.warn(f"{what}: {len(missing)} of the reference's {len(ref_lm.names)} landmarks are not in the "
                      f"file; corresponded with the other {len(have)}: missing {missing}", LandmarkWarning)
    return (ref_lm.select(have) if missing else ref_lm), lm.matched_to(have), missing


#: Named subsets of iBUG-68 landmark files (0-based rows) for ``control_points``: ``ibug23`` the
#: 23 control points of the SFM benchmark (:data:`~torchmorph.data.sfm.IBUG_CONTROL_23`: around
#: the eyes, nose, mouth, brows, jaw ends and chin, the paper's ~23); ``ibug68-inner`` all but the
#: jaw contour between the jaw ends (rows 1-15, an outline traced in 2-D rather than 3-D points:
#: 11-12 mm from where the template's fall on james). Measured on template -> james, refined,
#: held-out inner landmarks (4 folds of the 31 off the jaw line and not in ``ibug23``): controls
#: ``ibug23`` 2.13 mm, all 68 1.69, ``ibug68-inner`` 1.53.
CONTROL_PRESETS = {"ibug23": IBUG_CONTROL_23, "ibug68-inner": (0, 16, *range(17, 68))}


def parse_control_points(spec: Optional[str]) -> Optional[tuple]:
    """``--control-points``: a preset of :data:`CONTROL_PRESETS`, or a comma-separated list of
    landmark names or 0-based rows (mixed: each item an integer is a row). None: all."""
    if spec is None:
        return None
    spec = spec.strip()
    if spec in CONTROL_PRESETS:
        return (spec,)
    keys = tuple(k.strip() for k in spec.split(",") if k.strip())
    if not keys:
        raise ValueError(f"control points {spec!r}: no names or rows (presets: {', '.join(CONTROL_PRESETS)})")
    return tuple(int(k) if k.lstrip("-").isdigit() else k for k in keys)


def control_rows(landmarks: Landmarks, keys: Optional[tuple], what: str) -> Optional[list]:
    """The rows of ``landmarks`` (``what``'s, named in errors) that ``keys``
    (:func:`parse_control_points`) select, in that order; None for all.

    Raises:
        LandmarkError: a preset on a file without 68 landmarks, an unknown name, a row out of
            range, a row twice, or fewer than 5 rows (a TPS needs them).
    """
    if keys is None:
        return None
    if len(keys) == 1 and keys[0] in CONTROL_PRESETS:
        if len(landmarks) != 68:
            raise LandmarkError(f"{what}: control points {keys[0]!r} are rows of iBUG-68 files; it has "
                                f"{len(landmarks)} landmarks")
        rows = list(CONTROL_PRESETS[keys[0]])
    else:
        rows = []
        for k in keys:
            if isinstance(k, str):
                if not landmarks.names or k not in landmarks.names:
                    raise LandmarkError(f"{what}: no landmark named {k!r} for the control points (its names: "
                                        f"{list(landmarks.names) if landmarks.names else 'none, pass rows'})")
                rows.append(landmarks.names.index(k))
            elif not 0 <= k < len(landmarks):
                raise LandmarkError(f"{what}: control point row {k} out of range for {len(landmarks)} landmarks")
            else:
                rows.append(k)
    if len(set(rows)) != len(rows):
        raise LandmarkError(f"{what}: control points name a landmark twice: {list(keys)}")
    if len(rows) < 5:
        raise LandmarkError(f"{what}: {len(rows)} control points; the thin-plate spline needs at least 5")
    return rows


def size_outliers(names: Sequence[str], scales: Sequence[float], factor: float = 1.5) -> dict:
    """Scans whose size differs from the median scan's by more than ``factor`` (either way):
    ``{name: size / median size}``. ``scales`` are the scan -> reference Procrustes scales (a
    scan twice the size has half the scale). Faces differ in size by about 10%; a factor of
    1000 is other units. None among fewer than 3 scans (no median to speak of)."""
    if len(scales) < 3:
        return {}
    med = float(np.median(scales))
    return {n: med / s for n, s in zip(names, scales) if s > 0 and not 1 / factor <= med / s <= factor}


#: Scans whose landmarks span more than this factor more (or less) than the median scan's are in
#: other units: left out of a build (:func:`unit_outliers`). The nearest unit mix-up is inches
#: among centimetres (2.54 times); adult faces differ in size by about 10%, a small child's face
#: is about 0.7 times an adult's.
UNIT_FACTOR = 2.0


def unit_outliers(names: Sequence[str], landmarks: Sequence[Landmarks]) -> dict:
    """Scans whose landmarks (matched rows, :func:`match_landmarks`) span more than
    :data:`UNIT_FACTOR` times more or less than the median scan's (the RMS distance to their
    centroid): ``{name: span / median span}``; a scan in metres among millimetres is 0.001.
    Named sets that differ are compared through the scan whose landmarks the others share most,
    each scan on the names it shares with it (at least 5; a scan with fewer is not judged). None
    among fewer than 3 scans."""
    if len(landmarks) < 3:
        return {}
    anchor = landmarks[_anchor(landmarks)]
    spans = []                                          # each scan's span over the anchor's, on their shared rows
    for lm in landmarks:
        x, y = shared_rows(lm, anchor)
        base = landmark_size(y.double()) if x.shape[0] >= MIN_CONTROL_POINTS else 0.0
        spans.append(landmark_size(x.double()) / base if base > 0 else float("nan"))
    med = float(np.nanmedian(spans)) if not all(np.isnan(spans)) else 0.0
    return {n: s / med for n, s in zip(names, spans)
            if med > 0 and np.isfinite(s) and not 1 / UNIT_FACTOR <= s / med <= UNIT_FACTOR}


def mirrored_scans(names: Sequence[str], landmarks: Sequence[Landmarks]) -> dict:
    """Scans whose landmarks (matched rows) are a mirror image of most scans' (the scan mirrored,
    or its left and right labels exchanged): :func:`~torchmorph.align.mirror_ratio` against the
    scan whose landmarks the others share most sorts the scans into two sides, and the smaller
    side's are returned as ``{name: ratio against a scan of the larger side}``. Named sets that
    differ are compared on the names both scans have (a pair with fewer than 5 counts as not
    mirrored). None among fewer than 3 scans, or where the sides are even (then the reference
    decides, in each correspondence)."""
    if len(landmarks) < 3:
        return {}

    def ratio(lm: Landmarks, other: Landmarks) -> float:
        x, y = shared_rows(lm, other)
        return mirror_ratio(x, y) if x.shape[0] >= MIN_CONTROL_POINTS else 1.0

    first = landmarks[_anchor(landmarks)]
    ratios = [ratio(lm, first) for lm in landmarks]
    flipped = [r < MIRROR_RMS_SHARE for r in ratios]
    n = sum(flipped)
    if n == 0 or 2 * n == len(flipped):
        return {}
    if 2 * n < len(flipped):                    # the anchor is on the larger side: its ratios stand
        return {name: r for name, r, f in zip(names, ratios, flipped) if f}
    right = landmarks[flipped.index(True)]
    return {name: ratio(lm, right) for name, lm, f in zip(names, landmarks, flipped) if not f}


#: A scan that covers less of the reference than this fraction of the median scan's share is
#: reported (:func:`coverage_outliers`): the demo's simulated scans cover 0.96-1.0 of their
#: reference; landmarks in cm on a scan in mm gave 0.25 where its correct ones give 0.75.
COVERAGE_OUTLIER_FRACTION = 0.6


def coverage_outliers(names: Sequence[str], coverages: Sequence[float],
                      fraction: float = COVERAGE_OUTLIER_FRACTION) -> dict:
    """Scans whose coverage (the share of the reference's vertices found on them) is below
    ``fraction`` of the median scan's: ``{name: coverage / median coverage}`` (none among fewer
    than 3 scans). Wrong landmarks, another person's file, or a scan of a smaller part."""
    if len(coverages) < 3:
        return {}
    med = float(np.median(coverages))
    return {n: c / med for n, c in zip(names, coverages) if med > 0 and c < fraction * med}


def scan_outliers(scales: dict, coverages: dict, *, size_note: str = "", coverage_note: str = "") -> tuple:
    """``(size_outliers, coverage_outliers, warning lines)`` of scans given as ``{name: scale}``
    and ``{name: coverage}`` (:func:`size_outliers`, :func:`coverage_outliers`), each line with
    ``size_note`` / ``coverage_note`` (what the caller does with such a scan) appended: the lines
    ``correspond`` and ``build`` print."""
    size = size_outliers(list(scales), list(scales.values()))
    cover = coverage_outliers(list(coverages), list(coverages.values()))
    lines = [f"warning: {n} is {r:.3g}x the median scan size (other units?){size_note}" for n, r in size.items()]
    lines += [f"warning: {n} covers {r:.2g} of the median scan's share of the reference (wrong landmarks, or a scan "
              f"of less of the face?){coverage_note}" for n, r in cover.items()]
    return size, cover, lines


class _Stamps:
    """``stamps.json`` in a build folder: per stage and scan, the fingerprint of what its cached
    file was made from. A cached file is reused only under the same fingerprint (same input scan,
    landmarks and options); a stamp is written after its file, so an interrupted stage is redone."""

    def __init__(self, out: Path):
        self.path = out / "stamps.json"
        self.data = json.loads(self.path.read_text()) if self.path.is_file() else {}

    def matches(self, stage: str, name: str, stamp: str) -> bool:
        return self.data.get(stage, {}).get(name) == stamp

    def record(self, stage: str, name: str, stamp: str) -> None:
        self.data.setdefault(stage, {})[name] = stamp
        self._write()

    def _write(self) -> None:
        atomic_write_text(self.path, json.dumps(self.data, indent=1, sort_keys=True))

    def set_aside(self, out: Path, name: str, stamp: Optional[str], stages: dict) -> str:
        """After scan ``name`` failed at the first of ``stages`` (``{stage: its cached files}``,
        that stage and those after it) under input ``stamp`` (None: unreadable): where the stage's
        recorded stamp is another (an earlier run, other input or options), its cached files and
        the later stages' are moved to ``out/stale/`` (:func:`~torchmorph._batch.set_aside`) and
        their stamps dropped. Returns a note for the reason it was left out ("" for none)."""
        first = next(iter(stages))
        was = self.data.get(first, {}).get(name)
        if was is None or was == stamp:
            return ""
        moved = set_aside([f for files in stages.values() for f in files], out)
        for stage in stages:
            self.data.get(stage, {}).pop(name, None)
        self._write()
        return stale_note(moved, out)


def _left_out(reasons: dict, names: list, cleaned: list, lms: list, skipped: dict, log: Callable) -> tuple:
    """``(names, cleaned, landmarks)`` without the scans ``reasons`` names (``{name: why}``), each
    recorded in ``skipped`` and logged."""
    for n, why in reasons.items():
        skipped[n] = why
        log(f"skipped {n}: {why}")
    keep = [i for i, n in enumerate(names) if n not in reasons]
    return [names[i] for i in keep], [cleaned[i] for i in keep], [lms[i] for i in keep]


def _cached(out: Path, name: str, first: str = "clean") -> dict:
    """Scan ``name``'s cached files in a build folder, by stage, from stage ``first`` on."""
    stages = {"clean": [out / "cleaned" / f"{name}.ply", out / "cleaned" / f"{name}_landmarks.npy"],
              "correspond": [out / "correspondence" / f"{name}.npz"]}
    return dict(list(stages.items())[list(stages).index(first):])


def _progress(total: int, desc, enabled):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, unit="scan")


def build_model(names: Sequence[str], meshes: Sequence[Union[Mesh, Callable[[], Mesh]]],
                landmarks: Sequence[Landmarks], out: Path, options: Optional[BuildOptions] = None,
                ground_truth: Optional[Callable] = None, progress: bool = True, log: Callable = print,
                skipped: Optional[dict] = None) -> dict:
    """Build, evaluate and save a shape model from landmarked scans.

    Args:
        names: one unique name per scan (file stems). meshes, landmarks: the scans; a mesh may
            be given as a function of no arguments that loads it (e.g. ``partial(load_mesh,
            path)``): then no more than one raw scan is in memory at a time (cleaned scans are
            read back from ``cleaned/`` one at a time too), and one that fails to load is
            left out like one that fails cleaning.
        out: output folder (``cleaned/``, ``correspondence/``, ``model.pt``, ``metrics.json``,
            ``figures/``, ``summary.txt``).
        options: :class:`BuildOptions`.
        ground_truth: optional ``f(reference_name, reference_mesh, scan_name, scan_mesh) ->
            (N_ref, 3)`` true correspondents (NaN where unknown), to score the correspondence.

    Landmarks are matched across scans by name where they are named (:func:`match_landmarks`).
    A scan in other units than the others (:func:`unit_outliers`, unless
    ``options.keep_size_outliers``), a mirror image of most scans (:func:`mirrored_scans`,
    before the reference is chosen), or one that fails cleaning (e.g. a landmark on a piece that
    cleaning removes) or its correspondence (e.g. landmarks in other units than the scan) is
    reported, left out and listed under ``skipped`` in the metrics; the others go on. ``skipped``: scans
    already left out by the caller (name -> reason, e.g. an unreadable file), listed with them.

    Returns:
        The metrics dict (also written to ``metrics.json``).

    Raises:
        ValueError: ``options.device`` is not a device of this machine, ``options.jobs`` is
            below 1 or above 1 with a GPU, or ``options.reference`` is neither a rule nor a scan
            (before any work).
        TorchmorphError: fewer than 3 scans are left after cleaning or correspondence, the
            reference given is left out (it fails cleaning, or is in other units or mirrored), or
            another build is writing into ``out`` now (before any work).
    """
    opt = options or BuildOptions()
    available_device(opt.device)                                # a device this machine lacks: before any work
    if opt.jobs < 1:
        raise ValueError(f"jobs {opt.jobs}: must be at least 1")
    if opt.jobs > 1 and torch.device(opt.device).type != "cpu":
        raise ValueError(f"jobs {opt.jobs} with device {opt.device}: worker processes run on the CPU")
    out = Path(out)
    opt = replace(opt, reference=_reference_name(opt.reference, names))      # by name: scans may be left out
    landmarks = match_landmarks(names, landmarks)
    if landmarks:                        # a bad selection: before any work (rows of the matched order)
        _check_control_points(names, landmarks, opt.control_points)
    (out / "cleaned").mkdir(parents=True, exist_ok=True)
    (out / "correspondence").mkdir(exist_ok=True)
    with _one_build_at_a_time(out):
        return _build_locked(names, meshes, landmarks, out, opt, ground_truth, progress, log, skipped)


#: The rules :func:`~torchmorph.correspond.select_reference` picks a build's reference by.
REFERENCE_RULES = ("fewest_vertices", "medoid")


#: A build's reference rule picks among the scans whose landmarks the others share at least this
#: share of the best scan's (:func:`reference_candidates`).
REFERENCE_LANDMARK_SHARE = 0.9


def reference_candidates(landmarks: Sequence[Landmarks]) -> list:
    """The scans (indices) a reference rule may pick: those whose landmarks the other scans share
    (the sum over them of the names both have) at least :data:`REFERENCE_LANDMARK_SHARE` of the
    best scan's. A reference's missing landmarks are missing from every correspondence: a scan
    holding 4 would fail every other; one with a name no other scan has gains nothing. All where
    the files name the same landmarks, or none."""
    shared = _shared_counts(landmarks)
    best = max(shared)
    return [i for i, n in enumerate(shared) if n >= REFERENCE_LANDMARK_SHARE * best]


#: The fewest-vertices rule passes over a scan whose surface is under this share of the others'
#: (each relative to its landmarks' spread: :func:`surface_share`), a partial scan.
REFERENCE_SURFACE_SHARE = 0.85


def surface_share(area: float, landmarks: Landmarks, others: Sequence[tuple]) -> float:
    """How much surface a scan of surface ``area`` has for its size against ``others`` (``(area,
    landmarks)`` pairs): the median over them of the ratio of the two areas, each divided by the
    squared RMS spread of its landmarks on the names both sets have. About 1 for scans cropped
    alike; a scan with half its face missing, about 0.5. NaN: no set shares 3 names."""
    def spread2(x: torch.Tensor) -> float:
        return landmark_size(x.double()) ** 2

    ratios = []
    for other_area, lm in others:
        a, b = shared_rows(landmarks, lm)
        if len(a) >= 3 and spread2(a) > 0 and spread2(b) > 0 and other_area > 0:
            ratios.append((area / spread2(a)) / (other_area / spread2(b)))
    return float(np.median(ratios)) if ratios else float("nan")


def surface_area(mesh: Mesh) -> float:
    """The total area of a mesh's triangles."""
    return float(compute_face_normals(mesh.vertices.double(), mesh.faces, normalize=False).norm(dim=-1).sum()) / 2


def whole_candidates(names: Sequence[str], scans: Sequence, landmarks: Sequence[Landmarks], among: Sequence[int],
                     log: Callable = print, sample: int = 15, tries: int = 20) -> tuple:
    """``among`` without the scans the fewest-vertices rule would pick that are partial: their
    :func:`surface_share` against up to ``sample`` other scans spread over the folder is under
    :data:`REFERENCE_SURFACE_SHARE`. The reference's surface is the model's, so a partial
    reference makes a partial model. ``scans``: objects with ``num_vertices`` and ``mesh()``.
    Tried in order of vertex count until one passes (those passed over are logged); all of
    ``among`` where none of the first ``tries`` does (logged). Returns ``(candidates, {name of
    a scan passed over: its share})``."""
    areas: dict = {}

    def area(k: int) -> float:
        if k not in areas:
            areas[k] = surface_area(scans[k].mesh())
        return areas[k]

    step = max(1.0, (len(scans) - 1) / sample)
    spread_out = sorted({round(k * step) for k in range(sample + 1)} & set(range(len(scans))))
    passed_over = {}
    for i in sorted(among, key=lambda k: scans[k].num_vertices)[:tries]:
        others = [(area(k), landmarks[k]) for k in spread_out if k != i][:sample]
        share = surface_share(area(i), landmarks[i], others)
        if not share < REFERENCE_SURFACE_SHARE:                              # (NaN: nothing to compare with)
            if passed_over:
                log("reference rule 'fewest_vertices' passed over " + ", ".join(
                    f"{names[k]} (its surface {v:.2f} of the others' for its landmarks' size)"
                    for k, v in passed_over.items()) + ": a partial scan makes a partial model (--reference STEM "
                    "takes one anyway)")
            return [k for k in among if k not in passed_over], {names[k]: round(v, 4) for k, v in passed_over.items()}
        passed_over[i] = share
    log(f"reference rule 'fewest_vertices': the {len(passed_over)} scans with the fewest vertices all have less "
        f"surface than the others for their landmarks' size; the rule picks among all scans")
    return list(among), {}


def _reference_name(reference, names: Sequence[str]):
    """``BuildOptions.reference`` as a rule or a scan's name (an index is one into ``names``).

    Raises:
        ValueError: an index out of range, a name that is neither a rule nor a scan's, or both.
    """
    if isinstance(reference, bool) or not isinstance(reference, (int, str)):
        raise ValueError(f"reference {reference!r}: a rule ({', '.join(REFERENCE_RULES)}), a scan's name or its index")
    if isinstance(reference, int):
        if not 0 <= reference < len(names):
            raise ValueError(f"reference index {reference} out of range for {len(names)} scans")
        return names[reference]
    if reference in REFERENCE_RULES and reference in names:
        raise ValueError(f"reference {reference!r} is both a rule and a scan's name: rename that scan's file, or "
                         f"give the scan by its index ({names.index(reference)})")
    if reference not in REFERENCE_RULES and reference not in names:
        raise ValueError(f"reference {reference!r} is neither a rule ({', '.join(REFERENCE_RULES)}) nor one of the "
                         f"{len(names)} scans' names")
    return reference


def _too_few(left: int, given: int, after: str, skipped: dict) -> TorchmorphError:
    """The error of a build with fewer than 3 scans left, naming the scans left out (their
    reasons were logged as they were left out)."""
    who = ", ".join(map(str, list(skipped)[:6])) + (f" and {len(skipped) - 6} more" if len(skipped) > 6 else "")
    return TorchmorphError(f"a model needs at least 3 scans; {left} of {given} given are left after {after}"
                           + (f" (left out: {who}; the reasons are above)" if skipped else ""))


def _one_build_at_a_time(out: Path):
    """Hold ``out/.build.lock`` for a build (or ``model``) into ``out``: two at once would overwrite
    each other's cache, stamps and model; the second stops at once, naming the folder."""
    return exclusive(out / ".build.lock", lambda: TorchmorphError(f"{out}: another build is writing into this folder "
                                                                    f"now; wait for it, or choose another --out"))


def _build_locked(names, meshes, landmarks, out: Path, opt: BuildOptions, ground_truth, progress, log,
                  skipped) -> dict:
    """:func:`build_model`'s work, under the folder's lock."""
    given = len(landmarks) + len(skipped or {})                 # with those the caller left out
    t0 = time.perf_counter()
    timings = {}
    stamps = _Stamps(out)
    skipped = dict(skipped or {})
    for name in skipped:                # left out by the caller (unreadable now): not what was cached
        note = stamps.set_aside(out, name, None, _cached(out, name))
        if note:
            skipped[name] += note
            log(f"skipped {name}:{note}")
    with _timed(timings, "clean"):                              # 1. clean (resumable per scan)
        names, cleaned, lms, clean_stamp, skipped = _clean_stage(names, meshes, landmarks, out, opt, stamps,
                                                                 progress, log, skipped)
    # a scan in m among mm would pass for a giant (its own first mode); its landmarks are on its
    # surface by now (cleaning checks them), so the scan as a whole is in other units
    units = {} if opt.keep_size_outliers else unit_outliers(names, lms)
    reasons = {n: (f"its landmarks span {r:.3g} times the median scan's (other units? a scan in m among mm is 0.001): "
                   f"left out; rescale it and its landmarks to the others' units, or keep it (--keep-size-outliers)")
               for n, r in units.items()}
    names, cleaned, lms = _left_out(reasons, names, cleaned, lms, skipped, log)
    mirrored = mirrored_scans(names, lms)          # before the reference is chosen: it could be one of them
    reasons = {n: (f"its landmarks are a mirror image of the other scans' (a reflection fits them in {r:.2f} of a "
                   f"rotation's RMS residual): the scan is mirrored (an axis flipped on export) or its landmarks' "
                   f"left and right are exchanged: left out") for n, r in mirrored.items()}
    names, cleaned, lms = _left_out(reasons, names, cleaned, lms, skipped, log)
    if len(names) < 3:
        raise _too_few(len(names), given, "cleaning and the checks of units and mirroring", skipped)
    passed_over: dict = {}
    if opt.reference in REFERENCE_RULES:                                              # 2. reference
        among = reference_candidates(lms)     # a reference's missing landmarks are missing for every scan
        if len(among) < len(lms):
            log(f"reference rule {opt.reference!r} among the {len(among)} of {len(lms)} scans whose landmarks the "
                f"others share most (at least {REFERENCE_LANDMARK_SHARE:.0%} of the best)")
        if opt.reference == "fewest_vertices":      # the fewest vertices: also what a partial scan has
            among, passed_over = whole_candidates(names, cleaned, lms, among, log)
        ref_i = select_reference(cleaned, opt.reference, landmarks=lms, among=among)
    elif opt.reference in names:
        ref_i = names.index(opt.reference)
    else:
        raise TorchmorphError(f"the reference {opt.reference} was left out of the build ({skipped[opt.reference]}); "
                              f"choose another (--reference)")
    ref, ref_lm = cleaned[ref_i].mesh(), lms[ref_i]
    log(f"reference: {names[ref_i]} ({ref.num_vertices} vertices, "
        + (f"rule {opt.reference!r})" if opt.reference in REFERENCE_RULES else "given)"))
    for line in landmark_lines(names, lms, ref_i):
        log(line)
    with _timed(timings, "correspond"):                         # 3. correspond every scan (resumable)
        pts, masks, scales, suspects, missing, kept = _correspond_stage(names, cleaned, lms, ref_i, ref, out, opt,
                                                                        stamps, clean_stamp, progress, log, skipped)
    if len(kept) < 3:
        raise _too_few(len(kept), given, "correspondence", skipped)
    ref_i = kept.index(ref_i)                                  # the scans a correspondence failed for: left out
    names, cleaned, lms = [names[k] for k in kept], [cleaned[k] for k in kept], [lms[k] for k in kept]
    # the model keeps each scan's size: a scan in other units (m among mm) would pass for a giant
    odd, sparse, lines = scan_outliers(dict(zip(names, scales)),
                                       {n: float(m.float().mean()) for n, m in zip(names, masks)}, size_note="; the model keeps sizes as given",
                                       coverage_note="; its missing vertices are imputed")
    for line in lines:
        log(line)
    shapes = torch.stack(pts).to(ref.vertices.dtype)
    mask = torch.stack(masks)
    head = {"scans": shapes.shape[0], "skipped": skipped, "size_outliers": odd, "coverage_outliers": sparse,
            "suspect_landmarks": suspects, "landmarks_missing": missing, "reference": names[ref_i],
            "reference_vertices": ref.num_vertices, "reference_passed_over": passed_over}
    score = None if ground_truth is None else (lambda: _score(ground_truth, names, ref_i, ref, cleaned, shapes, mask))
    return _model_outputs(out, ref, ref_lm, names, shapes, mask, opt, head, timings, t0, score)


def _model_outputs(out: Path, ref: Mesh, ref_lm: Landmarks, names: Sequence[str], shapes: torch.Tensor,
                   mask: torch.Tensor, opt: BuildOptions, head: dict, timings: dict, t0: float,
                   score: Optional[Callable] = None) -> dict:
    """The model of corresponded ``shapes`` ``(S, N_ref, 3)`` (found where ``mask``) in
    reference ``ref``'s topology, saved to ``out/model.pt`` with its evaluation (``head`` first,
    then :func:`_model_metrics`, ``score()``'s ground-truth error where given, the timings since
    ``t0``) in ``metrics.json`` and ``summary.txt``, and its figures. Returns the metrics."""
    with _timed(timings, "fit"):                                # 4. model
        model, keep, aligned = model_from_correspondences(ref, shapes, mask, opt.n_components, opt.align,
                                                          landmarks=ref_lm)
    save_model(out / "model.pt", model, {"reference": head["reference"], "scans": list(names),
                                        "reference_vertex_ids": torch.nonzero(keep).reshape(-1).tolist()})
    with _timed(timings, "evaluate"):     # 5. on the aligned shapes, missing vertices filled by the model
        metrics = {**head, **_model_metrics(model, aligned, mask, keep, opt)}
        err_map = None
        if score is not None:
            metrics["correspondence_error"], err_map = score()
    with _timed(timings, "figures"):                            # 6. figures
        _write_figures(out / "figures", model, opt.modes_in_figure, metrics,
                       err_map[keep] if err_map is not None else None)
    timings["total"] = time.perf_counter() - t0
    metrics["timings_s"] = timings
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=1))
    atomic_write_text(out / "summary.txt", _summary(metrics))
    return metrics


def model_from_folder(folder: Path, out: Path, options: Optional[BuildOptions] = None,
                      reference: Optional[Path] = None, reference_landmarks: Optional[Path] = None,
                      log: Callable = print) -> dict:
    """Build, evaluate and save the model of a ``torchmorph correspond`` output folder: steps
    4-6 of :func:`build_model` (PCA with missing-data imputation after a rigid alignment; its
    metrics, figures, ``model.pt``, ``metrics.json`` and ``summary.txt`` in ``out``) on the
    correspondences the folder's ``summary.json`` records (in the order of their names), so that
    correspondence can run elsewhere (an array job on a cluster, a template as the reference)
    and the model here.

    The reference (and its landmarks, the model's) is the file the summary names, unless
    ``reference`` / ``reference_landmarks`` are given (the folder was moved); it must be in the
    topology the summary records, with the content (sha1) each scan's record holds, and the
    scans must share one set of options (both checked before any correspondence is read). Scans whose correspondence scale puts them in other units than
    the median scan's (more than :data:`UNIT_FACTOR` times either way, as :func:`unit_outliers`)
    are left out, unless ``options.keep_size_outliers``; ``metrics.json`` lists them under
    ``skipped``. Only ``options.n_components``, ``align``, ``metric_ks``,
    ``specificity_samples``, ``modes_in_figure``, ``seed`` and ``keep_size_outliers`` apply.

    Raises:
        MissingFileError: no ``summary.json`` in ``folder``, or the reference file is missing.
        FileFormatError: the summary is not ``correspond``'s, a correspondence file is corrupt or
            in another topology, the reference is not the file (or content) the correspondences
            were made on, or the scans were corresponded with different options.
        TorchmorphError: fewer than 3 scans, or another build is writing into ``out``.
    """
    from ._batch import read_summary
    from .errors import MissingFileError

    opt = options or BuildOptions()
    folder, out, t0 = Path(folder), Path(out), time.perf_counter()
    path = folder / "summary.json"
    if not path.is_file():
        raise MissingFileError(path, message="no summary.json: not an output folder of `torchmorph correspond`")
    summary = read_summary(path)                        # with the records not yet folded into it
    ref_file, ref, ref_lm = _recorded_reference(summary, path, folder, reference, reference_landmarks)
    # by name, whichever process recorded a scan last (the first shape sets the alignment's frame)
    names = [n for n in sorted(summary["scans"]) if (folder / f"{n}.npz").is_file()]
    _check_records(summary["scans"], names, ref_file, path, folder)      # before any correspondence is read
    pts, masks, scales = _recorded_shapes(folder, names, ref)
    skipped = {}
    for n, r in ({} if opt.keep_size_outliers else size_outliers(names, scales, UNIT_FACTOR)).items():
        skipped[n] = (f"{r:.3g} times the median scan's size (other units?): left out; rescale the scan and its "
                      f"landmarks to the others' units and correspond it again, or keep it (--keep-size-outliers)")
        log(f"skipped {n}: {skipped[n]}")
    kept = [i for i, n in enumerate(names) if n not in skipped]
    if len(kept) < 3:
        raise TorchmorphError(f"{folder}: a model needs at least 3 corresponded scans, {len(kept)} of "
                              f"{len(summary['scans'])} recorded are left")
    names, pts, masks, scales = ([x[i] for i in kept] for x in (names, pts, masks, scales))
    coverage = {n: float(m.float().mean()) for n, m in zip(names, masks)}
    odd, sparse, lines = scan_outliers(dict(zip(names, scales)), coverage, size_note="; the model keeps sizes as given",
                                       coverage_note="; its missing vertices are imputed")
    for line in lines:
        log(line)
    out.mkdir(parents=True, exist_ok=True)
    with _one_build_at_a_time(out):
        head = {"scans": len(names), "skipped": skipped, "size_outliers": odd, "coverage_outliers": sparse,
                "correspondences": str(folder), "reference": str(ref_file), "reference_vertices": ref.num_vertices}
        return _model_outputs(out, ref, ref_lm, names, torch.stack(pts).to(ref.vertices.dtype), torch.stack(masks),
                              opt, head, {}, t0)


def _recorded_reference(summary: dict, path: Path, folder: Path, reference: Optional[Path],
                        reference_landmarks: Optional[Path]) -> tuple:
    """``(file, mesh, landmarks)`` of the reference a ``correspond`` summary (``path``) records,
    or of ``reference`` / ``reference_landmarks`` where given; checked to be in the recorded topology."""
    from ._batch import find_landmark_file, topology
    from .errors import FileFormatError, MissingFileError
    from .io import load_landmarks

    try:
        if summary.get("command") != "correspond":
            raise ValueError(f"it is the summary of `{summary.get('command')}`")
        given = summary["reference"]
        ref_file = Path(reference or given.get("path", given["file"]))
        lm_file = reference_landmarks or (given.get("landmarks_path", given["landmarks"]) if reference is None else None)
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise FileFormatError(path, f"is not the summary of `torchmorph correspond` ({e})") from e
    ref = load_mesh(ref_file)
    if topology(ref.num_vertices, ref.faces, "reference") != summary.get("topology"):
        raise FileFormatError(ref_file, f"is not the reference the correspondences in {folder} were made on (its "
                                        f"topology differs from the one their summary records)")
    if lm_file is None:
        lm_file = find_landmark_file(ref_file, None)
        if lm_file is None:
            raise MissingFileError(ref_file, "landmark file for the reference (pass --reference-landmarks)")
    return ref_file, ref, load_landmarks(lm_file, mesh=ref)


def _check_records(records: dict, names: Sequence[str], ref_file: Path, path: Path, folder: Path) -> None:
    """The scans ``names`` of a ``correspond`` summary (``path``, its per-scan ``records``) were
    made on ``ref_file`` as it is now (records of earlier versions hold no digest), and with one set
    of options (a rerun with other options redoes only the scans it is given; earlier records hold none).

    Raises:
        FileFormatError: either is not so, naming the scans.
    """
    from ._batch import file_sha1
    from .errors import FileFormatError

    sha1 = file_sha1(ref_file)
    other = [n for n in names if records[n].get("reference_sha1") not in (None, sha1)]
    if other:
        raise FileFormatError(ref_file, f"is not the file {len(other)} of the {len(names)} correspondences in "
                                        f"{folder} were made on ({', '.join(other[:5])}{', ...' if len(other) > 5 else ''}: "
                                        f"it changed since, or is another): correspond them again onto it")
    groups: dict = {}
    for n in names:
        if records[n].get("options") is not None:
            groups.setdefault(json.dumps(records[n]["options"], sort_keys=True), []).append(n)
    if len(groups) > 1:
        parts = "; ".join(f"{len(v)} ({', '.join(v[:3])}{', ...' if len(v) > 3 else ''}) with {k}"
                          for k, v in sorted(groups.items(), key=lambda kv: -len(kv[1])))
        raise FileFormatError(path, f"its scans were corresponded with different options: {parts}; correspond "
                                    f"them all again with one set (--overwrite), or model them apart")


def _recorded_shapes(folder: Path, names: Sequence[str], ref: Mesh) -> tuple:
    """``(points, found, scales)`` lists of the correspondence files ``folder/<name>.npz``: each
    scan's ``(N_ref, 3)`` points, ``(N_ref,)`` mask and scan -> reference scale.

    Raises:
        FileFormatError: a file is corrupt, not a correspondence, or not in ``ref``'s topology.
    """
    from .errors import FileFormatError
    from .io import load_correspondence

    pts, masks, scales = [], [], []
    for name in names:
        c = load_correspondence(folder / f"{name}.npz")
        if c.points.shape[0] != ref.num_vertices:
            raise FileFormatError(folder / f"{name}.npz", f"holds {c.points.shape[0]} points, the reference "
                                                          f"{ref.num_vertices} vertices")
        pts.append(c.points)
        masks.append(c.valid)
        scales.append(float(c.transform.scale.reshape(-1)[0]))
    return pts, masks, scales


@contextmanager
def _timed(timings: dict, key: str):
    """Record the seconds the block takes as ``timings[key]``."""
    t = time.perf_counter()
    yield
    timings[key] = time.perf_counter() - t


def _model_metrics(model, aligned: torch.Tensor, mask: torch.Tensor, keep: torch.Tensor, opt: BuildOptions) -> dict:
    """Size, coverage, compactness, generalization and specificity of ``model`` on the aligned
    shapes ``(S, V, 3)``, their missing vertices (``~mask[:, keep]``) filled by its reconstruction."""
    filled = torch.where(mask[:, keep, None], aligned, model.project(aligned, mask=mask[:, keep]))
    ks = [k for k in opt.metric_ks if k <= min(model.num_components, aligned.shape[0] - 2)] or [1]
    return {"model_vertices": model.num_vertices, "components": model.num_components,
            "missing_fraction": model.fit_report["missing_fraction"], "coverage_per_scan": mask.float().mean(1).tolist(),
            "ks": ks, "compactness": compactness(model).tolist(), "generalization_mm": generalization(filled, ks).tolist(),
            "specificity_mm": specificity(model, filled, ks, n_samples=opt.specificity_samples, seed=opt.seed).tolist(),
            # the keys keep their names for readers of earlier runs; the values are in the scans' units
            "units": "generalization_mm and specificity_mm are in the scans' units (mm for scans in mm)",
            "fit_report": {k: v for k, v in model.fit_report.items() if k != "history"}}


def _write_figures(fig: Path, model, modes: int, metrics: dict, error_map: Optional[torch.Tensor] = None) -> None:
    """The model's figures: its modes, its compactness / generalization / specificity curves
    (from ``metrics``) and, given the per-vertex correspondence error, its heat map."""
    comp, ks = np.asarray(metrics["compactness"]), metrics["ks"]
    plot_modes(fig / "modes.png", model, modes)
    plot_curves(fig / "metrics.png", {
        "compactness": (np.arange(1, len(comp) + 1), comp, "cumulative variance ratio"),
        "generalization": (ks, np.asarray(metrics["generalization_mm"]), "mm (leave-one-out)"),
        "specificity": (ks, np.asarray(metrics["specificity_mm"]), "mm")})
    if error_map is not None:
        plot_error_map(fig / "correspondence_error.png", model.mean, model.faces, error_map,
                       title="mean correspondence error per vertex (mm), on the model mean")


class _Scan:
    """A scan between the stages: its vertex count (what ``select_reference`` reads) and its
    mesh, held (given in memory and not cleaned) or read when needed (from ``cleaned/``, or
    through the caller's loader)."""

    def __init__(self, num_vertices: int, held: Optional[Mesh] = None, load: Optional[Callable] = None):
        self.num_vertices, self._held, self._load = num_vertices, held, load

    def mesh(self) -> Mesh:
        return self._held if self._held is not None else self._load()


def _clean_stage(names, meshes, landmarks, out: Path, opt: BuildOptions, stamps: "_Stamps", progress: bool,
                 log: Callable, skipped: dict):
    """Clean every scan into ``out/cleaned`` (reused where its stamp matches; ``opt.jobs`` scans
    at a time, each in a worker process, where more than 1); a scan that fails to load or to
    clean is logged and added to ``skipped``. Returns ``(kept names, scans (_Scan), landmarks,
    stamps by name, skipped)``, in the order of ``names``."""
    results: dict = {}

    def done(item, result) -> None:
        i, name = item[0], item[1]
        if result[0] == "skipped":
            skipped[name] = result[1] + stamps.set_aside(out, name, result[2], _cached(out, name))
            log(f"skipped {name}: {skipped[name]}")
        else:
            scan, lm, stamp, made = result[1:]
            if made:
                stamps.record("clean", name, stamp)           # after its files: an interrupted scan is redone
            results[i] = (name, scan, lm, stamp)
        bar.update()

    items = [(i, name, item, lm) for i, (name, item, lm) in enumerate(zip(names, meshes, landmarks))]
    with _progress(len(items), "clean", progress) as bar:
        map_items(_CleanJob(dict(out=out, opt=opt, stamps=stamps)), items, opt.jobs, done, label=lambda it: it[1])
    kept = [results[i] for i in sorted(results)]
    return ([k[0] for k in kept], [k[1] for k in kept], [k[2] for k in kept], {k[0]: k[3] for k in kept},
            skipped)


class _Skipped(Exception):
    """A scan left out of the build (the reason is the message; ``stamp``: its input's, None
    where it could not be read)."""

    def __init__(self, reason: str, stamp: Optional[str] = None):
        super().__init__(reason)
        self.stamp = stamp


class _CleanJob(BatchJob):
    """:func:`_clean_one` of an item ``(index, name, mesh or its loader, landmarks)``: ``("kept",
    _Scan, landmarks, stamp, whether it was cleaned now)`` or ``("skipped", reason, stamp)``."""

    def __call__(self, item) -> tuple:
        _, name, mesh, lm = item
        try:
            return ("kept", *_clean_one(name, mesh, lm, self.args["out"], self.args["opt"], self.args["stamps"]))
        except _Skipped as e:
            return ("skipped", str(e), e.stamp)


def _clean_one(name: str, item, lm: Landmarks, out: Path, opt: BuildOptions, stamps: "_Stamps") -> tuple:
    """One scan of :func:`_clean_stage`: ``(_Scan, its landmarks, its stamp, whether it was
    cleaned now: the caller records the stamp)``; its raw (and cleaned) mesh are released on
    return, before the next scan is loaded.

    Raises:
        _Skipped: it could not be loaded or cleaned.
    """
    mp, lp = out / "cleaned" / f"{name}.ply", out / "cleaned" / f"{name}_landmarks.npy"
    try:
        mesh = item() if callable(item) else item
    except (TorchmorphError, OSError, MemoryError) as e:
        raise _Skipped(f"{type(e).__name__}: {e}") from e
    dtype = mesh.vertices.dtype
    stamp = fingerprint(mesh.vertices, mesh.faces, lm.points, list(lm.names or ()), opt.clean, opt.clean_steps)
    if not opt.clean:                                  # the scan as given: held, or loaded again when needed
        return _Scan(mesh.num_vertices, held=None if callable(item) else mesh, load=item), lm, stamp, False
    if mp.is_file() and lp.is_file() and not opt.overwrite and stamps.matches("clean", name, stamp):
        lm = Landmarks(torch.from_numpy(np.load(lp)).to(dtype), lm.names)
        return _Scan(mesh_file_counts(mp)[0], load=partial(load_mesh, mp, dtype=dtype)), lm, stamp, False
    try:
        r = clean_mesh(mesh, lm, **opt.clean_steps)
    except TorchmorphError as e:
        raise _Skipped(f"{type(e).__name__}: {e}", stamp) from e
    save_mesh(mp, r.mesh)
    save_landmarks(lp, r.landmarks)
    return _Scan(r.mesh.num_vertices, load=partial(load_mesh, mp, dtype=dtype)), r.landmarks, stamp, True


def _correspond_stage(names, cleaned, lms, ref_i: int, ref: Mesh, out: Path, opt: BuildOptions, stamps: "_Stamps",
                      clean_stamp: dict, progress: bool, log: Callable, skipped: dict):
    """Correspond reference ``ref_i`` (mesh ``ref``) onto every cleaned scan into
    ``out/correspondence`` (reused where its stamp matches; a scan is read only when it is
    corresponded; ``opt.jobs`` scans at a time, each in a worker process, where more than 1). A
    scan whose correspondence fails (e.g. landmarks in other units than the scan) is logged,
    added to ``skipped`` and left out. Returns ``(points, valid masks, similarity scales,
    suspect landmarks, kept)`` in the order of ``names``: ``kept`` the indices of the scans
    done, the suspects ``{scan: [landmark names (rows where unnamed)]}`` for scans with any (see
    :func:`~torchmorph.align.check_landmarks`; a reused correspondence is checked again from
    the landmarks)."""
    corr_options = dict(reference=names[ref_i], rule=opt.reference, relative_threshold=opt.relative_threshold,
                        target=opt.target, refine=asdict(RefineConfig(seed=opt.seed)) if opt.refine else None)
    if opt.control_points is not None:          # (absent otherwise: the stamps of earlier builds hold)
        corr_options["control_points"] = list(opt.control_points)
    # the control points of the correspondence (the model keeps all the reference's landmarks)
    ref_lm, lms = _control_landmarks(names, lms, ref_i, opt.control_points, log)
    results, todo = {}, []
    with _progress(len(names), "correspond", progress) as bar:
        for i, (name, scan, lm) in enumerate(zip(names, cleaned, lms)):
            path = out / "correspondence" / f"{name}.npz"
            stamp = fingerprint(clean_stamp[name], clean_stamp[names[ref_i]], corr_options)
            if path.is_file() and not opt.overwrite and stamps.matches("correspond", name, stamp):
                d = np.load(path)
                results[i] = (torch.from_numpy(d["points"]), torch.from_numpy(d["valid"]),
                              float(d["scale"].reshape(-1)[0]), *_recheck_landmarks(name, ref_lm, lm))
                bar.update()
            else:
                todo.append((i, name, None if i == ref_i else scan, lm, stamp))

        def done(item, result) -> None:
            i, name, stamp = item[0], item[1], item[4]
            if result[0] == "skipped":
                skipped[name] = result[1] + stamps.set_aside(out, name, stamp, _cached(out, name, "correspond"))
                log(f"skipped {name}: {skipped[name]}")
            else:
                stamps.record("correspond", name, stamp)      # after its file
                pts, valid, scale, labels, missing = result[1:]
                results[i] = (torch.from_numpy(pts), torch.from_numpy(valid), scale, labels, missing)
            bar.update()

        job = _CorrespondJob(dict(ref=ref, ref_lm=ref_lm, out=out, opt=opt))
        map_items(job, todo, opt.jobs, done, label=lambda it: it[1])
    kept = sorted(results)
    suspects = {names[i]: results[i][3] for i in kept if results[i][3]}
    missing = {names[i]: results[i][4] for i in kept if results[i][4]}
    return ([results[i][0] for i in kept], [results[i][1] for i in kept], [results[i][2] for i in kept], suspects,
            missing, kept)


def _control_names(landmarks: Sequence[Landmarks], keys: tuple) -> list:
    """The names ``keys`` (:func:`parse_control_points`) select among all the names of named
    ``landmarks`` (rows: of :func:`match_landmarks`' order).

    Raises:
        LandmarkError: as :func:`control_rows`.
    """
    order = _name_order(landmarks)
    every = Landmarks(torch.zeros(len(order), 3), tuple(order))   # control_rows reads names and count only
    return [order[r] for r in control_rows(every, keys, "the scans' landmarks")]


def _check_control_points(names: Sequence[str], landmarks: Sequence[Landmarks], keys: Optional[tuple]) -> None:
    """``keys`` (:func:`parse_control_points`) select landmarks the scans (matched) have: named,
    of all their names (rows of :func:`match_landmarks`' order); unnamed, of the first scan's rows.

    Raises:
        LandmarkError: as :func:`control_rows`.
    """
    if keys is None:
        return
    if all(lm.names for lm in landmarks):
        _control_names(landmarks, keys)
    else:
        control_rows(landmarks[0], keys, names[0])


def _control_landmarks(names: Sequence[str], lms: Sequence[Landmarks], ref_i: int, keys: Optional[tuple],
                       log: Callable) -> tuple:
    """``(the reference's control points, the scans' landmarks to match them)`` for ``keys``
    (:func:`parse_control_points`; None: all the reference's landmarks). Named: the control points
    the reference has (those it lacks logged), which each scan's are matched to by name in its
    correspondence; unnamed: the same rows of every scan.

    Raises:
        LandmarkError: the reference has fewer than 5 of the control points.
    """
    ref_lm = lms[ref_i]
    if len(ref_lm) < MIN_CONTROL_POINTS:
        raise LandmarkError(f"{names[ref_i]} (the reference) has {len(ref_lm)} landmarks; the thin-plate spline needs "
                            f"{MIN_CONTROL_POINTS} or more: choose another reference (--reference)")
    if keys is None:
        return ref_lm, list(lms)
    if not all(lm.names for lm in lms):
        rows = control_rows(ref_lm, keys, names[ref_i])
        return ref_lm.select(rows), [lm.select(rows) for lm in lms]
    wanted = _control_names(lms, keys)
    have = [n for n in wanted if n in ref_lm.names]
    if len(have) < len(wanted):
        log(f"control points not on the reference {names[ref_i]}, left out: {[n for n in wanted if n not in have]}")
    if len(have) < MIN_CONTROL_POINTS:
        raise LandmarkError(f"{names[ref_i]} (the reference) has {len(have)} of the control points {wanted}; the "
                            f"thin-plate spline needs {MIN_CONTROL_POINTS} or more")
    return ref_lm.select(have), list(lms)


class _CorrespondJob(BatchJob):
    """One scan of :func:`_correspond_stage`, an item ``(index, name, _Scan or None for the
    reference itself, landmarks, stamp)``: its correspondence written to
    ``out/correspondence/<name>.npz``; ``("done", points, valid, scale, suspect landmarks, the
    reference's control points the scan lacks (:func:`landmarks_in_common`))`` or ``("skipped",
    reason)``. The reference is moved to the device and prepared once per process."""

    def setup(self) -> None:
        a = self.args
        self.dev = available_device(a["opt"].device)
        self.ref, self.ref_lm = a["ref"].to(self.dev), a["ref_lm"].to(self.dev)
        self.cfg = RefineConfig(seed=a["opt"].seed) if a["opt"].refine else None
        self.prepared = None

    def __call__(self, item) -> tuple:
        _, name, scan, lm, _ = item
        opt = self.args["opt"]
        if self.cfg is not None and self.prepared is None:
            self.prepared = prepare_reference(self.ref.vertices, self.ref.faces, self.ref_lm.points, self.cfg)
        try:
            with reported_warnings(name, LandmarkWarning):
                ref_lm, lm, missing = landmarks_in_common(self.ref_lm, lm.to(self.dev), "its landmarks")
                c = correspond(self.ref, ref_lm, self.ref if scan is None else scan.mesh().to(self.dev), lm,
                               relative_threshold=opt.relative_threshold, target=opt.target, refine=self.cfg,
                               prepared=self.prepared).to("cpu")
        except TorchmorphError as e:
            if scan is None:                           # the reference onto itself: nothing can go on
                raise
            return ("skipped", f"{type(e).__name__}: {e}")
        save_correspondence(self.args["out"] / "correspondence" / f"{name}.npz", c)
        # plain arrays back from a worker (a tensor would travel as shared memory)
        return ("done", c.points.numpy(), c.valid.numpy(), float(c.transform.scale[0]),
                row_labels(c.diagnostics["suspect_landmarks"], ref_lm.names), missing)


def _recheck_landmarks(name: str, ref_lm: Landmarks, scan_lm: Landmarks) -> tuple:
    """:func:`~torchmorph.align.check_landmarks` of a reused correspondence: ``correspond``'s
    own step again (the scan's landmarks, matched to the reference's (:func:`landmarks_in_common`),
    aligned onto them by the similarity Procrustes; cheap, and it needs nothing from the file),
    swaps named. Returns ``(the suspect landmarks, the reference's the scan lacks)``."""
    with reported_warnings(name, LandmarkWarning):
        ref_lm, scan_lm, missing = landmarks_in_common(ref_lm, scan_lm, "its landmarks")
        pts, ref = scan_lm.points.detach().cpu().double(), ref_lm.points.detach().cpu().double()
        if pts.shape != ref.shape:
            return [], missing
        res = aligned_residuals(pts, ref)
        rows = check_landmarks(res, ref, ref_lm.names or None, landmarks=pts)["suspect_landmarks"]
    return row_labels(rows, ref_lm.names), missing


def model_from_correspondences(reference: Mesh, shapes: torch.Tensor, mask: torch.Tensor, n_components=0.98,
                               align: str = "gpa", landmarks: Optional[Landmarks] = None):
    """The PCA model of corresponded shapes ``(S, N_ref, 3)`` with found-masks ``(S, N_ref)``.

    Reference vertices found in fewer than two scans cannot be modelled and are dropped (with
    the faces using them). With ``align="gpa"`` the shapes are aligned once (rigidly, size kept)
    on their found vertices; the model's missing data are imputed (:func:`fit_pca`).
    ``landmarks`` (the reference's) become the model's landmarks, each at the model vertex
    nearest to it (names kept), so that :func:`~torchmorph.fit.fit_scan` can pose new scans by
    their landmarks.

    Returns:
        ``(model, keep (N_ref,) bool: the reference vertices the model has, aligned shapes)``.
    """
    keep = mask.sum(0) >= 2
    model_ref = reference if bool(keep.all()) else reference.submesh(keep)[0]
    if align == "gpa":
        aligned, _ = align_shapes(shapes[:, keep], mask[:, keep], scaling=False)
    else:
        aligned = torch.nan_to_num(shapes[:, keep])
    lm_ids = lm_names = None
    if landmarks is not None:
        lm_ids = nearest_neighbors(landmarks.points.to(model_ref.vertices.dtype), model_ref.vertices).indices
        lm_names = landmarks.names
    model = fit_pca(aligned, model_ref.faces, mask[:, keep], n_components=n_components, align="none",
                    landmark_ids=lm_ids, landmark_names=lm_names)
    return model, keep, aligned


def _score(ground_truth, names, ref_i, ref, scans, shapes, mask):
    errs, per_vertex = [], []
    for i, scan in enumerate(scans):
        if i == ref_i:
            continue
        truth = ground_truth(names[ref_i], ref, names[i], scan.mesh())   # (N_ref, 3) in mm, scan frame
        e = (shapes[i].double() - truth.double()).norm(dim=-1)
        ok = mask[i] & torch.isfinite(e)
        errs.append(e[ok])
        per_vertex.append(torch.where(ok, e, torch.full_like(e, float("nan"))))
    e = torch.cat(errs).numpy()
    pv = torch.nanmean(torch.stack(per_vertex), 0)
    return ({"mean_mm": float(e.mean()), "median_mm": float(np.median(e)), "p90_mm": float(np.percentile(e, 90)),
             "p99_mm": float(np.percentile(e, 99))}, pv)


def _summary(m: dict) -> str:
    lines = [f"torchmorph model: {m['scans']} scans, reference {m['reference']} ({m['reference_vertices']} vertices)",
             f"model: {m['model_vertices']} vertices, {m['components']} components; "
             f"missing correspondences {100 * m['missing_fraction']:.1f}%"]
    if "correspondence_error" in m:
        c = m["correspondence_error"]
        lines.append(f"correspondence error vs ground truth: mean {c['mean_mm']:.2f} mm, median {c['median_mm']:.2f}, "
                     f"p90 {c['p90_mm']:.2f}, p99 {c['p99_mm']:.2f}")
    lines.append("k  compactness  generalization  specificity   (distances in the scans' units)")
    for j, k in enumerate(m["ks"]):
        lines.append(f"{k:<3}{m['compactness'][k - 1]:>11.3f}{m['generalization_mm'][j]:>16.3f}{m['specificity_mm'][j]:>13.3f}")
    lines.append("time: " + ", ".join(f"{k} {v:.1f} s" for k, v in m["timings_s"].items()))
    return "\n".join(lines) + "\n"


def demo_scans(scans: int = 20, resolution: int = 320, face_resolution: int = 96, seed: int = 0) -> tuple:
    """The demo's data: ``(names, simulated scans, ground_truth)``, ``scans`` Cyberware-style
    scans (``resolution`` x ``resolution`` rays) of procedural faces, with range noise, holes,
    spikes, floating pieces, random poses and 1 mm landmark picking noise; ``ground_truth`` as
    :func:`build_model` takes it (the true correspondents of a cleaned reference's vertices)."""
    from .data import procedural_faces, sampled_points, simulate_scan
    from .ops import nearest_neighbors

    pop = procedural_faces(scans, seed=seed, resolution=face_resolution)
    sims = [simulate_scan(pop.mesh(i), pop.landmarks(i), n_angles=resolution, n_heights=resolution,
                          range_noise=0.1, holes=3, spikes=0.001, floating_pieces=2, rotation_deg=15,
                          translation=30, landmark_noise=1.0, seed=seed * 1000 + i) for i in range(scans)]
    names = [f"face_{i:03d}" for i in range(scans)]

    def ground_truth(ref_name, ref_mesh, scan_name, scan_mesh):
        ref_i, i = names.index(ref_name), names.index(scan_name)
        raw_ref = sims[ref_i]
        nn = nearest_neighbors(ref_mesh.vertices.double(), raw_ref.mesh.vertices.double())
        face, bary = raw_ref.source_face[nn.indices], raw_ref.barycentric[nn.indices]
        return sampled_points(pop.mesh(i), face, bary, sims[i].transform)

    return names, sims, ground_truth


def run_demo(out: Path, scans: int = 20, resolution: int = 320, face_resolution: int = 96, seed: int = 0,
             overwrite: bool = False, progress: bool = True, log: Callable = print, device: str = "cpu",
             jobs: int = 1) -> dict:
    """The main job on generated data: procedural faces -> simulated raw scans
    (:func:`demo_scans`, written to ``out/raw_scans``) -> :func:`build_model` (its
    correspondence on ``device``), scored against the simulator's ground truth."""
    out = Path(out)
    names, sims, ground_truth = demo_scans(scans, resolution, face_resolution, seed)
    raw = out / "raw_scans"
    for name, s in zip(names, sims):
        if overwrite or not (raw / f"{name}.ply").is_file():
            save_mesh(raw / f"{name}.ply", s.mesh)
            save_landmarks(raw / f"{name}.json", s.landmarks)
    log(f"demo: {scans} simulated scans of procedural faces in {raw} "
        f"({min(s.mesh.num_vertices for s in sims)}-{max(s.mesh.num_vertices for s in sims)} vertices)")
    opts = BuildOptions(seed=seed, overwrite=overwrite, device=str(device), jobs=jobs)
    return build_model(names, [s.mesh for s in sims], [s.landmarks for s in sims], out, opts,
                       ground_truth=ground_truth, progress=progress, log=log)
