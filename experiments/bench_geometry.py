"""Benchmark: TPS fit + evaluation vs scipy's RBFInterpolator, batched Procrustes.

    python experiments/bench_geometry.py

Prints times, the speed-up over scipy, and the peak extra memory of the TPS evaluation.
"""
from __future__ import annotations

import gc

import numpy as np
import torch
from scipy.interpolate import RBFInterpolator

from _common import PeakMemory, best_time, mb
from torchmorph.align import fit_tps, procrustes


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


if __name__ == "__main__":
    main()
