"""Landmark-free coarse alignment: trimmed similarity ICP from principal-axis starts.

With no landmarks, the pose of a scan relative to a template (a model's mean, a reference) is
unknown up to any rotation. The principal axes of both point sets give a frame each; the 24
proper rotations of the cube (every signed permutation of the axes with determinant +1) cover
the ambiguity of axis order and sign (a partial scan can order its axes differently from the
whole template). A partial scan's centroid is not the template's either (a half face's lies
some 3 cm to the side): each rotation starts with the data's centroid on 9 template points, its
centroid and 8 around it. From each start, a trimmed ICP pairs every data point with its nearest
template vertex (data -> template, so a partial scan only constrains what it covers), drops the
worst pairs and the pairs whose normals face away from each other, and refits the similarity
by weighted Procrustes, template -> data, so the residuals are in data units and shrinking the
template cannot lower them. The start with the lowest trimmed residual wins. All 216 run as
one batch (one nearest-neighbour lookup against 4,000 template vertices and one batched
Procrustes per iteration), on 300 of the data points for 10 iterations; then only the best 12
go on, on all 1,000. The lookups take, for each data point, the nearest of 8 template samples
kept per cell of a 32^3 grid (:class:`_CellCandidates`: the true nearest for 89% of the
points, 0.1 mm farther on average among pairs within 20 mm); the last 10 iterations and the
residuals that rank the poses pair exactly (a k-d tree), so each pose ends at the exact ICP's
fixed point.

A scan can also show more than the template: a whole head, with hair and neck, against a
face model. Paired data -> template, the template then grows over the head (james.obj against
the SFM mean: scale 1.52 where the landmarks give 1.09, 140 mm off). So ``subset="auto"`` (the
default), where the first search's trimmed residual shows the data does not lie within the
template (:data:`FORWARD_FIT_ENOUGH`), also runs the search the other way round, template
points paired with the data, from 312 starts (the template's centroid on the data's and on 12
points along the data's three axes:
a face lies to the front of a head's centroid), and keeps whichever pose has the lower trimmed
residual, both in the template's units. (In the data's units a pose that shrinks the template
gains: the reverse search then won on half faces at a scale of 0.47.)

Measured (``experiments/fit_without_landmarks.py``: SFM faces scanned, cut, turned at random;
found: the fit without landmarks within 1.5x + 0.1 mm of the fit with them), faces 0-8 (0-2
tuned the forward starts): complete, blob-occluded and frontal scans 27/27, left halves 9/9,
right halves 8/9 (9/9 with the fit's retry from the next pose, see
:data:`~torchmorph.fit.scan.RETRY_POSES`), lower faces 9/9 (8/9 in earlier versions, with exact
pairs throughout); 1.2-4.4 s per fit, median 2.3 (6-9 s with exact pairs throughout, 3-5 s
with them and the forward search alone, both before the fit's own speed-ups). On these face
scans the forward search alone runs (see :data:`FORWARD_FIT_ENOUGH`): 0.7-0.9 s on a
102k-vertex half scan, 1.8-2.2 s with the reverse one too (3.7 s with exact pairs, run side by
side in two threads), and the landmark-free fit of a 196k-vertex scan against a 54k-vertex
model takes 3.7-3.9 s (7.0 s with exact pairs). On james.obj (raw and cleaned), turned and
scaled at random in 16 poses, the reverse search finds the face every time with its starts
pruned after :data:`REVERSE_PRUNE_AFTER` = 20 iterations, 8 times in 16 after 10 (an earlier
pass had measured 8 of 8 in other poses, and 1.7-1.9 mm from the landmark fit's pose); the
fit without landmarks then lies 1.1-2.3 mm (mean) from the fit with 21 control landmarks. With
exact pairs and 6 survivors instead of 12 the reverse search lost it (133 mm), with 150 early
samples instead of 300 it did not. One real head is thin evidence:
pass landmarks where a wrong pose would cost much.
"""
from __future__ import annotations

import itertools
import warnings
from typing import Optional

import torch
from torch import Tensor

from .._checks import check_finite, check_points, check_spread
from ..errors import DegenerateWarning, ShapeError
from ..ops.knn import NearestNeighbors
from .procrustes import procrustes
from .transforms import SimilarityTransform


def cube_rotations(dtype=torch.float64, device=None) -> Tensor:
    """The 24 proper rotations of the cube ``(24, 3, 3)``: signed permutation matrices, det +1."""
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = torch.zeros(3, 3, dtype=dtype, device=device)
            for r, c in enumerate(perm):
                m[r, c] = signs[r]
            if torch.linalg.det(m) > 0:
                mats.append(m)
    return torch.stack(mats)


def _take(T: SimilarityTransform, rows: Tensor) -> SimilarityTransform:
    return SimilarityTransform(T.scale[rows], T.rotation[rows], T.translation[rows])


def _principal_frame(x: Tensor) -> Tensor:
    """Columns: principal axes of ``x`` ``(N, 3)``, largest variance first, right-handed."""
    c = x - x.mean(0)
    _, vecs = torch.linalg.eigh(c.T @ c)
    e = vecs.flip(-1)
    if torch.linalg.det(e) < 0:
        e = e.clone()
        e[:, 2] = -e[:, 2]
    return e


def coarse_align(template: Tensor, data: Tensor, *, template_normals: Optional[Tensor] = None,
                 data_normals: Optional[Tensor] = None, subset: str = "auto", num_samples: int = 1000,
                 template_samples: int = 4000, iterations: int = 60,
                 keep: float = 0.95, candidates: int = 1, prune_after: int = 10,
                 survivors: int = 12, anchor_offset: float = 0.25, early_samples: Optional[int] = 300,
                 reverse_prune_after: Optional[int] = None, seed: int = 0) -> SimilarityTransform:
    """Similarity ``template -> data`` without landmarks (see the module docstring).

    Args:
        template: ``(N, 3)`` template vertices (complete: a model's mean, a reference).
        data: ``(M, 3)`` data points (possibly a partial scan), any pose and scale.
        template_normals, data_normals: optional unit normals ``(N, 3)`` / ``(M, 3)``; pairs
            facing away from each other (negative dot product) are dropped and count as misses.
        subset: which side shows less of the surface. ``"data"``: the data lies within the
            template (a partial or complete face scan against a face template): data points
            are paired with the template. ``"template"``: the template lies within the data (a
            whole head with hair and neck against a face template): template points are paired
            with the data, from 312 starts (the 24 rotations, the template's centroid on the
            data's and on 12 points at ±0.25 and ±0.5 of its half extents along each of its
            axes, since a face lies to the front of a head's centroid). ``"auto"``: the
            ``"data"`` search, then, unless its trimmed residual is below
            :data:`FORWARD_FIT_ENOUGH` of the template's size (the data lies within it), the
            ``"template"`` search too; the pose with the lower trimmed residual wins (each
            measured in its own direction, both in the template's units: in the data's, a pose
            that shrinks the template would gain).
        num_samples: points paired (random subset; the data's, or with ``subset="template"``
            the template's). template_samples: points they are paired with (the other side's).
        iterations: ICP iterations per start.
        keep: fraction of the pairs kept (the nearest ones) in each Procrustes refit.
        candidates: how many of the best final poses to return, best first.
        prune_after, survivors: after ``prune_after`` iterations only the ``survivors`` best
            starts go on (the others have settled far from any fit by then).
        anchor_offset: the starts put the data's centroid on the template's centroid and, when
            this is not 0, on the 8 points around it at this fraction of the template's half
            extents along its two main axes (a partial scan's centroid is not the template's).
        early_samples: the first ``prune_after`` iterations use only this many of the data
            points (None: all ``num_samples``).
        reverse_prune_after: ``prune_after`` of the ``"template"`` search (None:
            :data:`REVERSE_PRUNE_AFTER`, or ``prune_after`` where that is larger).
        seed: sampling seed.

    Returns:
        :class:`SimilarityTransform` template -> data, float64, batch ``candidates`` (at most
        the number of survivors, of the searches run with ``"auto"``), best first.

    Raises:
        ValueError: unknown ``subset``.
        ShapeError: fewer than 3 points on either side, or normals of the wrong shape.
        NonFiniteError: NaN/inf coordinates. DegenerateError: either side's points coincide or
        lie on a line.
    """
    if subset not in ("auto", "data", "template"):
        raise ValueError(f"subset must be 'auto', 'data' or 'template', got {subset!r}")
    _check_inputs(template, data, template_normals, data_normals)
    run = dict(iterations=iterations, keep=keep, prune_after=prune_after, survivors=survivors,
               early_samples=early_samples, seed=seed)
    found = []                          # (poses template -> data best first, best residual in template units)
    if subset != "template":
        T, score = _search(template, data, template_normals, data_normals, template_samples, num_samples,
                           anchors="plane", anchor_offset=anchor_offset, **run)
        found.append((T, float(score[0] / T.scale[0])))         # data units -> template units
    # the template inside the data (roles swapped), unless the data was found to lie within the template
    if subset == "template" or (subset == "auto" and found[0][1] >= FORWARD_FIT_ENOUGH * _mean_radius(template)):
        late = max(prune_after, REVERSE_PRUNE_AFTER) if reverse_prune_after is None else reverse_prune_after
        T, score = _search(data, template, data_normals, template_normals, template_samples, num_samples,
                           anchors="axes", anchor_offset=REVERSE_ANCHOR_OFFSETS, labels=("data", "template"),
                           **dict(run, prune_after=late))
        found.append((T.inverse(), float(score[0])))            # already in template units
    found.sort(key=lambda f: f[1])                  # each search keeps its own ranking; the better one first
    T = SimilarityTransform(*(torch.cat([getattr(t, k) for t, _ in found])
                              for k in ("scale", "rotation", "translation")))
    return _take(T, torch.arange(min(candidates, T.batch_size), device=T.scale.device))


#: ``subset="auto"`` runs the reverse search only where the forward one's trimmed residual
#: (template units) exceeds this fraction of the template's mean distance from its centroid:
#: below it, the data lies within the template (a face scan against a face model), and the
#: reverse search costs 1.1 s on a 102k-vertex half scan for nothing. Measured against the
#: model of ``experiments/fit_without_landmarks.py``: 9 SFM faces x 6 cuts (complete, halves,
#: lower face, blobs, frontal; 256^2, random poses) 0.036-0.055; james.obj (a head) 0.165
#: in 4 random poses.
FORWARD_FIT_ENOUGH = 0.1


def _mean_radius(x: Tensor) -> float:
    x = x.to(torch.float64)
    return float((x - x.mean(0)).norm(dim=-1).mean())


#: The last ICP iterations of each search (and the final residuals) pair with the exact nearest
#: template samples, so that a pose ends at the exact ICP's fixed point (an exact copy of the
#: template: found to 1e-6 of its size, 0.03 mm off with approximate pairs to the end).
EXACT_ITERATIONS = 10

#: ``prune_after`` of the reverse search (a face template inside a head): its 312 starts are
#: ranked on ``early_samples`` template points, and after 10 iterations the start that ends at
#: the face was often among the pruned, where a larger template hugging the cranium was not.
#: james.obj (raw and cleaned, 8 random poses each) against the SFM mean: the best pose right
#: 8 of 16 times after 10 iterations, 11 with 24 survivors, 16 after 20 (0.19 s more a search).
REVERSE_PRUNE_AFTER = 20

#: Fractions of the data's half extents at which ``subset="template"`` places the template's
#: centroid (along each axis, both ways). On james.obj (a head) against the SFM mean, with
#: normals: 48 mm from the landmark pose at 0.4 alone, 1.7 mm at 0.5 alone and at these two
#: (the same in 8 random poses); 0.25 in the main plane only (the forward starts): 25 mm off.
REVERSE_ANCHOR_OFFSETS = (0.25, 0.5)


def _search(template: Tensor, data: Tensor, template_normals: Optional[Tensor], data_normals: Optional[Tensor],
            template_samples: int, num_samples: int, *, anchors: str, anchor_offset, iterations: int,
            keep: float, prune_after: int, survivors: int, early_samples: Optional[int],
            seed: int, labels: tuple = ("template", "data")) -> tuple:
    """One trimmed-ICP search pairing ``data`` points with ``template`` vertices: the poses
    template -> data and their trimmed residuals (data units), best first. ``labels``: what
    the caller calls the two sides, for errors."""
    from ..ops import PointIndex

    f64, dev = torch.float64, template.device
    g = torch.Generator().manual_seed(seed)
    tsel = torch.randperm(template.shape[0], generator=g)[:template_samples].to(template.device)
    X = template.to(f64)[tsel]                                  # a pose needs no full-resolution template
    sel = torch.randperm(data.shape[0], generator=g)[:num_samples].to(data.device)
    P = data.to(f64)[sel].to(dev)
    Pn = data_normals.to(f64)[sel].to(dev) if data_normals is not None else None
    Xn = template_normals.to(f64).to(dev)[tsel] if template_normals is not None else None
    check_spread(X, f"coarse_align {labels[0]}")
    check_spread(P, f"coarse_align {labels[1]}")
    index = PointIndex(X)                              # exact: the final residuals that rank the poses
    cells = _CellCandidates(X, index)                  # the ICP's pairs: near-exact and far cheaper
    T = _axis_starts(X, P, anchor_offset, anchors)
    miss = float((P - P.mean(0)).norm(dim=-1).max())                        # cost of a dropped pair
    Pall, Pnall = P, Pn
    if early_samples is not None:                      # the first prune_after iterations on a subset
        P, Pn = Pall[:early_samples], None if Pnall is None else Pnall[:early_samples]

    def pairs(T, nearest=cells):
        data_b = P.expand(T.batch_size, P.shape[0], 3)
        return (data_b, *_trimmed_pairs(nearest, Xn, T, data_b, Pn, max(3, int(round(keep * P.shape[0]))), miss))

    for it in range(iterations + 1):
        if it == prune_after and it < iterations:     # go on with the best starts only, on all the data points
            T = _take(T, pairs(T)[3].argsort()[:survivors])
            P, Pn = Pall, Pnall
        data_b, idx, w, score = pairs(T, index if it >= iterations - EXACT_ITERATIONS else cells)
        if it == iterations:
            break
        T = _refit(T, X[idx], data_b, w)
    order = score.argsort()
    return _take(T, order), score[order]


def _check_inputs(template: Tensor, data: Tensor, template_normals: Optional[Tensor],
                  data_normals: Optional[Tensor]) -> None:
    """:func:`coarse_align`'s argument checks (see its Raises)."""
    check_points(template, "template")
    check_points(data, "data")
    if template.ndim != 2 or data.ndim != 2 or template.shape[0] < 3 or data.shape[0] < 3:
        raise ShapeError("coarse_align needs (N, 3) template and data with at least 3 points each", "(N, 3)",
                         (tuple(template.shape), tuple(data.shape)))
    for n, x, name in ((template_normals, template, "template_normals"), (data_normals, data, "data_normals")):
        if n is not None and n.shape != x.shape:
            raise ShapeError(f"{name} must match its points", tuple(x.shape), tuple(n.shape))
    check_finite(template, "template")
    check_finite(data, "data")


def _axis_starts(X: Tensor, P: Tensor, anchor_offset=0.0, anchors: str = "plane") -> SimilarityTransform:
    """The starts ``X -> P``: the template's principal axes onto the data's under every cube
    rotation, at the ratio of their mean distances from the centroid, the data's centroid onto
    the template's (24 starts); with ``anchor_offset`` also onto template points offset from its
    centroid by that fraction of its half extents: ``"plane"``, the 8 around it along its two
    main axes (216 starts); ``"axes"``, the 6 along its three axes, both ways, for each of the
    fractions ``anchor_offset`` (a sequence; two: 312 starts)."""
    G = cube_rotations(X.dtype, X.device)
    Ex = _principal_frame(X)
    rot = _principal_frame(P) @ G @ Ex.T                                    # template axes -> data axes
    mx, mp = X.mean(0), P.mean(0)
    s0 = (P - mp).norm(dim=-1).mean() / (X - mx).norm(dim=-1).mean()
    points = [mx]
    if anchor_offset:
        ext = ((X - mx) @ Ex).abs().amax(0)
        if anchors == "plane":
            points = [mx + anchor_offset * (a * ext[0] * Ex[:, 0] + b * ext[1] * Ex[:, 1])
                      for a in (0, -1, 1) for b in (0, -1, 1)]
        else:
            points += [mx + o * sign * ext[k] * Ex[:, k] for o in anchor_offset for k in range(3) for sign in (-1, 1)]
    n = G.shape[0] * len(points)
    t = torch.cat([mp - s0 * (rot @ a) for a in points])
    return SimilarityTransform(s0.expand(n).clone(), rot.repeat(len(points), 1, 1), t)


class _CellCandidates:
    """Nearest template sample, nearly: a grid of ``cells``^3 boxes over the samples' bounding box
    (widened by ``pad`` of its extent on each side) keeps, for each box, the ``k`` samples
    nearest its centre (one exact ``k``-nearest query of the box centres, from ``index``); a
    query takes the nearest of its box's ``k`` (outside the grid, of the nearest box's), at its
    exact distance. Where the true nearest sample is not among them, the one taken is at most a
    box diagonal farther (inside the grid). On the coarse search's own queries (a 196k-vertex
    simulated face scan and the SFM mean, 4,000 samples): the true nearest for 89%, 0.1 mm
    farther on average among pairs within 20 mm. One batch of lookups per ICP iteration: no tree walk per query,
    on CPU and CUDA alike (a 196k-vertex scan: both searches 1.5-1.8 s instead of 3.7 s, the
    pose 0.4 mm from the exact search's)."""

    def __init__(self, X: Tensor, index, cells: int = 32, k: int = 8, pad: float = 0.25):
        lo, hi = X.min(0).values, X.max(0).values
        ext = (hi - lo).clamp_min(1e-12 * float((hi - lo).max()))     # a flat sample set: no zero division
        self.X, self.n = X, cells
        self.lo, self.h = lo - pad * ext, ext * (1 + 2 * pad) / cells
        g = torch.arange(cells, dtype=X.dtype, device=X.device) + 0.5
        centres = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) * self.h + self.lo
        self.candidates = index.knn(centres, min(k, X.shape[0]))[0]               # (cells^3, k)

    def query(self, q: Tensor) -> NearestNeighbors:
        c = ((q - self.lo) / self.h).floor().clamp(0, self.n - 1).long()
        cand = self.candidates[(c[:, 0] * self.n + c[:, 1]) * self.n + c[:, 2]]   # (M, k)
        d, j = (q[:, None] - self.X[cand]).norm(dim=-1).min(1)
        i = cand.gather(1, j[:, None])[:, 0]
        return NearestNeighbors(i, d, torch.ones_like(i, dtype=torch.bool))


def _trimmed_pairs(index, Xn: Optional[Tensor], T: SimilarityTransform, data_b: Tensor, Pn: Optional[Tensor],
                   k: int, miss: float) -> tuple:
    """Each data point's nearest template sample under each pose of ``T`` (batch ``B``):
    ``(indices (B, M), kept (B, M) bool, score (B,))``. Kept: among the ``k`` nearest pairs,
    facing each other where there are normals; the score is the mean of the ``k`` smallest
    distances (data units), a dropped pair counting ``miss``."""
    B, M = data_b.shape[:2]
    nn = index.query(T.inverse().apply(data_b).reshape(-1, 3))          # data in the template frame
    idx, d = nn.indices.reshape(B, M), nn.distances.reshape(B, M) * T.scale[:, None]   # data units
    if Xn is not None and Pn is not None:
        facing = (torch.einsum("bij,bmj->bmi", T.rotation, Xn[idx]) * Pn).sum(-1) >= 0
        d = torch.where(facing, d, torch.full_like(d, miss))
    w = (d <= d.kthvalue(k, dim=1, keepdim=True).values) & (d < miss)
    score = torch.where(w, d, torch.full_like(d, miss)).sort(dim=1).values[:, :k].mean(1)
    return idx, w, score


def _refit(T: SimilarityTransform, X: Tensor, data_b: Tensor, w: Tensor) -> SimilarityTransform:
    """Weighted Procrustes ``X (B, M, 3) -> data_b`` on the kept pairs ``w``; a pose whose refit
    is not finite (a collapsed start) stays as it was."""
    w = w.to(X.dtype)
    w[w.sum(1) < 3] = 1.0                                                # a hopeless start: keep it solvable
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DegenerateWarning)
        new = procrustes(X, data_b, w)                                   # template -> data
    ok = torch.isfinite(new.scale) & (new.scale > 0) & torch.isfinite(new.rotation).all((1, 2)) \
        & torch.isfinite(new.translation).all(1)
    return SimilarityTransform(torch.where(ok, new.scale, T.scale), torch.where(ok[:, None, None], new.rotation,
                               T.rotation), torch.where(ok[:, None], new.translation, T.translation))
