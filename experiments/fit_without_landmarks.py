"""fit_scan without landmarks: scans in random poses, against the same fit with landmarks.

    python experiments/fit_without_landmarks.py [--faces 3] [--first 0] [--resolution 256]

Model: 100 SFM faces at their true vertices (subdivided once), 60 components. Each held-out face
is scanned (the benchmark's corruptions), cut (complete, halves, lower face, blobs; or a frontal
depth view), then turned by a random rotation, scaled by 1.3 and moved. Printed per scan: the mean
error (mm) on the observed and on the missing part, and seconds, without and with landmarks; then
how many poses were found, and which landmark-free fits were retried from a later coarse pose.
"""
from __future__ import annotations

import argparse
import time

import torch
from scipy.spatial.transform import Rotation

from _common import require_data, truth_model
from torchmorph import Mesh
from torchmorph.align import SimilarityTransform
from torchmorph.data import load_sfm
from torchmorph.errors import TorchmorphError
from torchmorph.evaluate.correspondence import make_case
from torchmorph.evaluate.reconstruction import cut_scan, observed_vertices, split_errors
from torchmorph.fit import fit_scan

CUTS = ("complete", "left_half", "right_half", "lower_face", "blobs", "frontal")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--faces", type=int, default=3)
    ap.add_argument("--first", type=int, default=0, help="the first face (faces 0-2 tuned coarse_align)")
    ap.add_argument("--resolution", type=int, default=256)
    a = ap.parse_args()
    sfm = load_sfm(require_data() / "sfm" / "sfm_shape_3448.npz")
    sub, model = truth_model(sfm)
    ids = sfm.control_vertex_ids()
    f64 = torch.float64
    print(f"model: {model.num_vertices:,} vertices, {model.num_components} components; scans at {a.resolution}^2 "
          f"in random poses (errors in mm)")
    print(f"{'face':>4} {'cut':<11} | {'no landmarks: observed':>22} {'missing':>8} {'s':>5} | "
          f"{'landmarks: observed':>19} {'missing':>8} {'s':>5}")
    ok = {c: 0 for c in CUTS}
    retried = []                                      # landmark-free fits that started from a later coarse pose
    for i in range(a.first, a.first + a.faces):
        face = sub(sfm.sample(1, seed=5000 + i)[0])
        for cut in CUTS:
            frontal = cut == "frontal"
            for attempt in range(10):                         # a landmark in a scanner hole: scan again
                try:
                    case = make_case(face, sub.faces, sfm.control_landmarks(face), a.resolution,
                                     seed=30_000 + i + 1000 * attempt, view="frontal" if frontal else "cylindrical")
                    break
                except TorchmorphError:
                    continue
            else:
                raise TorchmorphError(f"face {i}: no usable {cut} scan in 10 attempts")
            T = case.transform.to(f64)
            part, kept, _ = cut_scan(case.scan, T.inverse().apply(case.true_points), "complete" if frontal else cut,
                                     seed=i)
            observed = observed_vertices(T.apply(face.double()[None])[0],
                                         Mesh(torch.nan_to_num(case.true_points[kept]), part.faces), case.spacing)
            R = torch.from_numpy(Rotation.random(random_state=100 + i).as_matrix())
            X = SimilarityTransform(torch.tensor([1.3], dtype=f64), R[None], torch.tensor([[100.0, -50.0, 30.0]], dtype=f64))
            TX = T.compose(X)                                                # source -> moved scan
            scan = Mesh(X.apply(part.vertices.double()[None])[0].float(), part.faces)
            truth = TX.apply(face.double()[None])[0]
            lm = X.apply(case.landmarks.points.double()[None])[0].float()
            lm_ok = observed_vertices(case.landmarks.points.double(), part, 2 * case.spacing)
            row = []
            for kw in ({}, {"landmarks": lm[lm_ok], "model_landmark_ids": ids[lm_ok]}):
                t = time.perf_counter()
                r = fit_scan(model, scan, noise_std=1.0, **kw)
                if not kw and r.history[-1]["start"] > 0:
                    retried.append(f"{i} {cut} (pose {r.history[-1]['start']})")
                e = split_errors(r.reconstruction, truth, observed, TX)
                row.append((e["observed_mean"], e["missing_mean"], time.perf_counter() - t))
            (o0, m0, t0), (o1, m1, t1) = row
            ok[cut] += int(o0 < 1.5 * o1 + 0.1)
            print(f"{i:>4} {cut:<11} | {o0:22.2f} {m0:8.2f} {t0:5.1f} | {o1:19.2f} {m1:8.2f} {t1:5.1f}", flush=True)
    print("found the pose without landmarks (observed error within 1.5x of the landmark fit + 0.1 mm): "
          + ", ".join(f"{c} {n}/{a.faces}" for c, n in ok.items()))
    print(f"retried from the coarse search's next pose (the first fit did not converge): {len(retried)} of "
          f"{a.faces * len(CUTS)}{': ' + ', '.join(retried) if retried else ''}")


if __name__ == "__main__":
    main()
