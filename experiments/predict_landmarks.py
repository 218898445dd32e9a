"""Landmarks predicted by a model fit (``predict_landmarks``), against clicked ones.

    python experiments/predict_landmarks.py [--faces 6] [--resolution 256] [--skip-real]

The paper clicks ~23 control points on every scan. Here a model that carries them is fitted to
the scan without landmarks, and its landmarks are put on the scan's surface.

Part 1, simulated scans: a model of 100 SFM faces at their true vertices (60 components, the 23
control points as its landmarks) fitted to scans of held-out faces (the benchmark's
corruptions, in random poses, complete, the left half missing, the lower face missing). Printed:
the distance of each predicted landmark from the true point (mm), how many were put on the scan,
and the worst landmarks.

Part 2, as control points of the correspondence: the SFM benchmark's reference and scans (512 x
512), corresponded (refined, the default) with the scans' clicked landmarks (1 mm picking noise)
and with predicted ones; the benchmark's ground-truth error of each.

Part 3, a real scan: the Surrey Face Model fitted to james.obj (a whole head, no landmarks
given); its 50 iBUG-68 landmarks on james against james's annotated ones, the jaw contour (rows
0-16, placed by a 2-D convention that a 3-D model does not share) apart from the others.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from _common import require_data, truth_model
from torchmorph import Mesh
from torchmorph.align import SimilarityTransform
from torchmorph.correspond import correspond, prepare_reference, RefineConfig
from torchmorph.data import load_sfm
from torchmorph.errors import TorchmorphError
from torchmorph.evaluate.correspondence import make_case, score, sfm_reference, summarize
from torchmorph.evaluate.reconstruction import cut_scan
from torchmorph.fit import predict_landmarks
from torchmorph.model import PCAModel

CUTS = ("complete", "left_half", "lower_face")


def landmark_model(sfm):
    """The truth model (100 SFM faces, 60 components) with the 23 control points as landmarks."""
    sub, m = truth_model(sfm)
    ctrl = sfm.control_landmarks()                 # the subdivision keeps the SFM's vertices first
    return sub, PCAModel(m.mean, m.components, m.stddev, m.faces, ctrl.vertex_ids, ctrl.names)


def random_pose(seed: int) -> SimilarityTransform:
    R = torch.from_numpy(Rotation.random(random_state=seed).as_matrix())
    return SimilarityTransform(torch.tensor([1.3], dtype=torch.float64), R[None],
                               torch.tensor([[100.0, -50.0, 30.0]], dtype=torch.float64))


def simulated(sfm, n_faces: int, resolution: int):
    sub, model = landmark_model(sfm)
    ids = sfm.control_vertex_ids()
    print(f"part 1: model of 100 SFM faces ({model.num_vertices:,} vertices, {model.num_components} components, "
          f"{ids.numel()} landmarks) fitted without landmarks to scans of held-out faces at {resolution}^2 in "
          f"random poses; predicted landmark - true point (mm)")
    print(f"{'cut':<11} {'scans':>5} {'on scan':>8} {'mean':>6} {'median':>7} {'p90':>6} {'max':>6} {'s/scan':>7}")
    per_name = {}
    for cut in CUTS:
        errs, found, total, secs = [], 0, 0, []
        for i in range(n_faces):
            face = sub(sfm.sample(1, seed=5000 + i)[0])
            for attempt in range(10):                       # a landmark in a scanner hole: scan again
                try:
                    case = make_case(face, sub.faces, sfm.control_landmarks(face), resolution,
                                     seed=40_000 + i + 1000 * attempt)
                    break
                except TorchmorphError:
                    continue
            T = case.transform.to(torch.float64)
            part, _, _ = cut_scan(case.scan, T.inverse().apply(case.true_points), cut, seed=i)
            X = random_pose(200 + i)
            scan = Mesh(X.apply(part.vertices.double()[None])[0].float(), part.faces)
            truth = T.compose(X).apply(face[ids].double()[None])[0]        # the true points, scan coordinates
            t = time.perf_counter()
            p = predict_landmarks(model, scan, noise_std=1.0)
            secs.append(time.perf_counter() - t)
            on = p.on_scan
            e = (p.landmarks.points.double() - truth[on]).norm(dim=-1) / 1.3 / float(T.scale[0])   # mm
            errs.append(e.numpy())
            found, total = found + int(on.sum()), total + on.numel()
            for name, v in zip(p.landmarks.names, e.tolist()):
                per_name.setdefault(name, []).append(v)
        e = np.concatenate(errs)
        print(f"{cut:<11} {n_faces:>5} {found:>4}/{total:<3} {e.mean():6.2f} {np.median(e):7.2f} "
              f"{np.percentile(e, 90):6.2f} {e.max():6.2f} {np.mean(secs):7.2f}", flush=True)
    worst = sorted(per_name, key=lambda n: -np.mean(per_name[n]))[:5]
    print("  worst landmarks (mean mm over every cut): " + ", ".join(f"{n} {np.mean(per_name[n]):.2f}" for n in worst))
    return sub, model


def as_control_points(sfm, model, n_scans: int):
    sub2, reference, _ = sfm_reference(sfm, levels=2)
    ref_lm = sfm.control_landmarks(reference.vertices)             # named ibug_<row>, as the model's
    names = ref_lm.names
    prepared = prepare_reference(reference.vertices, reference.faces, ref_lm.points, RefineConfig())
    print(f"part 2: the SFM benchmark's reference ({reference.num_vertices:,} vertices) corresponded (refined) onto "
          f"{n_scans} of its 512 x 512 scans, with their clicked landmarks (1 mm picking noise) and with predicted ones")
    rows = {"clicked": [], "predicted": []}
    times = {"clicked": [], "predicted": []}
    used = []
    for i in range(n_scans):
        face = sub2(sfm.sample(1, seed=i)[0])
        case = make_case(face, sub2.faces, sfm.control_landmarks(face), 512, seed=10_000 + i)
        t = time.perf_counter()
        p = predict_landmarks(model, case.scan, noise_std=1.0)
        t_pred = time.perf_counter() - t
        used.append(len(p.landmarks))
        for kind, lm in (("clicked", case.landmarks), ("predicted", p.landmarks)):
            have = [n for n in names if n in lm.names]
            t = time.perf_counter()
            c = correspond(reference, ref_lm.select(have), case.scan, lm.select(have), refine="tps",
                           prepared=prepared if len(have) == len(names) else None)
            times[kind].append(time.perf_counter() - t + (t_pred if kind == "predicted" else 0.0))
            rows[kind].append(score(case, c, reference.num_vertices))
    print(f"  predicted landmarks on the scans: {min(used)}-{max(used)} of {len(names)}")
    print(f"  {'landmarks':<10} {'mean':>6} {'median':>7} {'p90':>6} {'p99':>6} {'coverage':>9} {'FA/acc':>7} "
          f"{'s/scan':>7}  (mm; predicted: the fit included)")
    for kind in rows:
        s = summarize(rows[kind], times[kind])
        print(f"  {kind:<10} {s['mean']:6.3f} {s['median']:7.3f} {s['p90']:6.3f} {s['p99']:6.3f} "
              f"{100 * s['coverage']:8.2f}% {100 * s['fa_accepted']:6.2f}% {s['seconds_per_scan']:7.2f}", flush=True)


def real(d, poses: int):
    from torchmorph.clean import clean_mesh
    from torchmorph.io import load_landmarks, load_mesh, load_sfm_model

    sfm_model = load_sfm_model(d / "sfm" / "sfm_shape_3448.npz")
    james = clean_mesh(load_mesh(d / "menpo3d" / "james.obj")).mesh
    truth = load_landmarks(d / "menpo3d" / "james_landmarks_ibug68.npy").points.double()
    print(f"part 3: the Surrey Face Model fitted to james.obj (cleaned, {james.num_vertices:,} vertices, a whole head) "
          f"turned at random, no landmarks given; its iBUG-68 landmarks on james against james's annotation (mm); the "
          f"jaw contour (rows 0-16) apart")
    for k in range(poses):
        X = random_pose(300 + k)
        scan = Mesh(X.apply(james.vertices.double()[None])[0].float(), james.faces)
        t = time.perf_counter()
        p = predict_landmarks(sfm_model, scan, noise_std=3.0)
        dt = time.perf_counter() - t
        rows = torch.tensor([int(n.split("_")[1]) for n in p.landmarks.names])
        e = (X.inverse().apply(p.landmarks.points.double()[None])[0] - truth[rows]).norm(dim=-1)   # james mm
        jaw = rows <= 16
        print(f"  pose {k}: {len(rows)} of {len(p.names)} on the scan, mean {e.mean():.2f}, median {e.median():.2f}; "
              f"jaw contour ({int(jaw.sum())}) {e[jaw].mean():.2f}, the other {int((~jaw).sum())} "
              f"{e[~jaw].mean():.2f} (max {e[~jaw].max():.2f}); {dt:.1f} s", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--faces", type=int, default=6)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--scans", type=int, default=6, help="benchmark scans of part 2")
    ap.add_argument("--skip-real", action="store_true")
    ap.add_argument("--poses", type=int, default=4, help="random poses of james in part 3")
    a = ap.parse_args()
    d = require_data()
    sfm = load_sfm(d / "sfm" / "sfm_shape_3448.npz")
    _, model = simulated(sfm, a.faces, a.resolution) if a.faces else (None, landmark_model(sfm)[1])
    if a.scans:
        as_control_points(sfm, model, a.scans)
    if not a.skip_real:
        real(d, a.poses)


if __name__ == "__main__":
    main()
