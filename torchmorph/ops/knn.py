"""Exact nearest neighbours of points, batched and ragged.

Points are usually 3-D; any dimension ``D`` works the same (e.g. 6-D: a position and its
scaled normal, so that the nearest neighbour is close in place and in orientation).

Backends: on CPU a KD-tree (scipy's ``cKDTree``, float64, exact, multi-threaded); on CUDA a
uniform grid over the first 3 coordinates (:class:`~torchmorph.ops.grid.PointGrid`: sorting,
``searchsorted`` and gathering, exact, one grid for a whole ragged batch; points of 1 or 2
dimensions take a blocked exact distance computation + argmin); neither leaves the GPU. On the 2-core CPU,
brute force over 40,000 x 600,000 points costs about 100 s while the KD-tree (built with
``balanced_tree=False``, which builds far faster on scan grids) answers 54,000 x 580,000 in
0.2 s, so the KD-tree is the CPU backend (the grid takes 0.5 s there). ``backend="torch"``
forces the blocked search and ``backend="grid"`` the grid on any device (the tests compare
both with the KD-tree); a few queries (``FEW_QUERIES``) against a set with no tree yet take
the blocked search. :class:`PointIndex` keeps the KD-tree of one point set for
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
from .grid import PointGrid, blocked_knn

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
        backend: ``"auto"`` (KD-tree on CPU; on CUDA the grid, or the blocked search for points
            of 1 or 2 dimensions), ``"kdtree"``, ``"grid"`` (3 dimensions or more) or ``"torch"``
            (blocked).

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
    if _use_grid(backend, q, dim, int(ql.sum())):
        idx, dist = _grid_batch(q, p, ql, pl, max_distance)
    else:
        idx, dist = _each_item(q, p, ql, pl, max_distance, backend)
    found = idx >= 0
    if single:
        return NearestNeighbors(idx[0], dist[0], found[0])
    return NearestNeighbors(idx, dist, found)


def _use_grid(backend: str, q: Tensor, dim: int, num_queries: int) -> bool:
    if backend == "grid":
        if dim < 3:
            raise ValueError(f"backend 'grid' needs points of at least 3 dimensions, got {dim}")
        return True
    return backend == "auto" and q.is_cuda and dim >= 3 and num_queries > FEW_QUERIES


def _grid_batch(q: Tensor, p: Tensor, ql: Tensor, pl: Tensor, max_distance: Optional[float]):
    """All items at once through one :class:`PointGrid` (each item one of its sets)."""
    B, M, N = q.shape[0], q.shape[1], p.shape[1]
    dev = q.device
    item = torch.arange(B, device=dev)[:, None]
    qmask = torch.arange(M, device=dev)[None] < ql[:, None]
    pmask = torch.arange(N, device=dev)[None] < pl[:, None]
    qs, pts, q_item = q[qmask], p[pmask], item.expand(B, M)[qmask]
    check_finite(pts, "points")
    check_finite(qs, "queries")
    i = PointGrid(pts, item.expand(B, N)[pmask], B).knn(qs, 1, q_item, max_distance)[0]
    d, i = _distances_to(qs, pts, i)[:, 0], i[:, 0]
    hit = i >= 0
    idx = torch.full((B, M), -1, dtype=torch.int64, device=dev)
    idx[qmask] = torch.where(hit, i - (torch.cumsum(pl, 0) - pl)[q_item], i)   # flat -> index in its item
    dist = torch.full((B, M), float("inf"), dtype=q.dtype, device=dev)
    dist[qmask] = d
    return idx, dist


def _each_item(q: Tensor, p: Tensor, ql: Tensor, pl: Tensor, max_distance: Optional[float], backend: str):
    B, M = q.shape[0], q.shape[1]
    idx = torch.full((B, M), -1, dtype=torch.int64, device=q.device)
    dist = torch.full((B, M), float("inf"), dtype=q.dtype, device=q.device)
    for b in range(B):
        m, n = int(ql[b]), int(pl[b])
        nn = PointIndex(p[b, :n], backend=backend).query(q[b, :m], max_distance=max_distance)
        idx[b, :m], dist[b, :m] = nn.indices, nn.distances
    return idx, dist


def _dimension(points) -> int:
    """The dimension ``D`` of ``(B, N, D)`` or ``(N, D)`` points (3 where the shape says nothing,
    so that the shape check reports it)."""
    return int(points.shape[-1]) if isinstance(points, Tensor) and points.ndim in (2, 3) else 3


class PointIndex:
    """Nearest-neighbour index of one fixed point set ``(N, D)``, queried many times: the search
    of :func:`nearest_neighbors` (on CPU the KD-tree, on CUDA the grid, each built once on the
    first query; the blocked search for points of 1 or 2 dimensions on CUDA, or with
    ``backend="torch"``).

    Example::

        index = PointIndex(scan_vertices)
        nn = index.query(queries)          # as nearest_neighbors(queries, scan_vertices)
    """

    def __init__(self, points: Tensor, backend: str = "auto"):
        if backend not in ("auto", "kdtree", "grid", "torch"):
            raise ValueError(f"unknown backend {backend!r}")
        check_points(points, "points", batched=False, dim=_dimension(points))
        if backend == "grid" and points.shape[-1] < 3:
            raise ValueError(f"backend 'grid' needs points of at least 3 dimensions, got {points.shape[-1]}")
        check_finite(points, "points")
        self.points, self.backend = points, backend
        self._tree = self._grid = None

    def query(self, queries: Tensor, max_distance: Optional[float] = None) -> NearestNeighbors:
        """Nearest indexed point of each of ``queries`` ``(M, D)``: :class:`NearestNeighbors`
        of ``(M,)`` tensors, as :func:`nearest_neighbors` gives."""
        i, d = self.knn(queries, 1, max_distance)
        return NearestNeighbors(i[:, 0], d[:, 0], i[:, 0] >= 0)

    def knn(self, queries: Tensor, k: int, max_distance: Optional[float] = None):
        """The ``k`` nearest indexed points of each query ``(M, D)``, nearest first:
        ``(indices (M, k), distances (M, k))`` (-1 and ``inf`` where there is none: fewer than
        ``k`` points, or beyond ``max_distance``)."""
        check_points(queries, "queries", batched=False, dim=self.points.shape[-1])
        M, p = queries.shape[0], self.points
        if M == 0 or p.shape[0] == 0:
            i, d = torch.empty(M, 0, dtype=torch.int64, device=queries.device), queries.new_empty(M, 0)
        else:
            check_finite(queries, "queries")
            i, d = self._search(queries, min(k, p.shape[0]), max_distance)
        if i.shape[1] < k:                                       # fewer points than k: pad
            i = torch.cat([i, i.new_full((M, k - i.shape[1]), -1)], 1)
            d = torch.cat([d, d.new_full((M, k - d.shape[1]), float("inf"))], 1)
        if max_distance is not None:
            far = d > max_distance
            i, d = i.masked_fill(far, -1), d.masked_fill(far, float("inf"))
        return i, d

    def _search(self, queries: Tensor, k: int, max_distance: Optional[float]):
        M, p = queries.shape[0], self.points
        gridded = queries.is_cuda and p.shape[-1] >= 3
        few = self._tree is None and self._grid is None and M <= FEW_QUERIES
        if self.backend == "grid" or (self.backend == "auto" and gridded and not few):
            if self._grid is None:
                self._grid = PointGrid(p)
            i, _ = self._grid.knn(queries, k, max_distance=max_distance)
        elif self.backend == "torch" or (self.backend == "auto" and (queries.is_cuda or few)):
            work = torch.float64 if few and not queries.is_cuda else queries.dtype   # a few CPU queries: as the KD-tree
            i, _ = blocked_knn(queries.detach().to(work), p.detach().to(work), k)
        else:
            if self._tree is None:
                self._tree = _build_tree(p)
            return _tree_query(self._tree, queries, p, k, max_distance)
        return i, _distances_to(queries, p, i)


def tree_workers() -> int:
    """Threads of scipy's k-d tree searches: torch's (``torch.set_num_threads``), so that a
    process limited to its share of the cores (a batch worker, ``--jobs``) keeps to it."""
    return torch.get_num_threads()


def _build_tree(p: Tensor):
    from scipy.spatial import cKDTree

    return cKDTree(p.detach().cpu().double().numpy(), balanced_tree=False, compact_nodes=False)


def _tree_query(tree, q: Tensor, p: Tensor, k: int = 1, max_distance: Optional[float] = None):
    """The k-d tree's ``k`` nearest (-1 and inf beyond ``max_distance``: its search stops there)."""
    # scipy keeps only d^2 < bound^2: a bound just past max_distance keeps d == max_distance (even 0;
    # the square of the absolute slack must not underflow); the caller masks d > max_distance exactly
    ub = np.inf if max_distance is None else float(max_distance) * (1 + 1e-12) + 1e-150
    d, i = tree.query(q.detach().cpu().double().numpy(), k=k, workers=tree_workers(), distance_upper_bound=ub)
    d, i = np.asarray(d).reshape(len(q), k), np.asarray(i).reshape(len(q), k)
    i = torch.from_numpy(np.where(np.isfinite(d), i, -1).astype(np.int64)).to(q.device)
    if q.requires_grad or p.requires_grad:
        return i, _distances_to(q, p, i)
    return i, torch.from_numpy(d).to(device=q.device, dtype=q.dtype)


def _distances_to(q: Tensor, p: Tensor, i: Tensor) -> Tensor:
    """``|q - p[i]|`` ``(M, k)`` for neighbour indices ``i`` ``(M, k)`` (``inf`` where -1),
    recomputed in the inputs' dtype so that they are differentiable w.r.t. both."""
    return (q[:, None] - p[i.clamp_min(0)]).norm(dim=-1).masked_fill(i < 0, float("inf"))
