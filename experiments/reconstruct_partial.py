"""Reconstruction of partial scans with fit_scan, and its speed at scale.

    python experiments/reconstruct_partial.py [key=value ...]   (overrides of configs/partial_reconstruction.yaml)
    python experiments/reconstruct_partial.py --speed-only      (the speed part alone)

Table (``torchmorph run configs/partial_reconstruction.yaml``): two models from the same simulated
training scans, one through the full pipeline (clean, refined correspondence, PCA with missing
data), one from ground-truth correspondences; per cut of held-out scans (complete, halves, lower
face, random blobs, a frontal depth view), the error (mm) of fit_scan on the observed and the
missing part against the ground truth, next to the oracle (pose and posterior from the true
positions of the observed vertices), the surface oracle (the same from the true surface alone:
each observed vertex's offset along the true normal, the correspondence unknown: what the fit's
posterior gives from a perfect scan without landmarks) and the posed mean shape; then the real
scan james with half of the face cut away.
Speed: one fit of a subdivided SFM model (~54k vertices) to a simulated ~100k-vertex half scan; the
complete scan in a random pose without landmarks; a batch of 4 half scans (fit_scans) against a loop.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import torch
from scipy.spatial.transform import Rotation

from _common import REPO, require_data
from torchmorph import Mesh
from torchmorph.config import load_config
from torchmorph.data import load_sfm, midpoint_subdivision, simulate_scan
from torchmorph.align import SimilarityTransform
from torchmorph.fit import fit_scan, fit_scans
from torchmorph.model import PCAModel
from torchmorph.model.morphable import _orthonormal_basis
from torchmorph.runs import run_config


def speed(d: Path):
    sfm = load_sfm(d / "sfm" / "sfm_shape_3448.npz")
    sub = midpoint_subdivision(sfm.faces, sfm.mean.shape[0], levels=2)
    k = 30
    comps, sd = _orthonormal_basis((sub(sfm.components[:k]) * sfm.stddev[:k, None, None]).double())
    ids = sfm.control_vertex_ids()
    model = PCAModel(sub(sfm.mean[None])[0], comps.float(), sd.float(), sub.faces, ids)
    face = sub(sfm.sample(1, seed=3, n_components=k))[0]
    s = simulate_scan(Mesh(face, sub.faces), sfm.control_landmarks(face), n_angles=720, n_heights=720, seed=3,
                      range_noise=0.1)
    keep = (s.mesh.vertices[s.mesh.faces][:, :, 0] < 0).all(1)           # subject's left half missing
    half = Mesh(s.mesh.vertices, s.mesh.faces[keep])
    lm_ok = s.landmarks.points[:, 0] < 0
    for label, args in ((f"fit_scan speed: model {model.num_vertices:,} vertices / {k} components, half scan "
                         f"{int(torch.unique(half.faces).numel()):,} vertices", (s.landmarks.points[lm_ok], ids[lm_ok])),
                        ("the same half scan without landmarks", ())):
        t = time.perf_counter()
        r = fit_scan(model, half, *args)
        dt = time.perf_counter() - t
        err = (r.reconstruction - face).norm(dim=-1)
        print(f"{label}: {dt:.2f} s ({len(r.history)} iterations); error observed half "
              f"{err[face[:, 0] < 0].mean():.2f} mm, missing half {err[face[:, 0] > 10].mean():.2f} mm")
    # no landmarks: the complete scan turned by 152 degrees, scaled and moved
    rot = Rotation.from_rotvec([0.0, 2.6, 0.5])
    R = torch.tensor(rot.as_matrix(), dtype=torch.float32)
    T = SimilarityTransform(torch.tensor([1.6]), R[None], torch.tensor([[300.0, -200.0, 100.0]]))
    t = time.perf_counter()
    r = fit_scan(model, Mesh(T.apply(s.mesh.vertices[None])[0], s.mesh.faces))
    dt = time.perf_counter() - t
    err = (r.reconstruction - T.apply(face[None])[0]).norm(dim=-1) / 1.6
    print(f"fit_scan without landmarks, the complete scan ({s.mesh.num_vertices:,} vertices) turned by "
          f"{rot.magnitude() * 180 / 3.141592653589793:.0f} degrees, scale 1.6: {dt:.2f} s; "
          f"error {err.mean():.2f} mm (max {err.max():.2f})")
    # a batch of 4 half scans: fit_scans (lockstep, one batched solve per iteration) against a loop
    halves, lms = [], []
    for j in range(4):
        f = sub(sfm.sample(1, seed=10 + j, n_components=k))[0]
        sj = simulate_scan(Mesh(f, sub.faces), sfm.control_landmarks(f), n_angles=720, n_heights=720, seed=10 + j,
                           range_noise=0.1)
        kj = (sj.mesh.vertices[sj.mesh.faces][:, :, 0] < 0).all(1)
        halves.append(Mesh(sj.mesh.vertices, sj.mesh.faces[kj]))
        ok = sj.landmarks.points[:, 0] < 0
        lms.append((sj.landmarks.points[ok], ids[ok]))
    t = time.perf_counter()
    fit_scans(model, halves, [p for p, _ in lms], [i for _, i in lms])
    t_batch = time.perf_counter() - t
    t = time.perf_counter()
    for j, (h, (p, i)) in enumerate(zip(halves, lms)):
        fit_scan(model, h, p, i, seed=j)
    t_loop = time.perf_counter() - t
    print(f"4 half scans: fit_scans {t_batch:.2f} s, a loop of fit_scan {t_loop:.2f} s "
          f"({torch.get_num_threads()} CPU threads; the surface queries run per scan either way)")


def main():
    args = sys.argv[1:]
    if {"-h", "--help"} & set(args):
        print(__doc__)
        return
    d = require_data()
    if args == ["--speed-only"]:
        speed(d)
        return
    cfg = load_config(REPO / "configs" / "partial_reconstruction.yaml", args + [f"data_dir={d}"])
    run_dir = run_config(cfg, progress=False)
    print(f"(table and per-stage results in {run_dir})")
    speed(d)


if __name__ == "__main__":
    main()
