"""Building a :class:`~torchmorph.model.PCAModel` from corresponded shapes, with missing data.

Centred PCA by the Gram matrix (``3N >> S``: an ``S x S`` eigenproblem in float64), or by
randomized SVD for large ``S``. Missing correspondences (the paper discards points beyond its
threshold) are imputed by iterative low-rank (PPCA-style) estimation: fill, fit a rank-``q``
model, re-estimate every shape's missing vertices from its observed ones by the model's MAP
reconstruction, and repeat until the imputed values stop moving. Deleting vertices or filling
the mean would bias both the mean and the modes.
"""
from __future__ import annotations

import numbers
import time
import warnings
from typing import Optional, Sequence, Union

import torch
from torch import Tensor

from .._checks import check_points
from ..align import procrustes
from ..errors import ConvergenceWarning, DegenerateError, DegenerateWarning, ShapeError
from .morphable import PCAModel

#: Variance fraction that sets the rank of the missing-data model when ``n_components`` is None.
IMPUTATION_VARIANCE = 0.98
#: Over-relaxation of the imputation updates (1 = plain EM; larger converges faster on the
#: correlated, border-shaped gaps that correspondence leaves).
RELAX = 1.8
#: Above this many shapes (and when fewer components are asked for) PCA uses randomized SVD.
RANDOMIZED_MIN_SHAPES = 500
#: A component whose standard deviation is below this fraction of the first's is round-off (the
#: shapes do not vary along it): never kept, even when ``n_components`` asks for it.
ZERO_VARIANCE = 1e-6


def _pca(X: Tensor, k: Optional[int], randomized: Optional[bool] = None) -> tuple[Tensor, Tensor, Tensor]:
    """Centred PCA of rows ``X`` ``(S, D)``: (mean (D,), components (k, D), stddev (k,))."""
    S, D = X.shape
    mean = X.mean(0)
    Xc = X - mean
    kmax = min(S - 1, D)
    k = kmax if k is None else min(k, kmax)
    if randomized is None:
        randomized = S >= RANDOMIZED_MIN_SHAPES and k < kmax // 2
    if randomized:
        U, Sv, V = torch.svd_lowrank(Xc, q=min(k + 10, kmax), niter=4)
        comps, sd = V[:, :k].T, Sv[:k] / (S - 1) ** 0.5
    elif D >= S:
        G = (Xc.double() @ Xc.double().T)                                # (S, S) Gram matrix
        evals, U = torch.linalg.eigh(G)
        evals, U = evals.flip(0)[:k].clamp_min(0), U.flip(1)[:, :k]
        comps = (U.T.to(Xc.dtype) @ Xc) / evals.sqrt().clamp_min(1e-300).to(Xc.dtype)[:, None]
        comps = torch.nn.functional.normalize(comps, dim=1)
        sd = (evals / (S - 1)).sqrt().to(Xc.dtype)
    else:
        C = (Xc.double().T @ Xc.double()) / (S - 1)
        evals, V = torch.linalg.eigh(C)
        comps, sd = V.flip(1)[:, :k].T.to(Xc.dtype), evals.flip(0)[:k].clamp_min(0).sqrt().to(Xc.dtype)
    return mean, comps, sd


def _component_spec(spec):
    """``n_components`` as a Python ``int`` (at least 1), ``float`` (a fraction in (0, 1)) or None:
    a NumPy integer counts as a count and a NumPy float as a fraction, as they read."""
    if spec is None:
        return None
    if isinstance(spec, numbers.Integral) and not isinstance(spec, bool) and spec >= 1:
        return int(spec)
    if isinstance(spec, numbers.Real) and not isinstance(spec, numbers.Integral) and 0 < spec < 1:
        return float(spec)
    raise ValueError(f"n_components must be None, an integer of at least 1 or a variance fraction in (0, 1), "
                     f"got {spec!r}")


def _n_components(spec, sd_full: Tensor) -> int:
    if spec is None:
        return int((sd_full > 1e-3 * sd_full.max()).sum())     # the rest is round-off
    if isinstance(spec, float) and 0 < spec < 1:
        ratio = torch.cumsum(sd_full.square(), 0) / sd_full.square().sum()
        return int((ratio < spec).sum()) + 1
    return int(spec)


def align_shapes(shapes: Tensor, mask: Tensor, scaling: bool = False, max_iter: int = 50, tol: float = 1e-8):
    """Generalized Procrustes of shapes ``(S, N, 3)`` on their observed vertices (``mask (S, N)``).

    The mean is kept in the frame of ``shapes[0]``. Returns ``(aligned (S, N, 3), transforms)``;
    unobserved vertices are carried along by each shape's transform (their NaNs become 0 first).
    """
    w = mask.to(shapes.dtype)
    x = torch.nan_to_num(shapes)
    mean = x[0]
    ref = x[0:1]
    for _ in range(max_iter):
        T = procrustes(x, mean.expand_as(x), w, scaling=scaling)
        y = T.apply(x)
        new = (y * w[..., None]).sum(0) / w.sum(0).clamp_min(1)[:, None]
        G = procrustes(new[None], ref, w[0:1], scaling=scaling)          # gauge: frame of shape 0
        new = G.apply(new[None])[0]
        change = float((new - mean).norm(dim=-1).mean() / (new - new.mean(0)).norm(dim=-1).mean())
        mean = new
        if change < tol:
            break
    T = procrustes(x, mean.expand_as(x), w, scaling=scaling)
    return T.apply(x), T


def fit_pca(shapes: Tensor, faces: Optional[Tensor] = None, mask: Optional[Tensor] = None, *,
            n_components: Union[None, int, float] = None, align: str = "none", align_scaling: bool = False,
            max_iter: int = 300, tol: float = 1e-3, randomized: Optional[bool] = None,
            landmark_ids: Optional[Tensor] = None, landmark_names: Optional[Sequence[str]] = None) -> PCAModel:
    """Fit a PCA shape model to corresponded shapes.

    Args:
        shapes: ``(S, N, 3)`` shapes in correspondence (NaN allowed where ``mask`` is False).
        faces: ``(F, 3)`` shared topology.
        mask: optional ``(S, N)`` bool, True where the correspondence was found.
        n_components: None (all with non-zero variance), an int, or a float in (0, 1): the
            fraction of variance to keep.
        align: ``"gpa"`` (generalized Procrustes on the observed vertices first) or ``"none"``.
        align_scaling: let GPA remove scale too (default False: size stays in the model).
        max_iter, tol: the missing-data iterations and their stopping tolerance (relative RMS
            change of the imputed coordinates).
        randomized: force (True) or forbid (False) randomized SVD; default by size.
        landmark_ids, landmark_names: optional landmarks stored with the model.

    Returns:
        :class:`PCAModel`; ``model.fit_report`` holds the missing fraction, the iterations,
        whether they converged and the time taken.

    Raises:
        ShapeError: fewer than 2 shapes, or a mask of the wrong shape; ValueError: a vertex
        observed in fewer than 2 shapes, an unknown ``align``, or ``n_components`` neither an
        integer of at least 1 nor a fraction in (0, 1); DegenerateError: the shapes are all the
        same. More components asked for than the shapes vary in: only those they vary in are
        kept, with a :class:`~torchmorph.errors.DegenerateWarning`.
    """
    t0 = time.perf_counter()
    check_points(shapes, "shapes", batched=True)
    n_components = _component_spec(n_components)
    S, N, _ = shapes.shape
    if S < 2:
        raise ShapeError("fit_pca needs at least 2 shapes", "(S >= 2, N, 3)", shapes.shape)
    if mask is None:
        mask = torch.isfinite(shapes).all(-1)
    elif mask.shape != (S, N):
        raise ShapeError("mask must be (S, N)", f"({S}, {N})", mask.shape)
    mask = mask & torch.isfinite(shapes).all(-1)
    seen = mask.sum(0)
    if bool((seen < 2).any()):
        raise ValueError(f"{int((seen < 2).sum())} vertices are observed in fewer than 2 shapes; drop them "
                         f"from the reference or add shapes")
    if align == "gpa":
        shapes, _ = align_shapes(shapes, mask, align_scaling)
    elif align != "none":
        raise ValueError(f"align must be 'gpa' or 'none', got {align!r}")
    missing = float((~mask).float().mean())
    X = torch.nan_to_num(shapes).reshape(S, -1).clone()
    M = mask[..., None].expand(S, N, 3).reshape(S, -1)
    report = {"shapes": S, "vertices": N, "missing_fraction": missing, "iterations": 0, "converged": True}
    if missing > 0:
        X, report = _impute(X, M, n_components, max_iter, tol, report)
    mean, comps, sd = _pca(X, None if n_components is None or isinstance(n_components, float) else int(n_components),
                           randomized)
    if not bool(sd.max() > 0):
        raise DegenerateError(f"the {S} shapes do not vary{' after alignment' if align == 'gpa' else ''}: a model "
                              f"needs shapes that differ")
    k = _n_components(n_components, sd)
    varies = int((sd > ZERO_VARIANCE * sd.max()).sum())   # the others' directions are round-off
    if k > varies:
        warnings.warn(f"fit_pca: {k} components asked for, the {S} shapes vary in {varies} directions only: "
                      f"keeping {varies}", DegenerateWarning, stacklevel=2)
        k = varies
    comps, sd = comps[:k], sd[:k]
    model = PCAModel(mean.reshape(N, 3), comps.reshape(-1, N, 3), sd, faces, landmark_ids, landmark_names)
    report["components"] = k
    report["seconds"] = time.perf_counter() - t0
    model.fit_report = report
    return model


def _masked_grams(B: Tensor, M: Tensor) -> Tensor:
    """``G_s = B diag(M_s) B^T`` for every row ``s``: the full Gram minus each row's missing part
    (cheap: missing entries are few)."""
    Bd = B.double()
    full = Bd @ Bd.T
    G = full.expand(M.shape[0], -1, -1).clone()
    for s in range(M.shape[0]):
        miss = torch.nonzero(~M[s]).reshape(-1)
        if miss.numel():
            Bm = Bd[:, miss]
            G[s] -= Bm @ Bm.T
    return G


def _impute(X: Tensor, M: Tensor, n_components, max_iter: int, tol: float, report: dict):
    """Iterative low-rank imputation of the entries of ``X`` ``(S, D)`` where ``M`` is False."""
    S, D = X.shape
    obs = M.to(X.dtype)
    col_mean = (X * obs).sum(0) / obs.sum(0).clamp_min(1)
    X = torch.where(M, X, col_mean.expand_as(X))                          # start from the vertex means
    if n_components is None or isinstance(n_components, float):
        # rank of the imputation model: what explains IMPUTATION_VARIANCE (or the requested
        # fraction) of the mean-filled data; a full-rank model would reproduce any filling
        _, _, sd0 = _pca(X, None)
        q = _n_components(n_components if isinstance(n_components, float) else IMPUTATION_VARIANCE, sd0)
    else:
        q = int(n_components)
    q = max(1, min(q, S - 2))
    history = []
    converged = False
    for it in range(1, max_iter + 1):
        mean, comps, sd = _pca(X, q)
        # noise variance: the residual variance per coordinate on observed entries (PPCA)
        B = comps * sd[:, None]                                           # (q, D) scaled basis
        d = (X - mean) * obs
        G = _masked_grams(B, M)                                            # (S, q, q)
        rec = X - mean
        resid = ((rec - (rec @ comps.T) @ comps) * obs).square().sum() / obs.sum()
        s2 = float(resid.clamp_min(1e-12))
        G = G + s2 * torch.eye(q, dtype=G.dtype, device=G.device)
        c = torch.linalg.solve(G, (d @ B.T).double()[..., None])[..., 0].to(X.dtype)
        Xhat = mean + c @ B
        change = float(((Xhat - X) * (1 - obs)).square().sum().sqrt() / ((X - mean) * (1 - obs)).square().sum()
                       .sqrt().clamp_min(1e-30))
        X = torch.where(M, X, X + RELAX * (Xhat - X))                  # over-relaxed update
        history.append(change)
        if change < tol:
            converged = True
            break
    if not converged:
        warnings.warn(f"missing-data PCA stopped after {max_iter} iterations (change {history[-1]:.2e})",
                      ConvergenceWarning, stacklevel=3)
    report.update(iterations=len(history), converged=converged, history=history, imputation_rank=q)
    return X, report
