"""Exact nearest neighbours of points, batched and ragged.

Points are usually 3-D; any dimension ``D`` works the same (e.g. 6-D: a position and its
scaled normal, so that the nearest neighbour is close in place and in orientation).

Backends: on CPU a KD-tree (scipy's ``cKDTree``, float64, exact, multi-threaded); on CUDA a
blocked exact distance computation + argmin that never leaves the GPU. On the 2-core CPU,
brute force over 40,000 x 600,000 points costs about 100 s while the KD-tree (built with
``balanced_tree=False``, which builds far faster on scan grids) answers 54,000 x 580,000 in
0.2 s, so the KD-tree is the CPU backend. ``backend="torch"`` forces the blocked search on any
device (it is what tests compare against the KD-tree); a few queries (``FEW_QUERIES``) against
a set with no tree yet take it too. :class:`PointIndex` keeps the KD-tree of one point set for
many queries.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
from torch import Tensor

from .._checks import as_batch, check_finite, check_points
from ..errors import ShapeError

#: Memory budget of one (queries x points) distance block of the torch backend.
BLOCK_BYTES = 256 * 2**20
#: At most this many queries against a point set without a KD-tree yet: the blocked search
#: (23 landmarks against a 580k-vertex scan: 0.09 s, where building the tree alone costs 0.4 s).
FEW_QUERIES = 64


@dataclass
class NearestNeighbors:
    """Result of :func:`nearest_neighbors`.

    Attributes:
        indices: ``(B, M)`` int64 index into ``points`` of each query's nearest neighbour
            (-1 where none: an empty point set, a padded query, or beyond ``max_distance``).
        distances: ``(B, M)`` Euclidean distances (``inf`` where ``indices == -1``).
        found: ``(B, M)`` bool, ``indices >= 0``.
    """

    indices: Tensor
    distances: Tensor
    found: Tensor


def _lengths(lengths: Optional[Tensor], B: int, n: int, device) -> Tensor:
    if lengths is None:
        return torch.full((B,), n, dtype=torch.int64, device=device)
    lengths = torch.as_tensor(lengths, device=device).to(torch.int64)
    if lengths.shape != (B,) or bool((lengths < 0).any()) or bool((lengths > n).any()):
        raise ShapeError(f"lengths must be (B,) with values in [0, {n}]", f"({B},)", lengths.shape)
    return lengths


def nearest_neighbors(queries: Tensor, points: Tensor, *, query_lengths: Optional[Tensor] = None,
                      point_lengths: Optional[Tensor] = None, max_distance: Optional[float] = None,
                      backend: str = "auto") -> NearestNeighbors:
    """Exact nearest neighbour in ``points`` of every query point.

    Args:
        queries: ``(B, M, D)`` (or ``(M, D)``); usually ``D = 3``.
        points: ``(B, N, D)`` (or ``(N, D)``), same batch size and dimension.
        query_lengths: optional ``(B,)`` valid queries per item (ragged batches; padding ignored).
        point_lengths: optional ``(B,)`` valid points per item.
        max_distance: optional; matches farther than this are reported as not found.
        backend: ``"auto"`` (KD-tree on CPU, blocked search on CUDA), ``"kdtree"`` or ``"torch"``.

    Returns:
        :class:`NearestNeighbors` (unbatched input gives ``(M,)`` tensors).
    """
    dim = _dimension(points)
    check_points(queries, "queries", dim=dim)
    check_points(points, "points", dim=dim)
    q, single = as_batch(queries)
    p, _ = as_batch(points)
    if q.shape[0] != p.shape[0]:
        raise ShapeError("queries and points need the same batch size", f"({p.shape[0]}, M, 3)", q.shape)
    B, M, N = q.shape[0], q.shape[1], p.shape[1]
    ql = _lengths(query_lengths, B, M, q.device)
    pl = _lengths(point_lengths, B, N, q.device)
    idx = torch.full((B, M), -1, dtype=torch.int64, device=q.device)
    dist = torch.full((B, M), float("inf"), dtype=q.dtype, device=q.device)
    for b in range(B):
        m, n = int(ql[b]), int(pl[b])
        nn = PointIndex(p[b, :n], backend=backend).query(q[b, :m], max_distance=max_distance)
        idx[b, :m], dist[b, :m] = nn.indices, nn.distances
    found = idx >= 0
    if single:
        return NearestNeighbors(idx[0], dist[0], found[0])
    return NearestNeighbors(idx, dist, found)


def _dimension(points) -> int:
    """The dimension ``D`` of ``(B, N, D)`` or ``(N, D)`` points (3 where the shape says nothing,
    so that the shape check reports it)."""
    return int(points.shape[-1]) if isinstance(points, Tensor) and points.ndim in (2, 3) else 3


class PointIndex:
    """Nearest-neighbour index of one fixed point set ``(N, D)``, queried many times: the search
    of :func:`nearest_neighbors` (on CPU the KD-tree, built once on the first query; on CUDA, or
    with ``backend="torch"``, the blocked search).

    Example::

        index = PointIndex(scan_vertices)
        nn = index.query(queries)          # as nearest_neighbors(queries, scan_vertices)
    """

    def __init__(self, points: Tensor, backend: str = "auto"):
        if backend not in ("auto", "kdtree", "torch"):
            raise ValueError(f"unknown backend {backend!r}")
        check_points(points, "points", batched=False, dim=_dimension(points))
        check_finite(points, "points")
        self.points, self.backend = points, backend
        self._tree = None

    def query(self, queries: Tensor, max_distance: Optional[float] = None) -> NearestNeighbors:
        """Nearest indexed point of each of ``queries`` ``(M, D)``: :class:`NearestNeighbors`
        of ``(M,)`` tensors, as :func:`nearest_neighbors` gives."""
        check_points(queries, "queries", batched=False, dim=self.points.shape[-1])
        M, p = queries.shape[0], self.points
        if M == 0 or p.shape[0] == 0:
            idx = torch.full((M,), -1, dtype=torch.int64, device=queries.device)
            return NearestNeighbors(idx, torch.full((M,), float("inf"), dtype=queries.dtype, device=queries.device),
                                    idx >= 0)
        check_finite(queries, "queries")
        few = self._tree is None and M <= FEW_QUERIES and not queries.is_cuda
        if few and self.backend == "auto":                                   # float64, as the KD-tree
            i, d = _blocked(queries.double(), p.double())
        elif self.backend == "torch" or (self.backend == "auto" and queries.is_cuda):
            i, d = _blocked(queries, p)
        else:
            if self._tree is None:
                self._tree = _build_tree(p)
            i, d = _tree_query(self._tree, queries, p)
        d = d.to(queries.dtype)
        if max_distance is not None:
            far = d > max_distance
            i, d = i.masked_fill(far, -1), d.masked_fill(far, float("inf"))
        return NearestNeighbors(i, d, i >= 0)


def _build_tree(p: Tensor):
    from scipy.spatial import cKDTree

    return cKDTree(p.detach().cpu().double().numpy(), balanced_tree=False, compact_nodes=False)


def _tree_query(tree, q: Tensor, p: Tensor):
    d, i = tree.query(q.detach().cpu().double().numpy(), k=1, workers=-1)
    i = torch.from_numpy(i.astype(np.int64)).to(q.device)
    # distances recomputed in torch so that they are differentiable w.r.t. the inputs
    d = (q - p[i]).norm(dim=-1) if (q.requires_grad or p.requires_grad) else torch.from_numpy(d).to(q.device)
    return i, d


def _blocked(q: Tensor, p: Tensor):
    """Exact blocked search: centred coordinates, direct differences (no |a|^2-2ab+|b|^2)."""
    c = p.detach().mean(0)
    qc, pc = (q.detach() - c), (p.detach() - c)
    rows = max(1, BLOCK_BYTES // (4 * max(1, pc.shape[0])))
    best_i = torch.empty(qc.shape[0], dtype=torch.int64, device=q.device)
    for s in range(0, qc.shape[0], rows):
        d = torch.cdist(qc[s:s + rows], pc, compute_mode="donot_use_mm_for_euclid_dist")
        best_i[s:s + rows] = d.argmin(-1)
    return best_i, (q - p[best_i]).norm(dim=-1)
