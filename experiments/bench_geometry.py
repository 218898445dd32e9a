"""Benchmark: TPS fit + evaluation vs scipy's RBFInterpolator, batched Procrustes, exact
closest points on a 1.15M-face scan (the rings search against libigl's AABB tree).

    python experiments/bench_geometry.py

Prints times, the speed-up over scipy, the peak extra memory of the TPS evaluation, and the
closest-point searches' times and their largest difference in distance (also for the searches
that CUDA takes, run on the CPU).
"""
from __future__ import annotations

import gc
import time

import numpy as np
import torch
from scipy.interpolate import RBFInterpolator

from _common import PeakMemory, best_time, mb
from torchmorph.align import fit_tps, procrustes
from torchmorph.data import procedural_faces, simulate_scan
from torchmorph.ops import SurfaceIndex, nearest_neighbors
from torchmorph.structures import compute_vertex_normals


def main():
    torch.manual_seed(0)
    N, L = 600_000, 23
    # face-like coordinates in mm, far from the origin (as scans come)
    x = (torch.randn(N, 3) * torch.tensor([70.0, 90.0, 50.0]) + torch.tensor([300.0, -200.0, 900.0]))
    p = x[torch.randperm(N)[:L]].clone()
    q = p + 3.0 * torch.randn(L, 3)
    xn, pn, qn = x.double().numpy(), p.double().numpy(), q.double().numpy()

    t_scipy = best_time(lambda: RBFInterpolator(pn, qn, kernel="cubic", degree=1)(xn), repeat=3)
    t_fit = best_time(lambda: fit_tps(p, q), repeat=10)
    t_torch = best_time(lambda: fit_tps(p, q)(x), repeat=5)
    t_torch64 = best_time(lambda: fit_tps(p.double(), q.double())(x.double()), repeat=3)
    ref = RBFInterpolator(pn, qn, kernel="cubic", degree=1)(xn)
    err32 = np.abs(fit_tps(p, q)(x).double().numpy() - ref).max()
    err64 = np.abs(fit_tps(p.double(), q.double())(x.double()).numpy() - ref).max()
    gc.collect()
    f = fit_tps(p, q)
    with PeakMemory() as pm:
        y = f(x)
    out_bytes = y.numel() * y.element_size()
    print(f"TPS, {L} control points, fit + evaluation on {N:,} points (CPU, {torch.get_num_threads()} threads)")
    print(f"  scipy RBFInterpolator(cubic, degree=1), float64 : {t_scipy:.3f} s")
    print(f"  torchmorph float32                              : {t_torch:.3f} s  ({t_scipy / t_torch:.1f}x faster)"
          f"   max |diff| vs scipy {err32:.2e} mm")
    print(f"  torchmorph float64                              : {t_torch64:.3f} s  ({t_scipy / t_torch64:.1f}x faster)"
          f"   max |diff| vs scipy {err64:.2e} mm")
    print(f"  torchmorph fit alone                            : {t_fit * 1e3:.2f} ms")
    print(f"  peak extra memory of the float32 evaluation     : {mb(pm.extra)} (output itself {mb(out_bytes)})")

    B = 10_000
    src = torch.randn(B, L, 3)
    R = torch.linalg.qr(torch.randn(B, 3, 3))[0]
    tgt = 1.3 * src @ R.transpose(1, 2) + torch.randn(B, 1, 3) + 0.01 * torch.randn(B, L, 3)
    t_pro = best_time(lambda: procrustes(src, tgt), repeat=5)
    print(f"Procrustes, B = {B:,} landmark sets of {L} points: {t_pro * 1e3:.1f} ms "
          f"({t_pro / B * 1e6:.2f} us per set)")

    closest_points()


def closest_points():
    """Index + query time of the exact closest-point searches on a 1260 x 1260 scan of a
    procedural face, for queries near its surface (0.2 mm off, as a refined correspondence's
    final match) and far from it (3 mm off, as the paper's surface target before refinement)."""
    pop = procedural_faces(1, seed=0, resolution=200)
    ref = pop.mesh(0)                                  # the scanned face: queries off its surface
    scan = simulate_scan(ref, n_angles=1260, n_heights=1260, range_noise=0.1, seed=0).mesh
    g = torch.Generator().manual_seed(0)
    n = compute_vertex_normals(ref.vertices, ref.faces)
    print(f"closest point on a scan of {scan.num_vertices:,} vertices / {scan.num_faces:,} faces "
          f"(index + query; {ref.num_vertices:,} queries)")
    for name, off in (("near (0.2 mm)", 0.2), ("far (3 mm)", 3.0)):
        q = ref.vertices + off * n * torch.randn(ref.num_vertices, 1, generator=g).sign()
        res = {}
        for be in ("rings", "aabb", "auto"):
            t = best_time(lambda: SurfaceIndex(scan.vertices, scan.faces, backend=be).query(q), repeat=3)
            idx = SurfaceIndex(scan.vertices, scan.faces, backend=be)
            res[be] = (t, idx.query(q).distances, idx.backend)
        diff = float((res["rings"][1] - res["aabb"][1]).abs().max())
        print(f"  {name:<14} rings {res['rings'][0]:.2f} s, AABB {res['aabb'][0]:.2f} s, auto -> "
              f"{res['auto'][2]} {res['auto'][0]:.2f} s; max |distance difference| {diff:.1e} mm")
        cuda_searches_on_cpu(scan, q, res["aabb"][1])


def cuda_searches_on_cpu(scan, q, exact):
    """The searches CUDA takes (the grid), here on the CPU against the CPU's: exactness, and
    their work as CPU time (not a GPU figure)."""
    tree = nearest_neighbors(q, scan.vertices, backend="kdtree")                  # also the warm-up
    t_tree = best_time(lambda: nearest_neighbors(q, scan.vertices, backend="kdtree"), repeat=3, warmup=0)
    t = time.perf_counter()
    grid = nearest_neighbors(q, scan.vertices, backend="grid")
    t_grid = time.perf_counter() - t
    same = torch.equal(grid.indices, tree.indices)
    t = time.perf_counter()
    d = SurfaceIndex(scan.vertices, scan.faces, backend="sites", site_search="grid").query(q).distances
    t_sites = time.perf_counter() - t
    print(f"    CUDA's searches run on this CPU: nearest vertex, grid {t_grid:.2f} s against the k-d tree's "
          f"{t_tree:.2f} s (same indices: {same}); closest point, sites over the grid {t_sites:.2f} s "
          f"(max |distance difference| to AABB {float((d - exact).abs().max()):.1e} mm)")


if __name__ == "__main__":
    main()
