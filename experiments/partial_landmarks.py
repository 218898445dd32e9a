"""Building a model from landmark files that each lack some landmarks (occluded, not clicked).

    python experiments/partial_landmarks.py [--scans 20] [--resolution 320] [--drop 0 1 2 4 8]

The demo's scans (procedural faces, Cyberware-style simulation with noise, holes, spikes,
floating pieces, random poses and 1 mm landmark picking noise; no data download), built with
``build_model`` once per ``--drop`` value: each scan's landmark file lacks that many of the 23
landmarks, drawn at random per scan (the reference's too). Two ways are compared:

* per scan (what ``build`` does): each scan is corresponded with the reference's landmarks it
  has, and the scans are compared on the names each two have;
* common names only (what ``build`` did before): every file cut to the names on every scan;
  with fewer than 5 of those the build cannot run (the thin-plate spline needs 5).

Prints, for each, the landmarks the correspondences used (mean per scan), the scans built, the
ground-truth correspondence error of the face (mm: mean, median, 90th percentile), the coverage
of the reference, and the model's generalization and specificity at the largest k (mm).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from torchmorph.workflow import BuildOptions, build_model, demo_scans


def dropped(landmarks, k: int, rng) -> list:
    """Each set without ``k`` of its names, drawn at random."""
    out = []
    for lm in landmarks:
        gone = set(rng.choice(len(lm), size=k, replace=False).tolist()) if k else set()
        out.append(lm.select([n for j, n in enumerate(lm.names) if j not in gone]))
    return out


def build(names, sims, lms, ground_truth, folder: Path, seed: int) -> dict:
    quiet = lambda *a, **k: None                                     # noqa: E731
    t = time.perf_counter()
    m = build_model(names, [s.mesh for s in sims], lms, folder, BuildOptions(seed=seed), ground_truth=ground_truth,
                    progress=False, log=quiet)
    m["seconds"] = time.perf_counter() - t
    return m


def row(label: str, used: float, m: dict) -> str:
    e = m["correspondence_error"]
    return (f"{label:<22}{used:>9.1f}{m['scans']:>7}{e['mean_mm']:>9.3f}{e['median_mm']:>9.3f}{e['p90_mm']:>8.3f}"
            f"{100 * np.mean(m['coverage_per_scan']):>9.1f}%{m['generalization_mm'][-1]:>9.3f}"
            f"{m['specificity_mm'][-1]:>9.3f}{m['seconds']:>8.1f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scans", type=int, default=20)
    ap.add_argument("--resolution", type=int, default=320)
    ap.add_argument("--drop", type=int, nargs="+", default=[0, 1, 2, 4, 8])
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    names, sims, ground_truth = demo_scans(a.scans, a.resolution, seed=a.seed)
    full = [s.landmarks for s in sims]
    print(f"{a.scans} simulated scans, {len(full[0])} landmarks each; each file lacks --drop of them at random")
    print(f"{'':<22}{'landmarks':>9}{'scans':>7}{'mean':>9}{'median':>9}{'p90':>8}{'coverage':>10}{'gen.':>9}"
          f"{'spec.':>9}{'s':>8}")
    with tempfile.TemporaryDirectory() as tmp:
        for k in a.drop:
            lms = dropped(full, k, np.random.default_rng(a.seed + k))
            print(f"drop {k}:")
            m = build(names, sims, lms, ground_truth, Path(tmp) / f"per_scan_{k}", a.seed)
            ref = m["reference"]
            ref_names = set(lms[names.index(ref)].names)
            used = np.mean([len(ref_names & set(lm.names)) for lm in lms])
            print(row("  per scan", used, m))
            common = [n for n in full[0].names if all(n in lm.names for lm in lms)]
            if len(common) < 5:
                print(f"  common names only     {len(common)} names on every scan: cannot build (5 needed)")
                continue
            m = build(names, sims, [lm.select(common) for lm in lms], ground_truth, Path(tmp) / f"common_{k}", a.seed)
            print(row("  common names only", len(common), m))
    return 0


if __name__ == "__main__":
    sys.exit(main())
