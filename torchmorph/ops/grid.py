"""Exact k nearest neighbours through a uniform 3-D grid, in torch (the CUDA search).

A k-d tree is a CPU structure; the blocked distance search that needs none costs ``M x N``
distances (40,000 reference vertices against a 600,000-vertex scan: 2.4e10, per scan) and the
site search of :class:`~torchmorph.ops.SurfaceIndex` would need its whole ``M x F`` distance
matrix at once. The grid needs only sorting and gathering:

* points are binned into cubic cells of side ``h`` (about :data:`GRID_OCCUPANCY` points per
  occupied cell) and sorted by cell key; a cell row along ``x`` is one contiguous key range, so
  a query's ``(2r + 1)^3`` block of cells is ``(2r + 1)^2`` ranges found by ``searchsorted``;
* each query's ``k`` nearest candidates in its block are exact when the ``k``-th lies no farther
  than the block's border (no point outside the block can be nearer);
* a query not certified so has ``k`` points within its ``k``-th candidate's distance ``d``: one
  more pass over just the cells that meet the ball of radius ``d`` (a chord of cells per row)
  settles it. A query with no candidate takes ``d`` from a grid of every 16th point (an upper
  bound: those are points too); ``max_distance`` caps ``d``. Queries whose balls would hold a
  large share of the points are answered by the blocked search.

Several point sets (a ragged batch) share one grid: the set's index is the key's most
significant part, and each set has its own origin and cell size. Ranking is in float64 whatever
the input dtype; ties are broken deterministically. Works on any device; on CPU it
is what the tests compare with the k-d tree.
"""
from __future__ import annotations

import math
from typing import Optional

import torch
from torch import Tensor

#: Target mean number of points per occupied cell (surfaces: a block of 3 x 3 x 3 cells then
#: holds about 9 x this many candidates, enough for the k = 16 of the site search).
GRID_OCCUPANCY = 8.0
#: Candidate slots (queries x candidates, float64 + int64 each) per gathered block, and cell
#: rows (queries x rows, about 15 numbers each) per chunk of queries.
GRID_BLOCK_ENTRIES = 2 ** 22
#: Block radii (cells) a query may take in turn; the widest tried before the blocked search.
GRID_RADII = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64)
GRID_MAX_RADIUS = GRID_RADII[-1]
#: A query with no point in its first block gets an upper bound on its distances from a grid
#: of every this-many-th point (itself searched the same way), for grids of at least this
#: many times ``COARSE_MIN_POINTS`` points.
COARSE_STEP = 16
COARSE_MIN_POINTS = 256
#: Memory budget (bytes) of one distance block of the blocked fallback.
FALLBACK_BLOCK_BYTES = 256 * 2 ** 20


class PointGrid:
    """Uniform grid over one or several point sets, for exact k-nearest-neighbour queries.

    Points of more than 3 dimensions (e.g. a position and its scaled normal) are binned by their
    first 3 coordinates and compared in all of them: a point outside a query's block is
    farther than the block's border in those 3 already, so the certificate still holds.

    Args:
        points: ``(N, D)``, ``D >= 3``: all sets' points, concatenated.
        sets: optional ``(N,)`` int64 set index of each point (default: one set), values in
            ``[0, num_sets)``.
        num_sets: the number of sets (some may be empty).
        occupancy: target mean points per occupied cell.
    """

    def __init__(self, points: Tensor, sets: Optional[Tensor] = None, num_sets: int = 1,
                 occupancy: float = GRID_OCCUPANCY):
        p = points.detach().double()
        dev = p.device
        sets = torch.zeros(p.shape[0], dtype=torch.int64, device=dev) if sets is None else sets.to(dev, torch.int64)
        self.points, self.sets, self.num_sets = p, sets, num_sets
        B = num_sets
        counts = torch.bincount(sets, minlength=B)
        idx3 = sets[:, None].expand(-1, 3)
        xyz = p[:, :3]
        lo = torch.full((B, 3), math.inf, dtype=p.dtype, device=dev).scatter_reduce(0, idx3, xyz, "amin")
        hi = torch.full((B, 3), -math.inf, dtype=p.dtype, device=dev).scatter_reduce(0, idx3, xyz, "amax")
        empty = counts == 0
        lo, hi = lo.masked_fill(empty[:, None], 0.0), hi.masked_fill(empty[:, None], 0.0)
        extent = (hi - lo).max(1).values
        # a surface's area is about diag^2 / 2: spacing diag / sqrt(2 N), cells of sqrt(occupancy) spacings
        diag = (hi - lo).norm(dim=1)
        h = diag * torch.sqrt(occupancy / (2 * counts.clamp_min(1).double()))
        # keys must fit int64: at most ``cap`` cells along each axis of each set
        cap = math.floor((2.0 ** 62 / max(B, 1)) ** (1 / 3))
        floor_h = torch.maximum(extent / (cap - 2), 1e-12 * (1 + lo.abs().max(1).values))
        self.lo, self.h = lo, torch.maximum(h, floor_h).where(extent > 0, torch.ones_like(h))
        for _ in range(3):                        # rescale the cells to the measured occupancy
            occ = self._occupancy(counts)
            ratio = (occupancy / occ.clamp_min(1e-9)).sqrt().where(counts > 0, torch.ones_like(occ))
            if bool(((ratio > 0.7) & (ratio < 1.4)).all()):
                break
            self.h = torch.maximum(self.h * ratio, floor_h).where(extent > 0, self.h)
        self._build()
        self._coarse_grid = None

    def _cells(self, x: Tensor, s: Tensor) -> Tensor:
        return torch.floor((x[:, :3] - self.lo[s]) / self.h[s, None])

    def _layout(self) -> None:
        cells = self._cells(self.points, self.sets)
        self.dims = (cells.max(0).values.clamp_min(0) + 1).long() if cells.numel() else \
            torch.ones(3, dtype=torch.int64, device=self.points.device)
        self._point_cells = cells.long()

    def _keys(self, s: Tensor, cx: Tensor, cy: Tensor, cz: Tensor) -> Tensor:
        Dx, Dy, Dz = (int(d) for d in self.dims)
        return ((s * Dz + cz) * Dy + cy) * Dx + cx

    def _occupancy(self, counts: Tensor) -> Tensor:
        """Mean points per occupied cell of each set at the current cell sizes."""
        self._layout()
        c = self._point_cells
        keys = torch.unique(self._keys(self.sets, c[:, 0], c[:, 1], c[:, 2]))
        Dx, Dy, Dz = (int(d) for d in self.dims)
        occupied = torch.bincount(keys // (Dx * Dy * Dz), minlength=self.num_sets)
        return counts.double() / occupied.clamp_min(1).double()

    def _build(self) -> None:
        self._layout()
        c = self._point_cells
        self.keys, self.order = torch.sort(self._keys(self.sets, c[:, 0], c[:, 1], c[:, 2]), stable=True)
        del self._point_cells

    def knn(self, queries: Tensor, k: int = 1, sets: Optional[Tensor] = None, max_distance: Optional[float] = None):
        """The ``k`` nearest points of each query among its set's points.

        Args:
            queries: ``(M, D)``. sets: optional ``(M,)`` set of each query (default 0).
            k: neighbours per query (-1 entries where a set has fewer points).
            max_distance: optional; neighbours farther than this are not searched for (-1).

        Returns:
            ``(indices (M, k) int64 into the concatenated points, distances (M, k) float64,
            nearest first; -1 and inf where none)``.
        """
        q = queries.detach().double()
        M, dev = q.shape[0], q.device
        s = torch.zeros(M, dtype=torch.int64, device=dev) if sets is None else sets.to(dev, torch.int64)
        idx = torch.full((M, k), -1, dtype=torch.int64, device=dev)
        dist = torch.full((M, k), math.inf, dtype=torch.float64, device=dev)
        if M == 0:
            return idx, dist
        far = math.inf if max_distance is None else float(max_distance)
        # first the smallest block radius r (cells) whose (2r+1)^2 surface cells hold about 2k
        # points. A query not certified there has k candidates within some distance d (so
        # its k nearest lie within d): it searches again only the cells that meet the ball of
        # radius d (or ``far``), in a block wide enough to hold it; one with no candidate yet
        # tries twice the radius. Past ``max_radius`` (blocks of a quarter of the points) the
        # blocked search is cheaper
        radius = torch.full((M,), max(1, math.ceil((math.sqrt(2 * k / GRID_OCCUPANCY) - 1) / 2)), device=dev)
        ball = torch.full((M,), far, dtype=torch.float64, device=dev)
        max_radius = max(1, min(GRID_MAX_RADIUS, int((math.sqrt(self.points.shape[0] / (4 * GRID_OCCUPANCY)) - 1) // 2)))
        ladder = torch.tensor([x for x in GRID_RADII if x <= max_radius] + [max_radius + 1], device=dev)
        todo = torch.arange(M, device=dev)
        while todo.numel():
            r = int(radius[todo].min())
            if r > max_radius:
                break
            at_r = radius[todo] == r
            now, rest = todo[at_r], todo[~at_r]
            done, dk = self._search(q[now], s[now], k, r, far, ball[now], idx, dist, now)
            h = self.h[s[now]]
            jump = torch.isfinite(dk)                        # k candidates: their ball settles it
            ball[now] = torch.minimum(ball[now], dk * (1 + 1e-9))
            lost = torch.isinf(ball[now])                     # none, and no max_distance: ask a sparser grid
            if bool(lost.any()) and self.points.shape[0] >= COARSE_STEP * COARSE_MIN_POINTS:
                d_rep = self._coarse().knn(q[now[lost]], k, s[now[lost]])[1][:, k - 1]   # a subset's k-th: an upper bound
                ball[now[lost]] = d_rep * (1 + 1e-9)
                jump[lost] = torch.isfinite(d_rep)
            # the others (within max_distance of nothing found yet) double the block, at most to the ball
            holds_ball = torch.ceil(ball[now] / h) + 1
            need = torch.where(jump, holds_ball, holds_ball.clamp_max(2 * r)).clamp(r + 1, max_radius + 1)
            radius[now] = ladder[torch.searchsorted(ladder, need.long())]     # few distinct radii: few passes
            todo = torch.cat([rest, now[~done]])
        for b in torch.unique(s[todo]).tolist():                  # still uncertified: the blocked search
            rq = todo[s[todo] == b]
            members = torch.nonzero(self.sets == b).reshape(-1)
            if members.numel() == 0:
                continue
            i, d = blocked_knn(q[rq], self.points[members], min(k, members.numel()))
            idx[rq, :i.shape[1]], dist[rq, :i.shape[1]] = members[i], d
        beyond = dist > far
        return idx.masked_fill(beyond, -1), dist.masked_fill(beyond, math.inf)

    def within(self, queries: Tensor, radius: Tensor, sets: Optional[Tensor] = None):
        """Every point of a query's set within ``radius`` ``(M,)`` of it (distance <= radius):
        ``(query ids (P,), point ids (P,))``, grouped by query in increasing order (a ball
        query, exact)."""
        q = queries.detach().double()
        M, dev = q.shape[0], q.device
        s = torch.zeros(M, dtype=torch.int64, device=dev) if sets is None else sets.to(dev, torch.int64)
        rad = radius.to(dev, torch.float64).reshape(-1)            # the cells searched are widened by a hair
        # the block must hold the ball: r cells beyond the query's own (ladder radii: few passes)
        need = (torch.ceil(rad / self.h[s]) + 1).clamp(1, 2 ** 40).long()
        ladder = torch.tensor(GRID_RADII, device=dev)
        r_of = torch.where(need <= GRID_MAX_RADIUS, ladder[torch.searchsorted(ladder, need.clamp_max(GRID_MAX_RADIUS))],
                           need)
        out_q, out_p = [], []
        for r in torch.unique(r_of).tolist():
            group = torch.nonzero(r_of == r).reshape(-1)
            if r > GRID_MAX_RADIUS:                         # balls over much of their set: direct distances
                for qid, pid in self._within_directly(q, s, rad, group):
                    out_q.append(qid)
                    out_p.append(pid)
                continue
            step = max(1, GRID_BLOCK_ENTRIES // (2 * r + 1) ** 2)
            for c0 in range(0, group.numel(), step):
                part = group[c0:c0 + step]
                start, count, _ = self._ranges(q[part], s[part], r, rad[part])
                pos, run = expand_ranges(start.reshape(-1), count.reshape(-1))
                pid, qid = self.order[pos], part[run // count.shape[1]]
                keep = (q[qid] - self.points[pid]).norm(dim=-1) <= rad[qid]
                out_q.append(qid[keep])
                out_p.append(pid[keep])
        if not out_q:
            e = torch.empty(0, dtype=torch.int64, device=dev)
            return e, e.clone()
        qid, pid = torch.cat(out_q), torch.cat(out_p)
        order = torch.argsort(qid, stable=True)
        return qid[order], pid[order]

    def _within_directly(self, q: Tensor, s: Tensor, rad: Tensor, group: Tensor):
        """:meth:`within` for the queries ``group`` by blocked direct distances to every point of
        their set: yields ``(query ids, point ids)`` per block."""
        for b in torch.unique(s[group]).tolist():
            rows = group[s[group] == b]
            members = torch.nonzero(self.sets == b).reshape(-1)
            step = max(1, FALLBACK_BLOCK_BYTES // (8 * max(1, members.numel())))
            for c0 in range(0, rows.numel(), step):
                part = rows[c0:c0 + step]
                d = torch.cdist(q[part], self.points[members], compute_mode="donot_use_mm_for_euclid_dist")
                i, j = torch.nonzero(d <= rad[part, None], as_tuple=True)
                yield part[i], members[j]

    def _coarse(self) -> "PointGrid":
        """A grid of every ``COARSE_STEP``-th point in key order (a spatially even subset), whose
        k nearest bound a query's k nearest distance from above; built once."""
        if self._coarse_grid is None:
            pick = self.order[::COARSE_STEP]
            self._coarse_grid = PointGrid(self.points[pick], self.sets[pick], self.num_sets)
        return self._coarse_grid

    def _search(self, q: Tensor, s: Tensor, k: int, r: int, far: float, ball: Tensor, idx: Tensor, dist: Tensor,
                rows_out: Tensor):
        """Candidates of queries ``q`` (sets ``s``) in the cells of their ``(2r+1)^3`` blocks that
        meet their balls (radii ``ball``, inf: the whole block); writes the certified ones'
        results to rows ``rows_out`` of ``idx``, ``dist``. A query is certified when its ``k``-th
        candidate lies no farther than every point not searched, or those all lie beyond
        ``far``. Returns ``(certified, the k-th candidate's distance)``. Memory: queries are
        taken a chunk at a time (at most GRID_BLOCK_ENTRIES cell rows, then slots)."""
        dev = q.device
        done = torch.zeros(q.shape[0], dtype=torch.bool, device=dev)
        dk = torch.full((q.shape[0],), math.inf, dtype=torch.float64, device=dev)
        step = max(1, GRID_BLOCK_ENTRIES // (2 * r + 1) ** 2)
        for c0 in range(0, q.shape[0], step):
            part = torch.arange(c0, min(c0 + step, q.shape[0]), device=dev)
            start, count, margin = self._ranges(q[part], s[part], r, ball[part])
            total = count.sum(1)
            # queries in order of candidate count, gathered in blocks of at most GRID_BLOCK_ENTRIES slots
            order = torch.argsort(total, stable=True)
            tot_sorted = total[order]
            a, m_ok = 0, int(torch.searchsorted(tot_sorted, GRID_BLOCK_ENTRIES, right=True))
            while a < m_ok:
                widest = tot_sorted[a:m_ok].clamp_min(k)
                fits = torch.arange(1, m_ok - a + 1, device=dev) * widest <= GRID_BLOCK_ENTRIES
                b = a + max(1, int(fits.sum()))
                rows = order[a:b]
                i, d = self._gather(q[part[rows]], start[rows], count[rows], int(widest[b - a - 1]), k)
                ok = (d[:, k - 1] <= margin[rows]) | (margin[rows] >= far)
                idx[rows_out[part[rows[ok]]]], dist[rows_out[part[rows[ok]]]] = i[ok], d[ok]
                done[part[rows[ok]]] = True
                dk[part[rows]] = d[:, k - 1]
                a = b
        return done, dk

    def _ranges(self, q: Tensor, s: Tensor, r: int, ball: Optional[Tensor] = None):
        """Per query and block row ``(dy, dz)``: the first sorted position and the count of the
        points in the row's cells ``x - r .. x + r`` that meet the query's ball (radius
        ``ball``, default inf); and the distance beyond which every point not counted lies:
        the block's border (``inf`` on a side where the block reaches past the grid), or the
        ball's radius if smaller."""
        D, m = self.dims, q.shape[0]
        ball = torch.full((m,), math.inf, dtype=torch.float64, device=q.device) if ball is None else ball
        c = self._cells(q, s).clamp(-r - 1, None)
        c = torch.minimum(c, (D + r).double()).long()                  # far queries: a block outside the grid
        off = torch.arange(-r, r + 1, device=q.device)
        cy = (c[:, 1, None, None] + off[:, None]).expand(-1, -1, 2 * r + 1).reshape(m, -1)
        cz = (c[:, 2, None, None] + off[None, :]).expand(-1, 2 * r + 1, -1).reshape(m, -1)
        # the ball's chord along each row: the x cells within sqrt(ball^2 - gap^2) of the query,
        # where gap is the distance in (y, z) from the query to the row
        lo, h, qx = self.lo[s], self.h[s][:, None], q[:, :3]
        gap_y = torch.clamp(torch.maximum(lo[:, 1:2] + cy * h - qx[:, 1:2], qx[:, 1:2] - (lo[:, 1:2] + (cy + 1) * h)), min=0)
        gap_z = torch.clamp(torch.maximum(lo[:, 2:3] + cz * h - qx[:, 2:3], qx[:, 2:3] - (lo[:, 2:3] + (cz + 1) * h)), min=0)
        rho2 = (ball * (1 + 1e-9))[:, None].square()
        half = torch.sqrt(torch.clamp(rho2 - gap_y.square() - gap_z.square(), min=0))
        x0 = torch.maximum(torch.floor((qx[:, :1] - half - lo[:, :1]) / h), (c[:, :1] - r).double())
        x1 = torch.minimum(torch.floor((qx[:, :1] + half - lo[:, :1]) / h), (c[:, :1] + r).double())
        inside = (cy >= 0) & (cy < D[1]) & (cz >= 0) & (cz < D[2]) & (x0 <= x1) & (x1 >= 0) & (x0 < int(D[0])) & \
            (gap_y.square() + gap_z.square() <= rho2)
        x0 = x0.clamp(0, int(D[0]) - 1).long()
        x1 = x1.clamp(0, int(D[0]) - 1).long()
        base_s = s[:, None].expand_as(cy)
        first = torch.searchsorted(self.keys, self._keys(base_s, x0, cy, cz))
        last = torch.searchsorted(self.keys, self._keys(base_s, x1, cy, cz), right=True)
        count = torch.where(inside, last - first, torch.zeros_like(first))
        # distance to the block's border; a side at or past the grid's edge has no points beyond
        lo_side = q[:, :3] - (self.lo[s] + (c - r).double() * self.h[s, None])
        hi_side = (self.lo[s] + (c + r + 1).double() * self.h[s, None]) - q[:, :3]
        lo_side = lo_side.masked_fill(c - r <= 0, math.inf)
        hi_side = hi_side.masked_fill(c + r >= D - 1, math.inf)
        # points binned by rounding right at a cell border: keep a hair of slack (the chords
        # were widened by as much already)
        margin = torch.minimum(torch.minimum(lo_side, hi_side).min(1).values - 1e-9 * self.h[s], ball)
        return first, count, margin

    def _gather(self, q: Tensor, start: Tensor, count: Tensor, width: int, k: int):
        """The ``k`` nearest of each query's candidates (padded to ``width`` slots)."""
        m, dev = q.shape[0], q.device
        sorted_pos, run = expand_ranges(start.reshape(-1), count.reshape(-1))
        pid = self.order[sorted_pos]
        row = run // count.shape[1]
        per_row = count.sum(1)
        col = torch.arange(run.numel(), device=dev) - (torch.cumsum(per_row, 0) - per_row)[row]
        D = torch.full((m, width), math.inf, dtype=torch.float64, device=dev)
        I = torch.full((m, width), -1, dtype=torch.int64, device=dev)
        D[row, col] = (q[row] - self.points[pid]).norm(dim=-1)
        I[row, col] = pid
        if k == 1:
            j = D.argmin(1, keepdim=True)                                  # the first of ties
        else:
            j = torch.sort(D, dim=1, stable=True).indices[:, :k]
        return I.gather(1, j), D.gather(1, j)


def expand_ranges(start: Tensor, count: Tensor) -> tuple[Tensor, Tensor]:
    """The positions ``start[j], ..., start[j] + count[j] - 1`` of every range ``j``, in order:
    ``(positions (sum(count),), their range j)``."""
    run = torch.repeat_interleave(torch.arange(count.numel(), device=count.device), count)
    offset = torch.arange(run.numel(), device=count.device) - (torch.cumsum(count, 0) - count)[run]
    return start[run] + offset, run


def blocked_knn(q: Tensor, p: Tensor, k: int = 1, block_bytes: int = FALLBACK_BLOCK_BYTES):
    """Exact ``k`` nearest of ``q`` ``(M, D)`` among ``p`` ``(N, D)`` by blocked direct
    distances (centred; no ``|a|^2 - 2ab + |b|^2``): ``(indices (M, k), distances (M, k))``."""
    c = p.mean(0)
    qc, pc = q - c, p - c
    rows = max(1, block_bytes // (8 * max(1, pc.shape[0])))
    idx = torch.empty(q.shape[0], k, dtype=torch.int64, device=q.device)
    dist = torch.empty(q.shape[0], k, dtype=q.dtype, device=q.device)
    for a in range(0, q.shape[0], rows):
        d = torch.cdist(qc[a:a + rows], pc, compute_mode="donot_use_mm_for_euclid_dist")
        # ties: the first index (argmin, and a stable sort), as the grid
        dd, j = d.min(1, keepdim=True) if k == 1 else torch.sort(d, dim=1, stable=True)
        dd, j = dd[:, :k], j[:, :k]
        idx[a:a + rows], dist[a:a + rows] = j, dd
    return idx, dist
