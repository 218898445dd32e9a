"""Batch commands in worker processes: ``clean``, ``correspond`` and ``fit`` with ``--jobs``.

    python experiments/bench_batch.py [--scans 12] [--resolution 320] [--jobs 1 2]

Simulates ``--scans`` raw scans of procedural faces as the demo does (noise, holes, spikes,
floating pieces, random poses, 1 mm landmark noise; no data download), then runs each command
on them as a user would (``python -m torchmorph ...``, a fresh process, so the times include
start-up and the workers' own), once per ``--jobs`` value, into fresh folders:
``clean`` on the raw scans, ``correspond`` (refined) of the first cleaned scan onto the cleaned
scans, ``fit`` of a model of the procedural faces to the raw scans without landmarks. Prints the
wall time per command and per scan, the speed-up over ``--jobs 1``, the peak memory of one worker
(or of the process, for one job), and how far the outputs lie from those of ``--jobs 1`` (one
process on torch's threads against workers on an N-th of them each: the same arithmetic up to
the order of floating-point sums, which a threshold or a fold can turn into another match).
First, what one scan's record in ``summary.json`` costs with many records there (array jobs).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from torchmorph.data import procedural_faces, simulate_scan
from torchmorph.io import save_landmarks, save_mesh, save_model
from torchmorph.model import fit_pca


def write_scans(folder: Path, n: int, resolution: int, seed: int = 0) -> None:
    pop = procedural_faces(n + 8, seed=seed, resolution=96)
    t = pop.topology
    save_model(folder / "model.pt", fit_pca(pop.vertices[n:], t.faces, landmark_ids=torch.as_tensor(t.landmark_ids),
                                            landmark_names=t.landmark_names))      # faces not among the scans
    for i in range(n):
        s = simulate_scan(pop.mesh(i), pop.landmarks(i), n_angles=resolution, n_heights=resolution, range_noise=0.1,
                          holes=3, spikes=0.001, floating_pieces=2, rotation_deg=15, translation=30, landmark_noise=1.0,
                          seed=seed * 1000 + i)
        save_mesh(folder / "raw" / f"face_{i:03d}.ply", s.mesh)
        save_landmarks(folder / "raw" / f"face_{i:03d}.json", s.landmarks)


#: Runs the command line in a fresh process, then prints its own peak memory and its workers' largest.
_RUN = ("import resource, sys\nfrom torchmorph.cli import main\nrc = main(sys.argv[1:])\n"
        "u = resource.getrusage\nprint('peak-rss-kb', u(resource.RUSAGE_SELF).ru_maxrss, "
        "u(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr)\nsys.exit(rc)")


def run(argv: list) -> tuple:
    """Wall seconds of ``torchmorph argv`` in a fresh process, its peak RSS and its largest worker's (MB)."""
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", _RUN, *argv, "--no-progress"], capture_output=True, text=True)
    dt = time.perf_counter() - t
    if p.returncode != 0:
        sys.exit(f"torchmorph {' '.join(argv)} failed ({p.returncode}):\n{p.stderr[-3000:]}")
    own, workers = (int(x) / 1024 for x in p.stderr.split("peak-rss-kb")[-1].split()[:2])
    return dt, own, workers


def max_difference(a: Path, b: Path) -> tuple:
    """Largest absolute difference over the float arrays of every npz in ``a`` (or, where it has
    none, of the vertices of every PLY) and its twin in ``b``, and the number of entries of the
    other arrays (faces, masks, indices) that differ."""
    from torchmorph.io import load_mesh

    worst, other = 0.0, 0
    meshes = [] if any(a.glob("*.npz")) else sorted(a.glob("*.ply"))        # clean's outputs: meshes alone
    for f in meshes:
        x, y = load_mesh(f), load_mesh(b / f.name)
        if x.vertices.shape != y.vertices.shape or x.faces.shape != y.faces.shape:
            other += max(x.num_vertices, y.num_vertices)
            continue
        worst = max(worst, float((x.vertices.double() - y.vertices.double()).abs().max()))
        other += int((x.faces != y.faces).sum())
    for f in sorted(a.glob("*.npz")):
        x, y = np.load(f), np.load(b / f.name)
        for k in x.files:
            if x[k].dtype.kind == "f":
                d = np.abs(x[k].astype(np.float64) - y[k])
                worst = max(worst, float(np.nanmax(d)) if np.isfinite(d).any() else 0.0)
                other += int((np.isnan(x[k]) != np.isnan(y[k])).sum())
            else:
                other += int((x[k] != y[k]).sum())
    return worst, other


def summary_records(counts=(1_000, 10_000), n: int = 500) -> None:
    """The cost of one scan's record in ``summary.json`` at ``counts`` records already there: a
    rewrite of the whole file under the lock (what each record cost before the journal, and what
    a fold costs now) against :meth:`~torchmorph._batch.SummaryFile.set` (a journal line, folds
    included), ``n`` records each."""
    from torchmorph._batch import SummaryFile

    rec = {"file": "/data/scans/subject_00000.ply", "stamp": "a" * 20, "seconds": 1.234, "converged": True,
           "rms_residual": 0.91, "pose": "landmarks", "coarse_pose": 0, "iterations": 11, "warnings": [],
           "options": {"noise_std": 1.0, "max_iter": 30}}
    with tempfile.TemporaryDirectory() as tmp:
        for count in counts:
            s = SummaryFile(Path(tmp) / f"summary_{count}.json", {"command": "fit"})
            with s.change() as x:
                x["scans"] = {f"s{i:06d}": dict(rec) for i in range(count)}
            t = time.perf_counter()
            for k in range(20):
                with s.change() as x:
                    x["scans"][f"rewrite{k}"] = dict(rec)
            rewrite = (time.perf_counter() - t) / 20
            t = time.perf_counter()
            for k in range(n):
                s.set(f"line{k}", dict(rec))
            line = (time.perf_counter() - t) / n
            print(f"summary record at {count:,} records: whole-file rewrite {1000 * rewrite:.1f} ms, journal line "
                  f"{1000 * line:.2f} ms (folds included)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scans", type=int, default=12)
    ap.add_argument("--resolution", type=int, default=320, help="rays per 360 degrees and per height (the demo's)")
    ap.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    a = ap.parse_args()
    summary_records()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        write_scans(d, a.scans, a.resolution)
        sizes = [int(x.split()[2]) for f in sorted((d / "raw").glob("*.ply"))
                 for x in f.read_bytes()[:400].decode(errors="ignore").splitlines() if x.startswith("element vertex")]
        print(f"{a.scans} simulated raw scans, {min(sizes):,}-{max(sizes):,} vertices; {os.cpu_count()} cores, "
              f"{torch.get_num_threads()} torch threads, torch {torch.__version__}")
        print(f"{'command':<11} {'jobs':>4} {'wall s':>7} {'s/scan':>7} {'speed-up':>8} {'peak MB':>8} "
              f"{'worker MB':>9}  max diff vs 1 job / other entries that differ")
        for cmd in ("clean", "correspond", "fit"):
            base = None
            for j in a.jobs:
                out = d / f"{cmd}_{j}"
                if cmd == "clean":
                    argv = ["clean", str(d / "raw"), "--out", str(out)]
                elif cmd == "correspond":
                    cleaned = d / f"clean_{a.jobs[0]}"
                    ref = sorted(cleaned.glob("*.ply"))[0]
                    argv = ["correspond", "--reference", str(ref), "--reference-landmarks",
                            str(cleaned / f"{ref.stem}_landmarks.json"), "--scans", str(cleaned), "--landmarks",
                            str(cleaned), "--out", str(out)]
                else:
                    argv = ["fit", str(d / "raw"), "--model", str(d / "model.pt"), "--out", str(out),
                            "--no-landmarks"]
                dt, rss, wrss = run(argv + ["--jobs", str(j)])
                if base is None:
                    base, ref_out = dt, out
                diff = "" if out == ref_out else "%.2g / %d" % max_difference(ref_out, out)
                if cmd == "correspond":
                    cov = [s["coverage"] for s in json.loads((out / "summary.json").read_text())["scans"].values()]
                    diff += f"  (coverage {np.mean(cov):.4f})"
                print(f"{cmd:<11} {j:>4} {dt:>7.1f} {dt / a.scans:>7.2f} {base / dt:>8.2f} {rss:>8.0f} "
                      f"{wrss if j > 1 else float('nan'):>9.0f}  {diff}")


if __name__ == "__main__":
    main()
