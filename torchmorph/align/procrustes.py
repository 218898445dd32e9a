"""Similarity Procrustes (Umeyama 1991) and generalized Procrustes analysis."""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from .._checks import as_batch, check_finite, check_point_pair, check_points
from ..errors import DegenerateWarning, LandmarkError, ShapeError
from .transforms import SimilarityTransform

#: Relative size below which a point set counts as coincident / collinear.
DEGENERACY_TOL = 1e-9


def _weighted_mean(x: Tensor, w: Tensor) -> Tensor:
    return (w[..., None] * x).sum(-2) / w.sum(-1)[..., None]


def procrustes(source: Tensor, target: Tensor, weights: Optional[Tensor] = None, *,
               scaling: bool = True, allow_reflection: bool = False) -> SimilarityTransform:
    """Least-squares similarity transform mapping ``source`` onto ``target`` (Umeyama).

    Minimises ``sum_i w_i |s R x_i + t - y_i|^2``. With centred ``X, Y`` and
    ``Sigma = Y^T W X / sum(w) = U D V^T``: ``R = U S V^T`` with ``S = diag(1, 1, sign det(U V^T))``
    (``S = I`` when reflections are allowed), ``s = tr(D S) / var_w(X)``, ``t = mu_y - s R mu_x``.
    Solved in float64; the result has the inputs' dtype.

    Args:
        source: ``(B, L, 3)`` or ``(L, 3)`` points.
        target: same shape as ``source``.
        weights: optional ``(B, L)`` / ``(L,)`` non-negative weights.
        scaling: estimate the scale (else ``s = 1``).
        allow_reflection: allow ``det R = -1``.

    Returns:
        :class:`SimilarityTransform` with batch ``B`` (1 for unbatched input).

    Raises:
        ShapeError: shapes differ or are not ``(B, L, 3)``; NonFiniteError: NaN/inf;
        LandmarkError: fewer than 3 points or no positive weight.

    Warns:
        DegenerateWarning: coincident or collinear source/target points (ill-posed rotation).
    """
    check_point_pair(source, target)
    X, _ = as_batch(source)
    Y, _ = as_batch(target)
    B, L, _ = X.shape
    if L < 3:
        raise LandmarkError(f"procrustes needs at least 3 points, got {L}")
    X64, Y64 = X.double(), Y.double()
    if weights is None:
        w = torch.ones(B, L, dtype=torch.float64, device=X.device)
    else:
        w = weights.double()
        w = w[None] if w.ndim == 1 else w
        if w.shape != (B, L):
            raise ShapeError("weights must match the points", f"({B}, {L})", weights.shape)
        check_finite(w, "weights")
        if bool((w < 0).any()) or bool((w.sum(-1) <= 0).any()):
            raise LandmarkError("weights must be non-negative with a positive sum per batch item")
    mu_x, mu_y = _weighted_mean(X64, w), _weighted_mean(Y64, w)
    Xc, Yc = X64 - mu_x[:, None], Y64 - mu_y[:, None]
    wn = w / w.sum(-1, keepdim=True)
    var_x = (wn * (Xc ** 2).sum(-1)).sum(-1)                        # (B,)
    sigma = torch.einsum("bl,bli,blj->bij", wn, Yc, Xc)              # (B, 3, 3) target x source
    U, D, Vh = torch.linalg.svd(sigma)
    _warn_degenerate(D, var_x, (wn * (Yc ** 2).sum(-1)).sum(-1))
    d = torch.ones(B, 3, dtype=torch.float64, device=X.device)
    if not allow_reflection:
        det = torch.linalg.det(U @ Vh)
        d = torch.cat([d[:, :2], torch.where(det < 0, -1.0, 1.0)[:, None]], dim=1)
    R = U @ (d[:, :, None] * Vh)
    if scaling:
        s = (D * d).sum(-1) / var_x
    else:
        s = torch.ones(B, dtype=torch.float64, device=X.device)
    t = mu_y - s[:, None] * (mu_x[:, None, :] @ R.transpose(-1, -2))[:, 0]
    dt = source.dtype
    return SimilarityTransform(s.to(dt), R.to(dt), t.to(dt))


def _warn_degenerate(D: Tensor, var_x: Tensor, var_y: Tensor) -> None:
    scale = (var_x * var_y).sqrt().clamp_min(torch.finfo(torch.float64).tiny)
    if bool((var_x <= DEGENERACY_TOL * var_x.max().clamp_min(1e-300)).any()) or bool((var_y <= 0).any()):
        warnings.warn("procrustes: source or target points are coincident; the transform is "
                      "ill-posed", DegenerateWarning, stacklevel=3)
    elif bool((D[:, 1] <= DEGENERACY_TOL ** 0.5 * scale).any()):
        warnings.warn("procrustes: points are collinear; the rotation about their line is "
                      "undetermined", DegenerateWarning, stacklevel=3)


def procrustes_rms(source: Tensor, target: Tensor, transform: SimilarityTransform) -> Tensor:
    """Root-mean-square residual ``(B,)`` of ``transform(source)`` against ``target``."""
    x, _ = as_batch(source)
    y, _ = as_batch(target)
    return (transform.apply(x) - y).square().sum(-1).mean(-1).sqrt()


@dataclass
class GPAResult:
    """Result of :func:`generalized_procrustes`.

    Attributes:
        aligned: ``(S, L, 3)`` shapes mapped into the mean's frame.
        mean: ``(L, 3)`` Procrustes mean, in the frame and scale of ``shapes[0]``.
        transforms: batch of ``S`` transforms, ``aligned[i] = transforms[i](shapes[i])``.
        converged: whether the mean moved less than ``tol`` (relative) before ``max_iter``.
        iterations: number of iterations run.
        history: RMS change of the mean per iteration (relative to its size).
    """

    aligned: Tensor
    mean: Tensor
    transforms: SimilarityTransform
    converged: bool
    iterations: int
    history: list


def generalized_procrustes(shapes: Tensor, *, scaling: bool = True, max_iter: int = 100,
                           tol: float = 1e-8) -> GPAResult:
    """Generalized Procrustes analysis: align ``S`` shapes to their common mean.

    Alternates (1) aligning every shape to the current mean by :func:`procrustes` and (2)
    re-estimating the mean as their average, itself aligned to ``shapes[0]`` so the gauge
    (frame and scale) is that of the first shape.

    Args:
        shapes: ``(S, L, 3)`` with ``S >= 2``.
        scaling: similarity (True) or rigid (False) alignment.
        max_iter: iteration cap.
        tol: stop when the mean's RMS change divided by its RMS size falls below this.

    Returns:
        :class:`GPAResult`.
    """
    check_points(shapes, "shapes", batched=True)
    check_finite(shapes, "shapes")
    S = shapes.shape[0]
    if S < 2:
        raise ShapeError("generalized_procrustes needs at least 2 shapes", "(S>=2, L, 3)", shapes.shape)
    ref = shapes[0:1]
    mean = shapes[0]
    history, converged, it = [], False, 0
    for it in range(1, max_iter + 1):
        T = procrustes(shapes, mean.expand_as(shapes), scaling=scaling)
        aligned = T.apply(shapes)
        new_mean = aligned.mean(0)
        G = procrustes(new_mean[None], ref, scaling=scaling)       # fix the gauge to shapes[0]
        new_mean = G.apply(new_mean[None])[0]
        size = (new_mean - new_mean.mean(0)).square().sum(-1).mean().sqrt()
        change = float((new_mean - mean).square().sum(-1).mean().sqrt() / size)
        history.append(change)
        mean = new_mean
        if change < tol:
            converged = True
            break
    T = procrustes(shapes, mean.expand_as(shapes), scaling=scaling)
    return GPAResult(T.apply(shapes), mean, T, converged, it, history)
