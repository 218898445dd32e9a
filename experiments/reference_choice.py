"""Choosing a build's reference: the paper's rule next to a partial scan, and the medoid at scale.

    python experiments/reference_choice.py [--scans 20] [--cut 40] [--medoid-scans 300 1000 3000]

Part 1, a partial scan (no data download): the demo's scans (procedural faces, Cyberware-style
simulation with noise, holes, spikes, floating pieces, random poses, 1 mm landmark picking
noise), where the scan the paper's rule picks (the fewest vertices once cleaned) has its forehead
cut away (its triangles above ``--cut`` mm on the procedural face, in the face's frame; its landmark
file is untouched), so it has fewer vertices still. Built twice with ``build_model``: by the
rule (which passes over a scan with under 0.85 of the others' surface for its landmarks' size),
and with the cut scan given as the reference (what the rule picked before). Prints the
reference, its surface share, the model's vertex count and the area of its mean, and the
ground-truth correspondence error on what each model covers.

Part 2, the medoid reference (``select_reference(rule="medoid")``) of S random landmark sets of
23 landmarks, each lacking a seventh of the names: the time and the peak memory above the start.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from _common import PeakMemory, mb
from torchmorph import Landmarks, Mesh
from torchmorph.correspond import select_reference
from torchmorph.io import load_model
from torchmorph.workflow import BuildOptions, build_model, demo_scans, surface_area


def partial_reference(n_scans: int, cut: float, seed: int) -> None:
    names, sims, ground_truth = demo_scans(n_scans, seed=seed)
    quiet = lambda *a, **k: None                                     # noqa: E731
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        whole = build_model(names, [s.mesh for s in sims], [s.landmarks for s in sims], Path(tmp) / "whole",
                            BuildOptions(seed=seed), ground_truth=ground_truth, progress=False, log=quiet)
        whole_s = time.perf_counter() - t
        k = names.index(whole["reference"])                          # the rule's pick, made partial
        s = sims[k]
        src = s.transform.inverse().apply(s.mesh.vertices)            # the scan in the face's frame (y up)
        f = s.mesh.faces
        keep = (src[f][:, :, 1] < cut).all(1)
        meshes = [x.mesh for x in sims]
        meshes[k] = Mesh(s.mesh.vertices, f[keep])
        print(f"{names[k]} (the rule's pick) with its forehead cut away: {int(keep.sum()):,} of {len(f):,} "
              f"triangles kept")
        print(f"{'':<34}{'reference':>11}{'share':>7}{'model vertices':>16}{'mean area mm^2':>16}{'error mean':>12}"
              f"{'p90':>7}{'s':>7}")
        rows = (("the whole demo (no cut)", "whole", None, whole),
                ("rule (passes over the cut scan)", "rule", "fewest_vertices", None),
                ("the cut scan as the reference", "given", names[k], None))
        for label, sub, ref, m in rows:
            t = time.perf_counter()
            if m is None:
                m = build_model(names, meshes, [x.landmarks for x in sims], Path(tmp) / sub,
                                BuildOptions(seed=seed, reference=ref), ground_truth=ground_truth, progress=False,
                                log=quiet)
            dt = time.perf_counter() - t if sub != "whole" else whole_s
            model = load_model(Path(tmp) / sub / "model.pt")
            share = m["reference_passed_over"].get(names[k]) if sub == "rule" else None
            e = m["correspondence_error"]
            print(f"  {label:<32}{m['reference']:>11}{'' if share is None else f'{share:.2f}':>7}"
                  f"{model.mean.shape[0]:>16,}{surface_area(Mesh(model.mean, model.faces)):>16,.0f}"
                  f"{e['mean_mm']:>12.3f}{e['p90_mm']:>7.3f}{dt:>7.1f}")


def medoid_scale(sizes, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(23, 3, generator=g, dtype=torch.float64) * 30
    all_names = tuple(f"l{j}" for j in range(23))
    print("medoid reference of S landmark sets (23 landmarks, each set lacking a seventh of the names):")
    for S in sizes:
        lms = [Landmarks(base + torch.randn(23, 3, generator=g, dtype=torch.float64), all_names).select(
            [n for j, n in enumerate(all_names) if j % 7 != i % 7]) for i in range(S)]
        meshes = [Mesh(torch.zeros(3, 3), torch.zeros(0, 3, dtype=torch.long))] * S
        with PeakMemory() as mem:
            t = time.perf_counter()
            i = select_reference(meshes, "medoid", landmarks=lms)
            dt = time.perf_counter() - t
        print(f"  {S:>6,} scans: {dt:7.2f} s, peak {mb(mem.extra)} above the start (medoid: scan {i})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scans", type=int, default=20)
    ap.add_argument("--cut", type=float, default=40.0, help="mm on the procedural face above which the scan is cut")
    ap.add_argument("--medoid-scans", type=int, nargs="*", default=[300, 1000, 3000])
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if a.scans:
        partial_reference(a.scans, a.cut, a.seed)
    if a.medoid_scans:
        medoid_scale(a.medoid_scans, a.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
