"""Benchmark: PCA fit time and peak memory (vs scikit-learn), metrics at the paper's scale, decode
throughput, loading a Basel-Face-Model-size statismo ``.h5`` (time and peak memory; needs h5py).

    python experiments/bench_model.py [--skip-large]

Data: low-rank random shapes (50 latent modes + noise), float32.
"""
from __future__ import annotations

import argparse
import gc
import time

import torch

from _common import PeakMemory, best_time, mb
from torchmorph.evaluate import compactness, generalization, specificity
from torchmorph.model import fit_pca


def shapes(S, N, rank=50, seed=0):
    g = torch.Generator().manual_seed(seed)
    basis = torch.randn(rank, N * 3, generator=g) / (N * 3) ** 0.5 * 200
    coef = torch.randn(S, rank, generator=g) * torch.linspace(3, 0.1, rank)
    return (coef @ basis + 0.1 * torch.randn(S, N * 3, generator=g)).reshape(S, N, 3)


def bench_fit(S, N, k, randomized):
    X = shapes(S, N)
    gc.collect()
    with PeakMemory() as pm:
        t = time.perf_counter()
        m = fit_pca(X, n_components=k, randomized=randomized)
        dt = time.perf_counter() - t
    line = f"fit_pca {S} x {N:,} vertices (k={m.num_components}{', randomized' if randomized else ''}): " \
           f"{dt:.2f} s, peak extra memory {mb(pm.extra)} (data {mb(X.numel() * 4)})"
    try:
        from sklearn.decomposition import PCA

        Xf = X.reshape(S, -1).numpy()
        with PeakMemory() as pm2:
            t = time.perf_counter()
            PCA(n_components=k or min(S, 3 * N) - 1, svd_solver="randomized" if randomized else "auto",
                random_state=0).fit(Xf)
            ds = time.perf_counter() - t
        line += f"; scikit-learn PCA {ds:.2f} s, peak extra {mb(pm2.extra)}"
    except ImportError:
        line += "; scikit-learn not installed (pip install scikit-learn to compare)"
    print(line)
    return m, X


def bench_statismo(N=53_149, K=199, F=105_694):
    """A random orthonormal model of the Basel Face Model 2017's shape size, written at /shape as
    that file has it (float32, format 1.0) and read by load_model."""
    try:
        import h5py
    except ImportError:
        print("statismo load: h5py not installed (pip install 'torchmorph[h5]')")
        return
    import tempfile
    from pathlib import Path

    import numpy as np

    from torchmorph.io import load_model

    rng = np.random.default_rng(0)
    mean = (rng.standard_normal(3 * N) * 50).astype(np.float32)
    basis = np.linalg.qr(rng.standard_normal((3 * N, K), dtype=np.float32))[0]
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bfm_size.h5"
        with h5py.File(path, "w") as f:
            g = f.create_group("shape")
            g["model/mean"], g["model/pcaBasis"] = mean, basis
            g["model/pcaVariance"] = np.linspace(1e4, 1, K, dtype=np.float32)
            g["model/noiseVariance"] = np.float32([0])
            rep = g.create_group("representer")
            rep.attrs["name"] = "itkStandardMeshRepresenter"
            rep["points"], rep["cells"] = mean.reshape(N, 3).T, rng.integers(0, N, (3, F), dtype=np.int32)
            f["version/majorVersion"], f["version/minorVersion"] = 1, 0
        del basis
        gc.collect()
        with PeakMemory() as pm:
            t = time.perf_counter()
            m = load_model(path)
            dt = time.perf_counter() - t
    print(f"load_model of a statismo .h5 of {N:,} vertices x {K} components (Basel Face Model size): {dt:.2f} s, "
          f"peak extra memory {mb(pm.extra)} (the model itself {mb(m.components.numel() * 4)})")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--skip-large", action="store_true")
    a = ap.parse_args()
    print(f"CPU, {torch.get_num_threads()} threads")
    m, X = bench_fit(40, 40_000, None, False)
    ks = [1, 2, 5, 10, 20, 38]
    t = time.perf_counter()
    compactness(m)
    generalization(X, ks)
    t_gen = time.perf_counter() - t
    t = time.perf_counter()
    specificity(m, X, ks, n_samples=100)
    t_spec = time.perf_counter() - t
    print(f"metrics at 40 x 40,000: generalization (leave-one-out, {len(ks)} k) {t_gen:.2f} s, "
          f"specificity (100 samples, {len(ks)} k) {t_spec:.2f} s, total {t_gen + t_spec:.2f} s")
    mask = torch.rand(40, 40_000, generator=torch.Generator().manual_seed(1)) > 0.1
    t = time.perf_counter()
    mm = fit_pca(torch.where(mask[..., None], X, torch.nan), mask=mask, n_components=20)
    print(f"fit_pca 40 x 40,000 with 10% missing (k=20): {time.perf_counter() - t:.2f} s, "
          f"{mm.fit_report['iterations']} iterations, converged {mm.fit_report['converged']}")
    c = torch.randn(1024, m.num_components)
    td = best_time(lambda: m(c), repeat=5)
    print(f"decode B=1,024 x {m.num_vertices:,} vertices: {td * 1e3:.1f} ms ({1024 / td:,.0f} shapes/s)")
    bench_statismo()
    if not a.skip_large:
        del X, m
        bench_fit(1000, 50_000, 100, True)


if __name__ == "__main__":
    main()
