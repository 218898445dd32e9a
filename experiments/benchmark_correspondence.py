"""Ground-truth benchmark of dense correspondence on simulated SFM scans, and the real pair.

    python experiments/benchmark_correspondence.py [--scans 40] [--resolution 512] [--skip-real] [--skip-speed]

Scans: SFM faces (subdivided twice, ~54k vertices) scanned by the Cyberware-style simulator
(range noise 0.1 mm, holes, spikes, floating pieces, a random similarity, 1 mm landmark
picking noise), cleaned with the default steps, then corresponded to a reference SFM face.
Error: distance in mm from each found point to the true correspondent, over reference
vertices whose true correspondent lies on the scan. Coverage: accepted among those. False
accepts: accepted where the true point is not on the scan (a hole or beyond the border).
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from _common import require_data
from torchmorph import Landmarks, Mesh
from torchmorph.clean import clean_mesh
from torchmorph.correspond import RefineConfig, correspond, nearest_neighbors, prepare_reference
from torchmorph.data import IBUG_CONTROL_23, load_sfm, midpoint_subdivision, simulate_scan
from torchmorph.io import load_landmarks, load_mesh
from torchmorph.ops import SurfaceIndex

SCAN = dict(range_noise=0.1, holes=6, spikes=0.001, floating_pieces=3, rotation_deg=30, scale=(0.9, 1.1),
            translation=50, landmark_noise=1.0)
METHODS = {
    "paper (vertex, inverse TPS)": dict(target="vertex", localize="inverse_tps"),
    "paper + surface + barycentric": dict(target="surface", localize="barycentric"),
    "refined (dense TPS, default)": dict(refine="tps"),
}


def make_case(sfm, sub, i, resolution):
    """A cleaned simulated scan, its landmarks, and the ground truth needed for scoring."""
    face = sub(sfm.sample(1, seed=i)[0])
    src = Mesh(face, sub.faces)
    lm = sfm.control_landmarks(face)
    s = simulate_scan(src, lm, n_angles=resolution, n_heights=resolution, seed=10_000 + i, **SCAN)
    cleaned = clean_mesh(s.mesh, s.landmarks)
    # cleaning only removes vertices: recover each kept vertex's ground truth by exact lookup
    nn = nearest_neighbors(cleaned.mesh.vertices.double(), s.mesh.vertices.double())
    assert float(nn.distances.max()) < 1e-6
    true_pts = s.true_points(src)[nn.indices]                       # noise-free positions, scan frame
    good = ~torch.isnan(true_pts).any(1)
    return dict(scan=cleaned.mesh, landmarks=cleaned.landmarks, face=face, transform=s.transform,
                true_surface=SurfaceIndex(torch.nan_to_num(true_pts), cleaned.mesh.faces), spacing=_spacing(s),
                good=good)


def _spacing(s):
    f, v = s.mesh.faces, s.mesh.vertices.double()
    return float((v[f[:, 0]] - v[f[:, 1]]).norm(dim=-1).median())


def score(case, corr, ref_n):
    T = case["transform"]
    truth = T.to(torch.float64).apply(case["face"][:ref_n].double()[None])[0]   # true correspondents, scan frame
    scale = float(T.scale[0])
    d_cov = case["true_surface"].query(truth.float()).distances.double()
    covered = d_cov <= 0.5 * case["spacing"]
    err = (corr.points.double() - truth).norm(dim=-1) / scale                     # mm
    acc = corr.valid
    return dict(err=err[acc & covered].numpy(), covered=int(covered.sum()), accepted_cov=int((acc & covered).sum()),
                false=int((acc & ~covered).sum()), uncovered=int((~covered).sum()), accepted=int(acc.sum()))


def report(name, rows, times):
    e = np.concatenate([r["err"] for r in rows])
    cov = sum(r["accepted_cov"] for r in rows) / max(1, sum(r["covered"] for r in rows))
    fa_acc = sum(r["false"] for r in rows) / max(1, sum(r["accepted"] for r in rows))
    fa_unc = sum(r["false"] for r in rows) / max(1, sum(r["uncovered"] for r in rows))
    print(f"{name:<32} {e.mean():7.3f} {np.median(e):7.3f} {np.percentile(e, 90):7.3f} {np.percentile(e, 99):7.3f}"
          f" {100 * cov:8.2f}% {100 * fa_acc:7.2f}% {100 * fa_unc:7.2f}% {np.mean(times):8.2f}")
    return e.mean()


def sfm_benchmark(d, n_scans, resolution):
    sfm = load_sfm(d / "sfm" / "sfm_shape_3448.npz")
    sub = midpoint_subdivision(sfm.faces, sfm.mean.shape[0], levels=2)
    ref_v = sub(sfm.sample(1, seed=999_999)[0])
    reference = Mesh(ref_v, sub.faces)
    ref_lm = sfm.control_landmarks(ref_v).points
    print(f"reference: SFM face, {reference.num_vertices:,} vertices; {n_scans} scans at {resolution} x {resolution}")
    t = time.perf_counter()
    cases = [make_case(sfm, sub, i, resolution) for i in range(n_scans)]
    nv = [c["scan"].num_vertices for c in cases]
    print(f"simulated + cleaned {n_scans} scans in {time.perf_counter() - t:.1f} s "
          f"({min(nv):,} - {max(nv):,} vertices after cleaning)")
    print(f"{'method':<32} {'mean':>7} {'median':>7} {'p90':>7} {'p99':>7} {'coverage':>9} "
          f"{'FA/acc':>8} {'FA/unc':>8} {'s/scan':>8}   (errors in mm)")
    means = {}
    prepared = prepare_reference(reference.vertices, reference.faces, ref_lm, RefineConfig())
    for name, kw in METHODS.items():
        rows, times = [], []
        for c in cases:
            t = time.perf_counter()
            corr = correspond(reference, ref_lm, c["scan"], c["landmarks"],
                              prepared=prepared if "refine" in kw else None, **kw)
            times.append(time.perf_counter() - t)
            rows.append(score(c, corr, reference.num_vertices))
        means[name] = report(name, rows, times)
    names = list(METHODS)
    print(f"refined / paper mean error: {means[names[2]] / means[names[0]]:.3f}")


def real_pair(d):
    """Template (reference, ~micrometres) onto james (mm) with 23 of the 68 landmarks."""
    template = load_mesh(d / "menpo3d" / "template.ply")
    james = load_mesh(d / "menpo3d" / "james.obj")
    lt = load_landmarks(d / "menpo3d" / "template_landmarks_ibug68.npy").points
    lj = load_landmarks(d / "menpo3d" / "james_landmarks_ibug68.npy").points
    james = clean_mesh(james).mesh
    ctrl = torch.tensor(IBUG_CONTROL_23)
    held = torch.tensor([i for i in range(68) if i not in IBUG_CONTROL_23])
    # held-out landmark = barycentric combination of its template triangle's correspondents
    sp = SurfaceIndex(template.vertices, template.faces).query(lt[held].float())
    print(f"real pair: template ({template.num_vertices:,} vertices) -> james ({james.num_vertices:,}), "
          f"23 control / {len(held)} held-out landmarks")
    for name, kw in METHODS.items():
        t = time.perf_counter()
        corr = correspond(template, lt[ctrl].float(), james, lj[ctrl].float(), **kw)
        dt = time.perf_counter() - t
        fv = template.faces[sp.face_index]                                  # (45, 3)
        ok = corr.valid[fv].all(1)
        pred = (sp.barycentric[:, :, None].double() * corr.points[fv].double()).sum(1)
        err = (pred - lj[held])[ok].norm(dim=-1)
        print(f"  {name:<32} held-out landmark error mean {err.mean():.2f} mm, median {err.median():.2f}, "
              f"max {err.max():.2f} ({int(ok.sum())}/{len(held)} found), coverage {100 * corr.coverage:.1f}%, "
              f"{dt:.2f} s")


def speed(d):
    """The paper's method and the refined one on a ~600,000-vertex scan (files not counted)."""
    sfm = load_sfm(d / "sfm" / "sfm_shape_3448.npz")
    sub = midpoint_subdivision(sfm.faces, sfm.mean.shape[0], levels=2)
    ref_v = sub(sfm.sample(1, seed=999_999)[0])
    reference = Mesh(ref_v, sub.faces)
    ref_lm = sfm.control_landmarks(ref_v).points
    face = sub(sfm.sample(1, seed=5)[0])
    s = simulate_scan(Mesh(face, sub.faces), sfm.control_landmarks(face), n_angles=1260, n_heights=1260,
                      seed=5, **SCAN)
    print(f"speed: scan {s.mesh.num_vertices:,} vertices, reference {reference.num_vertices:,} vertices "
          f"({torch.get_num_threads()} threads)")
    prepared = prepare_reference(reference.vertices, reference.faces, ref_lm, RefineConfig())
    for name, kw in METHODS.items():
        extra = {"prepared": prepared} if "refine" in kw else {}
        correspond(reference, ref_lm, s.mesh, s.landmarks, **kw, **extra)             # warm-up
        t = time.perf_counter()
        c = correspond(reference, ref_lm, s.mesh, s.landmarks, **kw, **extra)
        dt = time.perf_counter() - t
        tim = ", ".join(f"{k} {v:.2f}" for k, v in c.diagnostics["timings"].items())
        print(f"  {name:<32} {dt:.2f} s  ({tim})")
    from scipy.spatial import cKDTree
    q, p = reference.vertices.double().numpy(), s.mesh.vertices.double().numpy()
    t = time.perf_counter()
    cKDTree(p).query(q, workers=-1)
    t_scipy = time.perf_counter() - t
    t = time.perf_counter()
    nearest_neighbors(reference.vertices, s.mesh.vertices)
    t_nn = time.perf_counter() - t
    print(f"  nearest neighbours {reference.num_vertices:,} x {s.mesh.num_vertices:,}: torchmorph {t_nn:.3f} s, "
          f"scipy cKDTree (default build) {t_scipy:.3f} s")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scans", type=int, default=40)
    ap.add_argument("--resolution", type=int, default=512)
    ap.add_argument("--skip-real", action="store_true")
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--skip-sfm", action="store_true")
    a = ap.parse_args()
    d = require_data()
    torch.manual_seed(0)
    if not a.skip_sfm:
        sfm_benchmark(d, a.scans, a.resolution)
    if not a.skip_real:
        real_pair(d)
    if not a.skip_speed:
        speed(d)


if __name__ == "__main__":
    main()
