"""Model-quality metrics (Styner et al. 2003): compactness, generalization, specificity, and
per-vertex error maps. Distances are mean per-vertex Euclidean distances (model units, mm)."""
from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import Tensor

from ..model import PCAModel


#: Vertices per block in :func:`specificity` (keeps the temporaries cache-sized).
VERTEX_BLOCK = 256


def compactness(model: PCAModel) -> Tensor:
    """Cumulative explained-variance ratio ``(K,)``: entry ``k-1`` is the share of the first ``k``."""
    return torch.cumsum(model.explained_variance_ratio(), 0)


def per_vertex_error(prediction: Tensor, truth: Tensor, mask: Optional[Tensor] = None) -> Tensor:
    """Mean distance per vertex ``(N,)`` over a batch ``(B, N, 3)`` (``mask (B, N)``: where to count)."""
    d = (prediction - truth).norm(dim=-1)
    if mask is None:
        return d.mean(0)
    m = mask.to(d.dtype)
    return (torch.nan_to_num(d) * m).sum(0) / m.sum(0).clamp_min(1)


def mean_vertex_distance(a: Tensor, b: Tensor) -> Tensor:
    """``(B,)`` mean per-vertex distance between shapes ``(B, N, 3)``."""
    return (a - b).norm(dim=-1).mean(-1)


def _centred_gram_pca(G: Tensor, keep: Tensor):
    """PCA of the shapes ``keep`` from their Gram matrix: eigen-pairs of the centred Gram."""
    Gk = G[keep][:, keep]
    m = Gk.shape[0]
    H = torch.eye(m, dtype=G.dtype, device=G.device) - 1.0 / m
    evals, U = torch.linalg.eigh(H @ Gk @ H)
    return evals.flip(0), U.flip(1)


def generalization(shapes: Tensor, ks: Sequence[int]) -> Tensor:
    """Leave-one-out generalization error ``(len(ks),)``.

    For each shape ``i``: PCA of the other ``S - 1`` shapes (from one shared Gram matrix), the
    projection of shape ``i`` on the first ``k`` components, and its mean per-vertex distance to
    shape ``i``; averaged over ``i``.

    Args:
        shapes: ``(S, N, 3)`` complete shapes in correspondence (and alignment).
        ks: numbers of components (each ``<= S - 2``).
    """
    S, N, _ = shapes.shape
    X = shapes.reshape(S, -1).double()
    G = X @ X.T                                                      # (S, S), computed once
    kmax = max(ks)
    out = torch.zeros(len(ks), dtype=torch.float64)
    for i in range(S):
        keep = torch.arange(S) != i
        evals, U = _centred_gram_pca(G, keep)
        Xk = X[keep]
        mu = Xk.mean(0)
        C = (U[:, :kmax].T @ (Xk - mu)) / evals[:kmax].clamp_min(1e-300).sqrt()[:, None]   # (kmax, 3N)
        r = X[i] - mu
        a = C @ r                                                    # coefficients (kmax,)
        for j, k in enumerate(ks):
            rec = (a[:k] @ C[:k])
            out[j] += (r - rec).reshape(N, 3).norm(dim=-1).mean()
    return (out / S).to(shapes.dtype)


def specificity(model: PCAModel, shapes: Tensor, ks: Sequence[int], n_samples: int = 200,
                seed: int = 0, chunk: int = 128) -> Tensor:
    """Specificity ``(len(ks),)``: mean distance of ``n_samples`` random model shapes (first ``k``
    components) to their nearest training shape.

    Args:
        model: the model. shapes: ``(S, N, 3)`` its training shapes.
        ks: numbers of components. n_samples: samples per ``k``. seed: RNG seed.
    """
    g = torch.Generator().manual_seed(seed)
    c_all = torch.randn(n_samples, model.num_components, generator=g, dtype=model.mean.dtype).to(model.mean.device)
    Y = shapes.to(model.mean.dtype)
    out = []
    for k in ks:
        total = 0.0
        for s in range(0, n_samples, chunk):
            x = model(c_all[s:s + chunk, :k])                              # (b, N, 3)
            d = torch.zeros(x.shape[0], Y.shape[0], dtype=x.dtype, device=x.device)
            # blocks of vertices: the (b, S, block, 3) differences stay in the CPU cache
            for v in range(0, x.shape[1], VERTEX_BLOCK):
                xb, yb = x[:, None, v:v + VERTEX_BLOCK], Y[None, :, v:v + VERTEX_BLOCK]
                d += torch.linalg.vector_norm(xb - yb, dim=-1).sum(-1)
            total += float((d / x.shape[1]).min(1).values.sum())
        out.append(total / n_samples)
    return torch.tensor(out, dtype=model.mean.dtype)
