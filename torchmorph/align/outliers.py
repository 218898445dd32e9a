"""Landmark sanity check: rows that lie far from the reference's once the shapes are aligned,
far more than faces differ (a swapped left / right pair, a file in another order, a landmark
clicked on the wrong feature)."""
from __future__ import annotations

import warnings
from typing import Optional, Sequence

import torch
from torch import Tensor

from ..errors import LandmarkWarning

#: A landmark is reported as suspect where its residual after the similarity alignment exceeds
#: this fraction of the landmark configuration's size (the reference landmarks' RMS distance
#: from their centroid, about 55 mm for the 23 control points of a face) ...
LANDMARK_OUTLIER_FRACTION = 0.75
#: ... and this many times the median landmark's residual (one of a few wrong rows, not a
#: different face). Faces alone stay below both: among 200 SFM faces (the 23 control points,
#: with and without 1 mm picking noise) the largest residual is 0.54 of the size and the largest
#: ratio 8.5; among 117 procedural faces 0.48 and 10.3; template -> james 0.34 and 4.4. A
#: swapped left / right pair of eye corners lies at 1.55 and 12x; a landmark clicked 40 mm off
#: (0.73) is within what faces do and goes unreported.
LANDMARK_OUTLIER_FACTOR = 4.0
#: ... checked only with at least this many landmarks (a median of fewer says little).
LANDMARK_OUTLIER_MIN_COUNT = 8


def landmark_size(points: Tensor) -> float:
    """The size of a landmark configuration ``(L, 3)``: its RMS distance from its centroid."""
    return float((points - points.mean(0)).norm(dim=-1).square().mean().sqrt())


def row_labels(rows: Sequence[int], names: Optional[Sequence[str]]) -> list:
    """``rows`` by landmark name where there are names, else as they are (for reports)."""
    return [names[r] for r in rows] if names else list(rows)


def suspect_landmarks(residuals: Tensor, size: float, fraction: float = LANDMARK_OUTLIER_FRACTION,
                      factor: float = LANDMARK_OUTLIER_FACTOR) -> Tensor:
    """Rows ``(k,)`` of the landmarks that look misplaced, swapped or out of order: residual
    ``(L,)`` (after the similarity alignment, reference units) above ``fraction * size`` and
    ``factor`` times the median residual, far more than faces differ (see
    :data:`LANDMARK_OUTLIER_FACTOR`). ``size``: the reference landmarks' :func:`landmark_size`.
    None are suspect with fewer than :data:`LANDMARK_OUTLIER_MIN_COUNT` landmarks."""
    if residuals.shape[0] < LANDMARK_OUTLIER_MIN_COUNT:
        return torch.zeros(0, dtype=torch.int64, device=residuals.device)
    bad = (residuals > fraction * size) & (residuals > factor * residuals.median())
    return torch.nonzero(bad).reshape(-1)


def check_landmarks(residuals: Tensor, reference: Tensor, names: Optional[Sequence[str]] = None,
                    what: str = "scan landmarks", against: str = "the reference's",
                    landmarks: Optional[Tensor] = None) -> dict:
    """Each landmark's residual ``residuals (L,)`` (after the similarity alignment onto the
    ``reference (L, 3)`` landmarks, reference units) and the suspect rows
    (:func:`suspect_landmarks`), as ``{"landmark_residuals": [...], "suspect_landmarks": [rows],
    "swapped_landmarks": [[i, j], ...]}``; warns (:class:`~torchmorph.errors.LandmarkWarning`)
    naming the rows (and ``names``) when there are any (``what`` and ``against`` name the two
    sets in its message). Given the ``landmarks (L, 3)`` themselves, pairs of suspect rows that
    fit once exchanged are named as swapped (:func:`swapped_pairs`)."""
    size = landmark_size(reference)
    rows = suspect_landmarks(residuals, size).tolist()
    pairs = swapped_pairs(landmarks, reference, rows) if landmarks is not None else []
    if rows:
        label = [f"{r}{f' ({names[r]})' if names else ''}" for r in range(residuals.shape[0])]
        which = ", ".join(f"row {label[r]} {float(residuals[r]) / size:.2f}" for r in rows)
        swaps = "".join(f"; rows {label[i]} and {label[j]} fit once exchanged" for i, j in pairs)
        warnings.warn(f"{what}: {len(rows)} lie far from {against} after the similarity alignment "
                      f"({which} of the landmarks' size, more than faces differ{swaps}): misplaced, swapped or "
                      f"in another order?", LandmarkWarning, stacklevel=3)
    return {"landmark_residuals": residuals.tolist(), "suspect_landmarks": rows, "swapped_landmarks": pairs}


#: At most this many suspect rows are tried pairwise by :func:`swapped_pairs`.
SWAP_MAX_SUSPECTS = 6


def aligned_residuals(landmarks: Tensor, reference: Tensor) -> Tensor:
    """Each landmark's distance ``(L,)`` from the ``reference (L, 3)`` once ``landmarks (L, 3)``
    are aligned onto it by the similarity Procrustes (float64)."""
    from .procrustes import procrustes

    x, ref = landmarks.to(torch.float64), reference.to(torch.float64)
    return (procrustes(x, ref).apply(x) - ref).norm(dim=-1)


def swapped_pairs(landmarks: Tensor, reference: Tensor, rows: Sequence[int]) -> list:
    """Pairs ``[i, j]`` of the suspect ``rows`` of ``landmarks (L, 3)`` that, exchanged, are
    suspect no more and leave no new suspect (aligned onto ``reference (L, 3)`` again), each row
    in at most one pair, the best first."""
    if not 2 <= len(rows) <= SWAP_MAX_SUSPECTS:
        return []
    x, ref = landmarks.to(torch.float64), reference.to(torch.float64)
    size = landmark_size(ref)
    found = []
    for a in range(len(rows)):
        for b in range(a + 1, len(rows)):
            i, j = rows[a], rows[b]
            y = x.clone()
            y[[i, j]] = y[[j, i]]
            res = aligned_residuals(y, ref)
            still = set(suspect_landmarks(res, size).tolist())
            if not still & {i, j} and still <= set(rows):
                found.append((float(res[i] + res[j]), i, j))
    pairs, used = [], set()
    for _, i, j in sorted(found):
        if i not in used and j not in used:
            pairs.append([i, j])
            used |= {i, j}
    return pairs
