"""Ground-truth benchmark of dense correspondence on simulated SFM scans, and the real pair.

    python experiments/benchmark_correspondence.py [--scans 40] [--resolution 512] [--skip-real] [--skip-speed]
        [--skip-sfm] [--landmark-noise 1.0] [--device cuda] [--trimesh]

Scans: SFM faces (subdivided twice, ~54k vertices) scanned by the Cyberware-style simulator
(range noise 0.1 mm, holes, spikes, floating pieces, a random similarity, 1 mm landmark
picking noise), cleaned with the default steps, then corresponded to a reference SFM face.
Error: distance in mm from each found point to the true correspondent, over reference
vertices whose true correspondent lies on the scan. Coverage: accepted among those. False
accepts: accepted where the true point is not on the scan (a hole or beyond the border).
"""
from __future__ import annotations

import argparse
import importlib.util
import time
from types import SimpleNamespace

import numpy as np
import torch
import trimesh

from _common import require_data
from torchmorph import Mesh
from torchmorph.align import procrustes
from torchmorph.clean import clean_mesh
from torchmorph.correspond import RefineConfig, correspond, correspond_batch, nearest_neighbors, prepare_reference
from torchmorph.correspond.dense import DEFAULT_RELATIVE_THRESHOLD, reject_boundary_hits
from torchmorph.data import IBUG_CONTROL_23, load_sfm, simulate_scan
from torchmorph.evaluate.correspondence import (BENCHMARK_SCAN, HEADER, format_row, held_out_landmark_error,
                                                 make_case, region_means, score, score_held_out, sfm_reference,
                                                 summarize)
from torchmorph.io import load_landmarks, load_mesh
from torchmorph.ops import SurfaceIndex
from torchmorph.workflow import CONTROL_PRESETS

METHODS = {
    "paper (vertex, inverse TPS)": dict(target="vertex", localize="inverse_tps"),
    "paper + surface + barycentric": dict(target="surface", localize="barycentric"),
    "refined (dense TPS, default)": dict(refine="tps"),
}


def sfm_benchmark(d, n_scans, resolution, with_trimesh=False, landmark_noise=BENCHMARK_SCAN["landmark_noise"]):
    sfm = load_sfm(d / "sfm" / "sfm_shape_3448.npz")
    sub, reference, ref_lm = sfm_reference(sfm, levels=2)
    print(f"reference: SFM face, {reference.num_vertices:,} vertices; {n_scans} scans at {resolution} x {resolution}, "
          f"landmark picking noise {landmark_noise:g} mm")
    t = time.perf_counter()
    cases = []
    for i in range(n_scans):
        face = sub(sfm.sample(1, seed=i)[0])
        cases.append(make_case(face, sub.faces, sfm.control_landmarks(face), resolution, seed=10_000 + i,
                               landmark_noise=landmark_noise))
    nv = [c.scan.num_vertices for c in cases]
    print(f"simulated + cleaned {n_scans} scans in {time.perf_counter() - t:.1f} s "
          f"({min(nv):,} - {max(nv):,} vertices after cleaning)")
    print(HEADER)
    means = {}
    # the band above the control points (upper forehead, toward the face's top border): the
    # landmarks do not reach it and the surface there is smooth
    above = reference.vertices[:, 1] > ref_lm[:, 1].max()
    regions = {"above the brows": above, "brows to chin": ~above}
    prepared = prepare_reference(reference.vertices, reference.faces, ref_lm, RefineConfig())
    for name, kw in METHODS.items():
        rows, times = [], []
        for c in cases:
            t = time.perf_counter()
            corr = correspond(reference, ref_lm, c.scan, c.landmarks,
                              prepared=prepared if "refine" in kw else None, **kw)
            times.append(time.perf_counter() - t)
            rows.append(score(c, corr, reference.num_vertices))
        s = summarize(rows, times)
        print(format_row(name, s))
        print("    by region: " + " | ".join(f"{k} ({100 * v['share']:.0f}% of the scored) {v['mean']:.2f} mm"
                                          for k, v in region_means(rows, regions).items()))
        means[name] = s["mean"]
    names = list(METHODS)
    print(f"refined / paper mean error: {means[names[2]] / means[names[0]]:.3f}")
    if with_trimesh:
        sumner_on_first_scan(reference, ref_lm, cases[0], prepared)


def real_pair(d, with_trimesh=False):
    """Template (reference, ~micrometres) onto james (mm) with 23 of the 68 landmarks; with
    ``with_trimesh``, trimesh's ``nricp_sumner`` under the same protocol too (minutes)."""
    template = load_mesh(d / "menpo3d" / "template.ply")
    james = clean_mesh(load_mesh(d / "menpo3d" / "james.obj")).mesh
    lt = load_landmarks(d / "menpo3d" / "template_landmarks_ibug68.npy").points
    lj = load_landmarks(d / "menpo3d" / "james_landmarks_ibug68.npy").points
    print(f"real pair: template ({template.num_vertices:,} vertices) -> james ({james.num_vertices:,}), "
          f"23 control / 45 held-out landmarks")
    for name, kw in METHODS.items():
        r = held_out_landmark_error(template, lt, james, lj, IBUG_CONTROL_23, **kw)
        print_held_out(name, r, f"coverage {100 * r['coverage']:.1f}%, {r['seconds']:.2f} s")
    control_sets(template, lt, james, lj)
    if with_trimesh:
        trimesh_sumner(template, lt, james, lj)


def control_sets(template, lt, james, lj, folds: int = 4):
    """Which landmarks to take as control points (``--control-points``): refined correspondence
    of the real pair with each preset of :data:`~torchmorph.workflow.CONTROL_PRESETS` and with
    all 68, scored at the inner landmarks (off the jaw line, not in ``ibug23``), each held out in
    one of ``folds`` folds (the others of the set stay controls)."""
    jaw = set(range(17))
    inner = [r for r in range(68) if r not in IBUG_CONTROL_23 and r not in jaw]
    sets = {**{k: list(v) for k, v in CONTROL_PRESETS.items()}, "all 68": list(range(68))}
    print(f"  control points, refined; error at {len(inner)} inner landmarks held out in {folds} folds:")
    for name, rows in sets.items():
        errs = []
        for k in range(folds):
            held = set(inner[k::folds])
            r = held_out_landmark_error(template, lt, james, lj, [i for i in rows if i not in held], refine="tps")
            errs += [e for i, e in zip(r["rows"], r["errors"]) if i in held]
        print(f"    {name:<14} {len(rows):>2} rows: mean {np.mean(errs):.2f} mm, median {np.median(errs):.2f}, "
              f"max {np.max(errs):.2f} ({len(errs)} scored)")


def print_held_out(name: str, r: dict, extra: str) -> None:
    """One line of the real pair: a :func:`score_held_out` result and ``extra`` (coverage, time)."""
    print(f"  {name:<32} held-out landmark error mean {r['mean']:.2f} mm, median {r['median']:.2f}, "
          f"max {r['max']:.2f} ({r['found']}/{r['held_out']} found), {extra}; jaw contour ({r['jaw_contour_found']}) "
          f"{r['jaw_contour_mean']:.2f}, the other {r['found'] - r['jaw_contour_found']} {r['other_mean']:.2f}; at the "
          f"controls {r['control_mean']:.2f}, all 68 {r['all_mean']:.2f}")


def have_rtree() -> bool:
    if importlib.util.find_spec("rtree") is None:
        print("  trimesh nricp_sumner: skipped, it needs the rtree package (pip install rtree)")
        return False
    return True


def nricp_sumner(reference, reference_landmarks, scan, scan_landmarks):
    """trimesh's ``nricp_sumner`` (default steps and threshold) of ``reference`` onto ``scan``:
    the reference posed by Procrustes of the landmarks, which it is also given (as triangle +
    barycentric). Returns the deformed reference vertices (scan coordinates), the seconds taken
    and the pose (reference -> scan similarity)."""
    rl, sl = reference_landmarks.double(), scan_landmarks.double()
    pose = procrustes(rl[None], sl[None])
    src = trimesh.Trimesh(pose.apply(reference.vertices.double()[None])[0].numpy(), reference.faces.numpy(),
                          process=False)
    tgt = trimesh.Trimesh(scan.vertices.double().numpy(), scan.faces.numpy(), process=False)
    sp = SurfaceIndex(reference.vertices.double(), reference.faces).query(rl)
    t = time.perf_counter()
    deformed = trimesh.registration.nricp_sumner(src, tgt, (sp.face_index.numpy(), sp.barycentric.double().numpy()),
                                                 sl.numpy())
    return torch.as_tensor(deformed), time.perf_counter() - t, pose


def trimesh_sumner(template, lt, james, lj):
    """nricp_sumner on the real pair, scored as ours (the deformed template's vertices carry the
    held-out landmarks)."""
    if not have_rtree():
        return
    ctrl = torch.tensor(IBUG_CONTROL_23)
    deformed, dt, _ = nricp_sumner(template, lt[ctrl], james, lj[ctrl])
    print_held_out("trimesh nricp_sumner (same setup)", score_held_out(template, lt, lj, IBUG_CONTROL_23, deformed),
                   f"{dt:.0f} s")


def sumner_on_first_scan(reference, ref_lm, case, prepared):
    """nricp_sumner and the refined method on the benchmark's first scan; sumner's deformed
    vertices are localised and rejected as the refined method's are (closest scan point within
    the default threshold, not on the scan's boundary unless on the reference's)."""
    if not have_rtree():
        return
    deformed, dt, pose = nricp_sumner(reference, ref_lm, case.scan, case.landmarks.points)
    sp = SurfaceIndex(case.scan.vertices.double(), case.scan.faces).query(deformed)
    size = float((reference.vertices.max(0).values - reference.vertices.min(0).values).norm())
    thr = DEFAULT_RELATIVE_THRESHOLD * size * float(pose.scale[0])            # in scan units
    valid = reject_boundary_hits(sp.distances <= thr, sp.on_boundary, prepared.vertex_boundary)
    t = time.perf_counter()
    ours = correspond(reference, ref_lm, case.scan, case.landmarks, refine="tps", prepared=prepared)
    t_ours = time.perf_counter() - t
    print("the first scan alone:")
    print(format_row("refined (dense TPS, default)", summarize([score(case, ours, reference.num_vertices)], [t_ours])))
    print(format_row("trimesh nricp_sumner", summarize([score(case, SimpleNamespace(points=sp.points, valid=valid),
                                                                reference.num_vertices)], [dt])))


def batch_speed(sfm, sub, reference, scan_mesh, scan_lm, device, sync, n_batch, distinct=4):
    """The paper's method for ``n_batch`` ~600k-vertex scans against the ~40k-vertex reference:
    ``correspond_batch`` batched (one Procrustes, TPS and nearest-neighbour search for all)
    against one scan after another; ``distinct`` different faces, repeated."""
    if n_batch < 2:
        return
    distinct = min(distinct, n_batch)
    scans, lms = [scan_mesh], [scan_lm]
    for j in range(1, distinct):
        f = sub(sfm.sample(1, seed=20 + j)[0])
        sj = simulate_scan(Mesh(f, sub.faces), sfm.control_landmarks(f), n_angles=1260, n_heights=1260,
                           seed=20 + j, **BENCHMARK_SCAN)
        scans.append(sj.mesh.to(device))
        lms.append(sj.landmarks.points.to(device))
    scans, lms = (scans * n_batch)[:n_batch], (lms * n_batch)[:n_batch]
    ref, lm = reference.mesh.to(device), reference.landmarks.points.to(device)
    times = {}
    for batched in (True, False):
        correspond_batch(ref, lm, scans[:2], lms[:2], batched=batched)           # warm-up
        sync()
        t = time.perf_counter()
        out = correspond_batch(ref, lm, scans, lms, batched=batched)
        sync()
        times[batched] = time.perf_counter() - t
    cov = sum(c.coverage for c in out) / len(out)
    print(f"  paper, {n_batch} scans ({distinct} faces, {sum(s.num_vertices for s in scans[:distinct]) // distinct:,} "
          f"vertices each on average) against {ref.num_vertices:,}: correspond_batch batched {times[True]:.2f} s, "
          f"one after another {times[False]:.2f} s (coverage {cov:.1%})")


def _cleaned(scan):
    """``clean_mesh`` of a simulated scan, or None where pymeshlab is missing (a GPU machine lent
    bare: the timings need a ~40k-vertex reference, not a clean one)."""
    try:
        return clean_mesh(scan.mesh, scan.landmarks)
    except ImportError as e:
        print(f"  ({e}; the reference scan stays uncleaned)")
        return None


def speed(d, device="cpu", n_batch=40):
    """The paper's method and the refined one on a ~600,000-vertex scan (files not counted),
    against the 54k-vertex subdivided SFM reference and a ~40k-vertex cleaned scan as reference
    (the size the issue states); on ``device`` (e.g. ``cuda``)."""
    sfm = load_sfm(d / "sfm" / "sfm_shape_3448.npz")
    sub, reference, ref_lm = sfm_reference(sfm, levels=2)
    r = simulate_scan(reference, sfm.control_landmarks(reference.vertices), n_angles=330, n_heights=330, seed=1)
    rc, rc_name = _cleaned(r), "cleaned 330x330 scan"
    if rc is None:
        rc, rc_name = r, "330x330 scan, not cleaned: no pymeshlab here"
    face = sub(sfm.sample(1, seed=5)[0])
    s = simulate_scan(Mesh(face, sub.faces), sfm.control_landmarks(face), n_angles=1260, n_heights=1260,
                      seed=5, **BENCHMARK_SCAN)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    scan_mesh, scan_lm = s.mesh.to(device), s.landmarks.points.to(device)
    for ref_name, ref_mesh, lm in (("subdivided SFM face", reference.to(device), ref_lm.to(device)),
                                   (rc_name, rc.mesh.to(device), rc.landmarks.points.to(device))):
        print(f"speed ({device}): scan {s.mesh.num_vertices:,} vertices, reference ({ref_name}) "
              f"{ref_mesh.num_vertices:,} vertices ({torch.get_num_threads()} CPU threads)")
        prepared = prepare_reference(ref_mesh.vertices, ref_mesh.faces, lm, RefineConfig())
        for name, kw in METHODS.items():
            extra = {"prepared": prepared} if "refine" in kw else {}
            correspond(ref_mesh, lm, scan_mesh, scan_lm, **kw, **extra)                  # warm-up
            sync()
            t = time.perf_counter()
            c = correspond(ref_mesh, lm, scan_mesh, scan_lm, **kw, **extra)
            sync()
            dt = time.perf_counter() - t
            tim = ", ".join(f"{k} {v:.2f}" for k, v in c.diagnostics["timings"].items())
            print(f"  {name:<32} {dt:.2f} s  ({tim})")
    batch_speed(sfm, sub, rc, scan_mesh, scan_lm, device, sync, n_batch)
    nn_speed(reference, ref_lm, s.mesh, s.landmarks.points)


def nn_speed(reference, ref_lm, scan, scan_lm):
    """Nearest neighbours of the reference's vertices among a ~600k-vertex scan's, torchmorph
    against scipy's cKDTree (tree build + query, all cores), on the CPU: where the pipeline
    searches (the scan warped onto the reference by the paper's landmark Procrustes + TPS), and
    in the scan's raw pose (far queries, a k-d tree's worst case). Checks the indices agree."""
    from scipy.spatial import cKDTree

    c = correspond(reference, ref_lm, scan, scan_lm)
    warped = c.tps(c.transform.apply(scan.vertices)[None])[0]
    for name, pts in (("the warped scan (the pipeline's search)", warped), ("the scan in its raw pose", scan.vertices)):
        q, p = reference.vertices.double().numpy(), pts.double().numpy()
        t = time.perf_counter()
        _, idx = cKDTree(p).query(q, workers=-1)
        t_scipy = time.perf_counter() - t
        t = time.perf_counter()
        nn = nearest_neighbors(reference.vertices, pts)
        t_nn = time.perf_counter() - t
        same = bool(np.array_equal(nn.indices.reshape(-1).numpy(), idx))
        print(f"  nearest neighbours (CPU) {reference.num_vertices:,} x {scan.num_vertices:,}, {name}: torchmorph "
              f"{t_nn:.3f} s, scipy cKDTree (default build) {t_scipy:.3f} s, same indices: {same}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scans", type=int, default=40)
    ap.add_argument("--resolution", type=int, default=512)
    ap.add_argument("--skip-real", action="store_true")
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--skip-sfm", action="store_true")
    ap.add_argument("--landmark-noise", type=float, default=BENCHMARK_SCAN["landmark_noise"],
                    help="landmark picking noise of the SFM scans, mm (0: exact landmarks)")
    ap.add_argument("--device", default="cpu", help="device of the speed part (e.g. cuda)")
    ap.add_argument("--batch", type=int, default=40, help="scans in the speed part's batch (0: skip it)")
    ap.add_argument("--trimesh", action="store_true",
                    help="also run trimesh's nricp_sumner on the first SFM scan and on the real pair "
                         "(about 6 + 7 minutes; needs rtree)")
    a = ap.parse_args()
    d = require_data()
    torch.manual_seed(0)
    if not a.skip_sfm:
        sfm_benchmark(d, a.scans, a.resolution, a.trimesh, a.landmark_noise)
    if not a.skip_real:
        real_pair(d, a.trimesh)
    if not a.skip_speed:
        speed(d, a.device, a.batch)


if __name__ == "__main__":
    main()
