"""Exact closest point on a triangle mesh (point-to-triangle, not point-to-vertex).

Three exact searches (:class:`SurfaceIndex`'s ``backend``):

* ``"rings"`` (the CPU default for few queries near a big mesh): the triangles around the
  mesh vertices near each query. Any point of a triangle lies within ``e / sqrt(3)`` of one of
  its corners (``e``: its longest edge; the bound is the equilateral triangle's centre), so a
  triangle whose closest point is at ``d`` has a corner within ``d + e / sqrt(3)`` of the
  query. Triangles with edges up to ``LONG_EDGE_FACTOR`` times the median are found through
  their corners (a k-d tree over the vertices; a query is certified when its ``k``-th nearest
  vertex lies beyond that radius, else ``k`` grows); the few longer ones (spikes, hole
  bridges) get their own libigl AABB tree; queries far from the mesh, when they are many, one
  over the whole mesh (:data:`RINGS_FAR_LIMITS`; with libigl).
* ``"aabb"``: libigl's AABB tree over all triangles.
* ``"sites"`` (the CUDA default; any device), below.

In the sites search, every triangle is represented by search sites (its centroid; triangles
much larger than the median also by the centroids of an ``n x n`` split) such that each of its
points lies within ``R`` of one of its sites. Candidates are the triangles owning the ``k`` nearest sites; a query
is certified exact when its best distance ``d`` satisfies ``d <= d_k - R`` (``d_k``: distance
to the ``k``-th nearest site), since no other triangle can then come closer. Uncertified
queries try larger ``k`` (:data:`CANDIDATE_STAGES`), then are resolved exactly against every
triangle with a site within ``d + R``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
from torch import Tensor

from .._checks import as_batch, check_finite, check_points
from ..errors import MeshError
from .grid import PointGrid
from .knn import FEW_QUERIES, nearest_neighbors, tree_workers

#: Number of nearest-site candidate triangles tried first.
DEFAULT_CANDIDATES = 16
#: Candidate counts tried in turn before the exact ball-query fallback.
CANDIDATE_STAGES = (16, 64, 256)
#: ``"rings"`` search: triangles whose longest edge exceeds this multiple of the median go to a
#: separate (small) AABB tree; the others are found through their corners.
LONG_EDGE_FACTOR = 1.5
#: Any point of a triangle lies within this multiple of its longest edge of one of its corners
#: (1 / sqrt(3) = 0.57735, reached at an equilateral triangle's centre; rounded up).
COVER_RATIO = 0.5774
#: Nearest-vertex counts tried in turn by the ``"rings"`` search before its ball-query fallback.
RING_STAGES = (32, 128)
#: ``"auto"`` on CPU takes the rings search for a first query of at most ``F /`` this many
#: points, else the AABB tree: rings builds 5x faster, AABB answers each query about 5x faster.
#: Measured on a 1.15M-face scan, index, query and freeing it together (freeing libigl's tree
#: takes 0.25 s): 39,665 queries near it (29 faces per query) rings 1.5 s against AABB 2.1 s;
#: 54,208 (21) 1.95 against 2.2; 80k (14) 3.0 against 2.75. A 200k-face scan with 54k queries
#: (the SFM benchmark): AABB 2.7x faster.
RINGS_FACES_PER_QUERY = 16
#: ... and only for queries whose median distance to the nearest vertex is at most this many
#: long-edge limits (``LONG_EDGE_FACTOR`` median edges): its work per query grows with the
#: distance. On that scan: a refined correspondence's final match (0.36) rings 1.2 s against
#: AABB 1.65 s; the paper's surface target, the reference against the warped scan (2.6), rings
#: 2.25 s against AABB 1.8 s. The estimate (:meth:`SurfaceIndex._choose`) costs 0.08 s there.
RINGS_MAX_DISTANCE = 1.0
#: ``"rings"`` search: a query whose nearest vertex lies beyond this many long-edge limits is far
#: from the mesh, where the search's work per query grows with the distance ...
RINGS_FAR_LIMITS = 1.0
#: ... and such queries go to an AABB tree over the whole mesh (built once, then kept) when there
#: are at least ``F /`` this many of them (and libigl is installed; without it the rings search
#: answers them itself): the tree's build then pays for itself. Measured with
#: 40k queries off a 1.15M-face scan (limit 0.75 mm) along its normals, index and query: by 0.5 /
#: 0.75 mm (not routed) 1.6 / 1.9 s, AABB 2.1 / 2.1 s; by 1 / 5 / 20 mm, routed, 2.9 / 3.4 / 4.1 s,
#: searched by rings 3.6 / 9.2 / 24 s, AABB 2.2 / 2.5 / 2.3 s. The routed queries skip the rest
#: of the rings search's structure.
RINGS_FAR_FACES_PER_QUERY = 64
#: Query-vertex-face triples tested at once by the ``"rings"`` search (bounds its memory).
RING_CHUNK = 1 << 20
#: Triangles with a centroid-to-corner radius above this multiple of the median are split into
#: extra search sites; the certified bound then uses this multiple of the median radius.
SITE_RADIUS_FACTOR = 1.2


@dataclass
class SurfacePoints:
    """Result of :func:`closest_point_on_mesh` (``(B, M)`` leading axes, or ``(M,)`` unbatched).

    Attributes:
        points: ``(..., 3)`` closest surface points.
        distances: ``(...)`` Euclidean distances from the queries.
        face_index: ``(...)`` int64 triangle containing each point.
        barycentric: ``(..., 3)`` barycentric coordinates in that triangle (sum to 1, >= 0).
        on_boundary: ``(...)`` bool, the point lies on a boundary edge or boundary vertex of the
            mesh (the query lies beyond the mesh's border).
    """

    points: Tensor
    distances: Tensor
    face_index: Tensor
    barycentric: Tensor
    on_boundary: Tensor


def closest_point_on_triangles(p: Tensor, a: Tensor, b: Tensor, c: Tensor):
    """Closest point of each triangle ``(a, b, c)`` to ``p`` (Ericson, RTCD 5.1.5), elementwise.

    Args:
        p, a, b, c: ``(..., 3)`` broadcastable.

    Returns:
        ``(point (..., 3), barycentric (..., 3))``.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    one, zero = torch.ones_like(d1), torch.zeros_like(d1)
    tiny = torch.finfo(d1.dtype).tiny

    def safe_div(n, d):
        return n / torch.where(d.abs() > tiny, d, torch.full_like(d, tiny))

    # interior
    denom = va + vb + vc
    v_in, w_in = safe_div(vb, denom), safe_div(vc, denom)
    bary = torch.stack([1 - v_in - w_in, v_in, w_in], -1)
    # edge regions (assigned in reverse priority so that vertex regions win)
    t_bc = safe_div(d4 - d3, (d4 - d3) + (d5 - d6))
    m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    bary = torch.where(m[..., None], torch.stack([zero, 1 - t_bc, t_bc], -1), bary)
    t_ac = safe_div(d2, d2 - d6)
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    bary = torch.where(m[..., None], torch.stack([1 - t_ac, zero, t_ac], -1), bary)
    t_ab = safe_div(d1, d1 - d3)
    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    bary = torch.where(m[..., None], torch.stack([1 - t_ab, t_ab, zero], -1), bary)
    # vertex regions
    m = (d6 >= 0) & (d5 <= d6)
    bary = torch.where(m[..., None], torch.stack([zero, zero, one], -1), bary)
    m = (d3 >= 0) & (d4 <= d3)
    bary = torch.where(m[..., None], torch.stack([zero, one, zero], -1), bary)
    m = (d1 <= 0) & (d2 <= 0)
    bary = torch.where(m[..., None], torch.stack([one, zero, zero], -1), bary)
    bary = bary.clamp(0, 1)
    bary = bary / bary.sum(-1, keepdim=True)
    point = bary[..., 0:1] * a + bary[..., 1:2] * b + bary[..., 2:3] * c
    return point, bary


def barycentric_interpolate(values: Tensor, faces: Tensor, face_index: Tensor, barycentric: Tensor) -> Tensor:
    """Per-vertex ``values`` ``(V, C)`` at points given by triangle ``face_index`` ``(M,)`` and
    ``barycentric`` ``(M, 3)`` coordinates: ``(M, C)`` in the dtype of ``values`` (e.g. the
    point on a mesh's original vertices of a hit found on a warped copy)."""
    return (barycentric[:, :, None].to(values.dtype) * values[faces[face_index]]).sum(1)


def boundary_edges(faces: Tensor, num_vertices: int) -> tuple[Tensor, Tensor]:
    """Boundary structure of a triangle mesh.

    Returns:
        ``(edge_is_boundary (F, 3), vertex_is_boundary (N,))``: edge ``k`` of face ``f`` joins
        corners ``k`` and ``(k + 1) % 3`` and is a boundary edge when no other face has it.
    """
    F = faces.shape[0]
    e = torch.stack([faces, faces.roll(-1, dims=1)], -1).reshape(-1, 2)   # (3F, 2)
    key = e.min(1).values * num_vertices + e.max(1).values
    if key.is_cuda:
        _, inv, counts = torch.unique(key, return_inverse=True, return_counts=True)
        edge_b = (counts[inv] == 1).reshape(F, 3)
    else:       # numpy's stable sort: 0.15 s and 140 MB on a 1.15M-face scan (torch.unique: 0.23 s, 230 MB)
        k = key.numpy()
        order = np.argsort(k, kind="stable")
        sk = k[order]
        same = sk[1:] == sk[:-1]
        del sk
        shared = np.zeros(k.shape[0], dtype=bool)
        shared[1:] |= same
        shared[:-1] |= same
        lone = np.empty(k.shape[0], dtype=bool)
        lone[order] = ~shared
        edge_b = torch.from_numpy(lone).reshape(F, 3)
    vb = torch.zeros(num_vertices, dtype=torch.bool, device=faces.device)
    be = e[edge_b.reshape(-1)]
    vb[be.reshape(-1)] = True
    return edge_b, vb


def boundary_vertex_flags(faces: Tensor, num_vertices: int, vertex_ids: Tensor) -> Tensor:
    """Whether each of ``vertex_ids`` lies on a boundary edge: ``boundary_edges(faces, N)[1]
    [vertex_ids]``, from the faces around those vertices alone (every face holding an edge of a
    vertex holds the vertex). On a 580k-vertex scan the whole boundary costs 0.2 s; the flags
    of the 54k vertices a correspondence hits, a fraction of that."""
    mark = torch.zeros(num_vertices, dtype=torch.bool, device=faces.device)
    mark[vertex_ids] = True
    return boundary_edges(faces[mark[faces].any(1)], num_vertices)[1][vertex_ids]


def _igl():
    """The ``igl`` module (libigl's Python bindings), or None where it is not installed."""
    global _IGL
    if _IGL is False:
        try:
            import igl as _mod
            _IGL = _mod
        except ImportError:                     # pragma: no cover - a declared dependency
            _IGL = None
    return _IGL


_IGL = False


class SurfaceIndex:
    """A reusable closest-point index over one triangle mesh (build once, query many times).

    Args:
        vertices: ``(V, 3)``. faces: ``(F, 3)`` int64 (at least one).
        candidates: nearest-centroid triangles tried before the exact fallback (``"sites"``).
        backend: ``"rings"`` (nearby vertices' triangles, plus an AABB tree of the few long
            ones: exact, CPU; for queries near the surface: its work per query grows with the
            query's distance from the mesh, in edge lengths, so many far queries are handed to
            an AABB tree of the whole mesh, see :data:`RINGS_FAR_LIMITS`), ``"aabb"``
            (libigl's AABB tree over all triangles: exact, CPU), ``"sites"`` (the torch search
            below, on any device) or ``"auto"`` (sites on CUDA; on CPU, rings for a first query
            of few points near a big mesh, else AABB: see :data:`RINGS_FACES_PER_QUERY`,
            :data:`RINGS_MAX_DISTANCE`). On the CPU backends ``exact`` and ``max_distance`` of
            :meth:`query` change nothing but the work done. Measured on 39,665 queries near a
            1.15M-triangle scan (a refined correspondence's final match): rings build 0.27 s +
            query 0.9 s, AABB build 1.5 s + query 0.15 s (+ 0.25 s to free its tree).
        boundary: optional precomputed ``boundary_edges(faces, V)`` of this topology.
        site_search: how the sites search finds each query's nearest sites: ``"kdtree"``
            (scipy, CPU), ``"grid"`` (:class:`~torchmorph.ops.grid.PointGrid`, any device, never
            an ``M x F`` distance matrix) or ``"auto"`` (the grid on CUDA, else the k-d tree).
    """

    def __init__(self, vertices: Tensor, faces: Tensor, candidates: int = DEFAULT_CANDIDATES, backend: str = "auto",
                 boundary: Optional[tuple[Tensor, Tensor]] = None, site_search: str = "auto"):
        check_points(vertices, "vertices", batched=False)
        faces = faces.to(device=vertices.device, dtype=torch.int64)
        if faces.ndim != 2 or faces.shape[0] == 0:
            raise MeshError("closest_point_on_mesh needs a mesh with at least one face")
        self.vertices, self.faces = vertices, faces
        V = vertices.detach()
        self.center = V.mean(0)
        self.scale = (V - self.center).norm(dim=-1).max().clamp_min(1e-30)
        self.tri = ((V - self.center) / self.scale)[faces]         # (F, 3, 3) unit-size coordinates
        self.k = min(candidates, faces.shape[0])
        if site_search not in ("auto", "kdtree", "grid"):
            raise ValueError(f"unknown site_search {site_search!r}; expected 'auto', 'kdtree' or 'grid'")
        self.site_search = site_search
        self._tree = self._aabb = self._rings = self._site_grid = None
        self.sites = None                       # search sites, built on first use (sites backend only)
        if backend not in ("auto", "rings", "aabb", "sites"):
            raise ValueError(f"unknown backend {backend!r}; expected 'auto', 'rings', 'aabb' or 'sites'")
        if backend in ("aabb", "rings") and vertices.is_cuda:
            raise ValueError(f"backend {backend!r} needs CPU tensors")
        if backend == "aabb" and _igl() is None:
            raise ValueError("backend 'aabb' needs libigl")
        # "auto" on CPU: decided by the first query's size (see RINGS_FACES_PER_QUERY)
        self.backend = "sites" if backend == "auto" and vertices.is_cuda else backend
        # the topology's boundary: pass ``boundary_edges(faces, V)`` when one topology is indexed
        # with many vertex positions (a model being fitted), so it is not recomputed each time
        self.edge_boundary, self.vertex_boundary = boundary if boundary is not None else \
            boundary_edges(faces, vertices.shape[0])

    def _build_sites(self) -> None:
        """Search sites: each triangle's centroid, and for triangles much larger than the
        typical one, the centroids of an ``n x n`` split, so that every point of every triangle
        lies within ``self.R`` of one of its sites (a long sliver cannot spoil the bound)."""
        cent = self.tri.mean(1)
        rad = (self.tri - cent[:, None]).norm(dim=-1).max(-1).values       # (F,)
        self.R = float(SITE_RADIUS_FACTOR * rad.median()) if rad.numel() else 0.0
        big = torch.nonzero(rad > self.R).reshape(-1)
        sites, owner = [cent], [torch.arange(self.tri.shape[0], device=cent.device)]
        if big.numel() and self.R > 0:
            n_split = torch.ceil(rad[big] / self.R).long()
            for n in torch.unique(n_split).tolist():
                tri = self.tri[big[n_split == n]]                          # (b, 3, 3)
                bc = _sub_centroids(n, tri.dtype, tri.device)              # (n*n, 3)
                sites.append(torch.einsum("sk,bkd->bsd", bc, tri).reshape(-1, 3))
                owner.append(big[n_split == n].repeat_interleave(bc.shape[0]))
        else:
            self.R = float(rad.max()) if rad.numel() else 0.0
        self.sites, self.site_owner = torch.cat(sites), torch.cat(owner)

    def _knn(self, qn: Tensor, k: int, within: Optional[float] = None):
        """The ``k`` nearest sites (those within ``within``: fewer may be found): (owning
        triangle ids (m, k), -1 where none; site distances (m, k), inf where none)."""
        grid = self._grid_of_sites(qn)
        if grid is not None:
            idx, dist = grid.knn(qn, k, max_distance=within)
            dist = dist.to(qn.dtype)
        else:
            ub = np.inf if within is None else within
            dist, idx = self._cpu_tree().query(qn.cpu().double().numpy(), k=k, workers=tree_workers(),
                                               distance_upper_bound=ub)
            dist, idx = np.asarray(dist).reshape(len(qn), k), np.asarray(idx).reshape(len(qn), k)
            idx = torch.from_numpy(np.where(np.isfinite(dist), idx, -1).astype(np.int64)).to(qn.device)
            dist = torch.from_numpy(dist).to(device=qn.device, dtype=qn.dtype)
        return torch.where(idx >= 0, self.site_owner[idx.clamp_min(0)], -1), dist

    def _grid_of_sites(self, qn: Tensor) -> Optional[PointGrid]:
        """The sites' grid (built once) where the site search takes it (see ``site_search``),
        else None (the k-d tree)."""
        if not (self.site_search == "grid" or (self.site_search == "auto" and qn.is_cuda)):
            return None
        if self._site_grid is None:
            self._site_grid = PointGrid(self.sites)
        return self._site_grid

    def _cpu_tree(self):
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.sites.cpu().double().numpy(), balanced_tree=False, compact_nodes=False)
        return self._tree

    def _best_of_nearest(self, qn: Tensor, k: int, far: Optional[float] = None):
        """Best of the ``k`` nearest-centroid triangles: (face, bary, d, certified lower bound).
        With ``far``, only sites within ``far + R`` are looked for: where fewer than ``k`` are
        found, every triangle within ``far`` is among them (the bound is then just past ``far``;
        with none at all, face 0 stands in, also beyond ``far``)."""
        # a relative slack well above float32 rounding, so that the bound ends up past ``far``
        within = None if far is None else (far + self.R) * (1 + 1e-5) + 1e-12
        idx, dcent = self._knn(qn, k, within)
        t = self.tri[idx.clamp_min(0)]                               # (m, k, 3, 3)
        pt, bary = closest_point_on_triangles(qn[:, None], t[..., 0, :], t[..., 1, :], t[..., 2, :])
        d = (pt - qn[:, None]).norm(dim=-1).masked_fill(idx < 0, float("inf"))   # (m, k)
        best = d.argmin(-1)
        ar = torch.arange(qn.shape[0], device=qn.device)
        # no triangle without a site among the k nearest can be closer than (k-th site distance - R)
        bound = dcent[:, -1] - self.R if k < self.sites.shape[0] else torch.full_like(d[:, 0], float("inf"))
        if within is not None:
            bound = torch.where(torch.isinf(dcent[:, -1]), torch.full_like(bound, within - self.R), bound)
        return idx[ar, best].clamp_min(0), bary[ar, best], d[ar, best], bound

    def query(self, queries: Tensor, max_distance: Optional[float] = None, exact: bool = True) -> SurfacePoints:
        """Closest surface points of ``queries`` ``(M, 3)`` (see :class:`SurfacePoints`).

        Args:
            queries: ``(M, 3)``.
            max_distance: optional; a query certified to lie farther than this from the
                surface gets a nearby (not necessarily the closest) surface point, whose distance
                is then also beyond ``max_distance``. Saves time when far matches are discarded.
            exact: False takes the best of the first candidate stage without certifying it
                (approximate, much faster off the surface; for iterative pairing).
        """
        check_points(queries, "queries", batched=False)
        check_finite(queries, "queries")
        q = queries
        if q.shape[0] == 0:
            e = q.new_zeros(0)
            return SurfacePoints(q, e, e.long(), q, e.bool())
        qn = (q.detach() - self.center) / self.scale
        if self.backend == "auto":
            self.backend = self._choose(qn)
        if self.backend == "aabb":
            face, bary = self._query_aabb(qn)
            return self._result(q, face, bary)
        if self.backend == "rings":
            face, bary = self._query_rings(qn, None if max_distance is None else max_distance / float(self.scale))
            return self._result(q, face, bary)
        if self.sites is None:
            self._build_sites()
        far = None if max_distance is None else max_distance / float(self.scale)
        face = torch.empty(q.shape[0], dtype=torch.int64, device=q.device)
        bary = torch.empty(q.shape[0], 3, dtype=qn.dtype, device=q.device)
        todo = torch.arange(q.shape[0], device=q.device)
        for k in sorted({min(k, self.sites.shape[0]) for k in (self.k, *CANDIDATE_STAGES[1:])}):
            f, b, d, bound = self._best_of_nearest(qn[todo], k, far)
            face[todo], bary[todo] = f, b
            done = d <= bound
            if far is not None:
                done |= (d > far) & (bound > far)
            todo = todo[~done]
            if todo.numel() == 0 or not exact:
                break
        if todo.numel() and exact:
            # beyond ``far`` any surface point will do: no ball wider than far + R is needed
            radius = d[~done] if far is None else d[~done].clamp_max(far)
            f, b = self._resolve_exact(qn[todo], radius + self.R)
            face[todo], bary[todo] = f, b.to(bary.dtype)
        return self._result(q, face, bary)

    def _result(self, q: Tensor, face: Tensor, bary: Tensor) -> SurfacePoints:
        # the point from (face, bary) in original units: differentiable in vertices and queries
        point = barycentric_interpolate(self.vertices, self.faces, face, bary)
        on_b = _on_boundary(bary, self.faces[face], self.edge_boundary[face], self.vertex_boundary)
        return SurfacePoints(point, (point - q).norm(dim=-1), face, bary.to(q.dtype), on_b)

    def build(self) -> "SurfaceIndex":
        """Build the search structure now (otherwise it is built on the first query; ``"auto"``
        on CPU then takes the rings search). libigl holds the GIL while it builds, so a
        background thread gains nothing (measured)."""
        if self.backend == "auto":
            self.backend = "rings"
        if self.backend == "rings" and self._rings is None:
            self._rings = _RingSearch(self)
        elif self.backend == "aabb" and self._aabb is None:
            igl = _igl()
            V = np.ascontiguousarray(((self.vertices.detach() - self.center) / self.scale).cpu().double().numpy())
            F = np.ascontiguousarray(self.faces.cpu().numpy().astype(np.int64))
            tree = igl.AABB()
            tree.init(V, F)
            self._V64, self._F64, self._aabb = V, F, tree
        elif self.backend == "sites" and self.sites is None:
            self._build_sites()
        return self

    def _query_aabb(self, qn: Tensor):
        """Exact closest triangles from libigl's AABB tree (float64, unit-size coordinates); the
        barycentrics are recomputed here so that edge and corner hits have exact zeros."""
        self.build()
        _, idx, _ = self._aabb.squared_distance(self._V64, self._F64, np.ascontiguousarray(qn.cpu().double().numpy()))
        face = torch.from_numpy(np.asarray(idx).reshape(-1).astype(np.int64)).to(qn.device)
        t = self.tri[face]
        _, bary = closest_point_on_triangles(qn.to(t.dtype), t[:, 0], t[:, 1], t[:, 2])
        return face, bary

    def _choose(self, qn: Tensor) -> str:
        """``"auto"``'s CPU search for a first query ``qn``: rings for at most ``F /
        RINGS_FACES_PER_QUERY`` points whose median distance to the mesh's vertices is at most
        ``RINGS_MAX_DISTANCE`` long-edge limits, else the AABB tree. The distance is estimated
        from 1,000 of the queries and every 4th vertex in a face (its k-d tree: 0.03 s on a
        580k-vertex scan), the limit from 100,000 of the faces."""
        from scipy.spatial import cKDTree

        if _igl() is None:
            return "rings"
        F = self.faces.shape[0]
        if F < RINGS_FACES_PER_QUERY * qn.shape[0]:
            return "aabb"
        limit = LONG_EDGE_FACTOR * float(_longest_edges(self.tri[:: max(1, F // 100_000)]).median())
        used = torch.zeros(self.vertices.shape[0], dtype=torch.bool, device=self.faces.device)
        used[self.faces.reshape(-1)] = True
        probe = ((self.vertices.detach()[used][::4] - self.center) / self.scale).cpu().double().numpy()
        pick = torch.linspace(0, qn.shape[0] - 1, min(qn.shape[0], 1000)).long()
        d = cKDTree(probe).query(qn[pick].cpu().double().numpy(), k=1)[0]
        return "rings" if float(np.median(d)) <= RINGS_MAX_DISTANCE * limit else "aabb"

    def _query_rings(self, qn: Tensor, far: Optional[float]):
        self.build()
        return self._rings.query(qn.to(self.tri.dtype), far)

    def _sites_within(self, qn: Tensor, radius: Tensor):
        """``(query ids, site ids)`` of every site within ``radius`` of each query (the grid's
        ball query where the site search takes the grid, else the k-d tree's)."""
        grid = self._grid_of_sites(qn)
        if grid is not None:
            return grid.within(qn, radius * (1 + 1e-9))
        lists = self._cpu_tree().query_ball_point(qn.cpu().double().numpy(),
                                                  r=radius.cpu().double().numpy() * (1 + 1e-9), workers=tree_workers())
        counts = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
        sites = torch.from_numpy(np.concatenate([np.asarray(x, dtype=np.int64) for x in lists])).to(qn.device)
        return torch.repeat_interleave(torch.arange(len(lists)), torch.from_numpy(counts)).to(qn.device), sites

    def _resolve_exact(self, qn: Tensor, radius: Tensor):
        """Exact search over all triangles whose centroid is within ``radius`` of each query."""
        owner, sites = self._sites_within(qn, radius)
        cand, m = self.site_owner[sites], qn.shape[0]
        t = self.tri[cand]
        pt, bary = closest_point_on_triangles(qn[owner], t[:, 0], t[:, 1], t[:, 2])
        d = (pt - qn[owner]).norm(dim=-1)
        best = torch.full((m,), float("inf"), dtype=d.dtype, device=d.device)
        best = best.scatter_reduce(0, owner, d, reduce="amin")
        hit = torch.nonzero(d == best[owner]).reshape(-1)          # ties: the first, deterministically
        sel = torch.full((m,), d.shape[0], dtype=torch.int64, device=d.device)
        sel = sel.scatter_reduce(0, owner[hit], hit, reduce="amin")
        return cand[sel], bary[sel]


def _no_boundary(num_faces: int, num_vertices: int, device) -> tuple:
    """All-False ``boundary_edges``-shaped flags: for the rings search's inner indices, whose
    boundary flags are never read (their owner's flags are)."""
    return (torch.zeros(num_faces, 3, dtype=torch.bool, device=device),
            torch.zeros(num_vertices, dtype=torch.bool, device=device))


def _longest_edges(tri: Tensor) -> Tensor:
    """Longest edge ``(F,)`` of each triangle ``(F, 3, 3)``."""
    return torch.stack([(tri[:, 0] - tri[:, 1]).norm(dim=-1), (tri[:, 1] - tri[:, 2]).norm(dim=-1),
                        (tri[:, 2] - tri[:, 0]).norm(dim=-1)], -1).amax(-1)


class _RingSearch:
    """The ``"rings"`` search of one :class:`SurfaceIndex`, in its unit-size coordinates (see the
    module's docstring): triangles with edges up to ``LONG_EDGE_FACTOR`` times the median, found
    through their corners near the query; the longer ones in a small AABB tree of their own, and
    many queries far from the mesh in a tree of the whole mesh (:data:`RINGS_FAR_LIMITS`).

    A query's search: the triangles around its nearest vertex give a distance ``d1``; a closer
    short triangle has a corner within ``d1 + COVER_RATIO * e`` (``e`` its longest edge), so the
    vertices within ``d1 + COVER_RATIO * limit`` are gathered (certified when the ``k``-th nearest
    lies beyond) and each of their triangles is tested once, from its corner nearest the query,
    and only where that bound does not rule it out."""

    def __init__(self, index: SurfaceIndex):
        from scipy.spatial import cKDTree

        tri, faces = index.tri, index.faces
        self.tri, self.faces = tri, faces
        edge = _longest_edges(tri)
        self.limit = LONG_EDGE_FACTOR * float(edge.median())
        self.short = edge <= self.limit
        self.radius = COVER_RATIO * self.limit  # a short triangle's points are this close to a corner
        self.cover = COVER_RATIO * edge         # (F,): the same for each triangle
        # bounds are compared with this much slack: distances in the mesh's dtype are that exact
        self.slack = 16 * float(torch.finfo(tri.dtype).eps)
        self.unit = (index.vertices.detach() - index.center) / index.scale
        self.sid = torch.nonzero(self.short).reshape(-1)
        self.vid = faces[self.sid].reshape(-1)
        self.count = torch.bincount(self.vid, minlength=self.unit.shape[0])
        self.corners = torch.nonzero(self.count > 0).reshape(-1)
        self.tree = cKDTree(self.unit[self.corners].cpu().double().numpy(), balanced_tree=False,
                            compact_nodes=False) if self.sid.numel() else None
        self.long = self.whole = None
        self.long_done = self.short_done = False

    def _complete_long(self) -> None:
        """The long triangles' own small tree, on their own vertices (built at the first query
        that needs it)."""
        faces = self.faces
        self.long_done = True
        self.long_ids = torch.nonzero(~self.short).reshape(-1)
        if self.long_ids.numel():
            used, lf = torch.unique(faces[self.long_ids], return_inverse=True)
            self.long = SurfaceIndex(self.unit[used], lf, backend="aabb" if _igl() is not None else "sites",
                                     boundary=_no_boundary(lf.shape[0], used.shape[0], faces.device))

    def _complete_short(self) -> None:
        """Vertex -> its short triangles (CSR) and its corner there, and each vertex's cover
        (built at the first query that needs them)."""
        faces, n = self.faces, self.unit.shape[0]
        self.short_done = True
        sid, vid = self.sid, self.vid
        order = torch.from_numpy(np.argsort(vid.cpu().numpy(), kind="stable")).to(faces.device)
        self.ring_faces = sid.repeat_interleave(3)[order]
        self.ring_corner = torch.arange(3, device=faces.device).repeat(sid.shape[0])[order]
        start = torch.cumsum(self.count, 0) - self.count
        self.start, self.count = start[self.corners], self.count[self.corners]     # by tree point
        # the largest cover among each vertex's short triangles: a vertex farther than d1 + that
        # from the query has no triangle that could come closer than d1
        cover = torch.zeros(n, dtype=self.cover.dtype, device=faces.device)
        cover = cover.scatter_reduce(0, vid, self.cover[sid].repeat_interleave(3), reduce="amax")
        self.vertex_cover = cover[self.corners].double()

    def query(self, qn: Tensor, far: Optional[float]):
        """Closest triangles of ``qn`` ``(M, 3)`` (unit coordinates): ``(face (M,), bary (M, 3))``.
        ``far``: optional; a query all of whose short triangles lie beyond it is given one of
        its nearest vertex's triangles (the long ones are always searched exactly)."""
        M, dt = qn.shape[0], self.tri.dtype
        face = torch.zeros(M, dtype=torch.int64, device=qn.device)
        bary = torch.zeros(M, 3, dtype=dt, device=qn.device)
        best = torch.full((M,), float("inf"), dtype=dt, device=qn.device)
        rest = self._query_short(qn, far, face, bary, best) if self.tree is not None \
            else torch.arange(M, device=qn.device)
        if not self.long_done and rest.numel():
            self._complete_long()
        if self.long is not None and rest.numel():                 # the whole-mesh tree had the others
            r = self.long.query(qn[rest])
            better = r.distances.to(dt) < best[rest]
            sel = rest[better]
            face[sel], bary[sel] = self.long_ids[r.face_index[better]], r.barycentric[better].to(dt)
        return face, bary

    def _query_short(self, qn, far, face, bary, best) -> Tensor:
        """The short triangles' search; queries far from the mesh may go to the whole mesh's
        tree instead (:meth:`_far_from_mesh`). Returns the indices of the others."""
        n = self.corners.shape[0]
        todo = torch.arange(qn.shape[0], device=qn.device)
        rest = todo
        q64 = qn.cpu().double().numpy()
        for stage, k in enumerate(sorted({min(k, n) for k in RING_STAGES})):
            qt = qn[todo]
            m = qt.shape[0]
            dv, vi = self.tree.query(q64[todo.cpu().numpy()], k=k, workers=tree_workers())
            dv = torch.from_numpy(np.asarray(dv).reshape(m, k)).to(qn.device)
            vi = torch.from_numpy(np.asarray(vi).reshape(m, k).astype(np.int64)).to(qn.device)
            beyond = dv[:, 0] - self.radius > far + self.slack if far is not None else None
            if stage == 0:                      # far from the mesh: the whole mesh's AABB tree
                away = self._far_from_mesh(dv[:, 0], beyond)
                if away is not None:
                    sel = todo[away]
                    face[sel], bary[sel], best[sel] = self._query_whole(qt[away])
                    keep = ~away
                    todo, qt, dv, vi = todo[keep], qt[keep], dv[keep], vi[keep]
                    beyond = beyond[keep] if beyond is not None else None
                    m, rest = qt.shape[0], todo
                    if m == 0:
                        return rest
                if not self.short_done:
                    self._complete_short()
            f, b, d = self._best(qt, vi[:, 0], torch.arange(m, device=qn.device), None)     # nearest vertex's
            r = d.double() + self.radius + self.slack
            done = (dv[:, -1] > r) if k < n else torch.ones(m, dtype=torch.bool, device=qn.device)
            reach = d.double()[:, None] + self.vertex_cover[vi[:, 1:]] + self.slack
            inside = (dv[:, 1:] <= reach) & done[:, None]
            if beyond is not None:              # every short triangle beyond ``far``: no search
                done |= beyond
                inside &= ~beyond[:, None]
            i, j = torch.nonzero(inside, as_tuple=True)
            self._take(self._best(qt, vi[:, 1:][i, j], i, d), (f, b, d))
            sel = todo[done]
            face[sel], bary[sel], best[sel] = f[done], b[done], d[done]
            todo, left = todo[~done], ~done
            if todo.numel() == 0:
                return rest
        # still uncertified (a dense cluster of vertices): every vertex within the radius
        f, b, d, r = f[left], b[left], d[left], r[left]
        lists = self.tree.query_ball_point(q64[todo.cpu().numpy()], r=r.cpu().numpy(), workers=tree_workers())
        counts = torch.tensor([len(x) for x in lists], dtype=torch.int64, device=qn.device)
        verts = torch.from_numpy(np.concatenate([np.asarray(x, dtype=np.int64) for x in lists])).to(qn.device)
        owner = torch.repeat_interleave(torch.arange(len(lists), device=qn.device), counts)
        self._take(self._best(qn[todo], verts, owner, d), (f, b, d))
        face[todo], bary[todo], best[todo] = f, b, d
        return rest

    def _far_from_mesh(self, nearest: Tensor, beyond: Optional[Tensor]) -> Optional[Tensor]:
        """The queries to answer from the whole mesh's AABB tree (see :data:`RINGS_FAR_LIMITS`),
        or None: those whose nearest vertex is at ``nearest`` beyond the far limit and not
        ``beyond`` ``far`` (those need no search), when they are many enough or the tree exists."""
        away = nearest > RINGS_FAR_LIMITS * self.limit
        if beyond is not None:
            away &= ~beyond
        if _igl() is None or not bool(away.any()):
            return None
        if self.whole is None and int(away.sum()) * RINGS_FAR_FACES_PER_QUERY < self.faces.shape[0]:
            return None
        return away

    def _query_whole(self, qt: Tensor):
        if self.whole is None:
            self.whole = SurfaceIndex(self.unit, self.faces, backend="aabb",
                                      boundary=_no_boundary(self.faces.shape[0], self.unit.shape[0], qt.device))
        r = self.whole.query(qt)
        return r.face_index, r.barycentric.to(self.tri.dtype), r.distances.to(self.tri.dtype)

    @staticmethod
    def _take(new, cur) -> None:
        """``cur`` (face, bary, d) updated in place where ``new`` is closer."""
        upd = new[2] < cur[2]
        for c, x in zip(cur, new):
            c[upd] = x[upd]

    def _best(self, qt: Tensor, verts: Tensor, owner: Tensor, bound: Optional[Tensor]):
        """Closest of the short triangles around ``verts`` ``(P,)`` to query ``owner`` ``(P,)``:
        ``(face, bary, d)`` per query of ``qt`` (``d = inf`` where none). With ``bound`` (per
        query), a triangle is tested only from its corner nearest the query, and only when that
        corner is within ``bound + cover`` (else it cannot come closer than ``bound``)."""
        dt, m, dev = self.tri.dtype, qt.shape[0], qt.device
        best_d = torch.full((m,), float("inf"), dtype=dt, device=dev)
        best_f = torch.zeros(m, dtype=torch.int64, device=dev)
        best_b = torch.zeros(m, 3, dtype=dt, device=dev)
        cnt = self.count[verts]
        csum = torch.cumsum(cnt, 0)
        s, P = 0, verts.shape[0]
        while s < P:                            # chunks of at most RING_CHUNK triangles
            base = int(csum[s - 1]) if s else 0
            e = max(int(torch.searchsorted(csum, base + RING_CHUNK, right=True)), s + 1)
            v, c = verts[s:e], cnt[s:e]
            own = owner[s:e].repeat_interleave(c)
            tot = int(c.sum())
            slot = self.start[v].repeat_interleave(c) + torch.arange(tot, device=dev) \
                - (torch.cumsum(c, 0) - c).repeat_interleave(c)
            fid = self.ring_faces[slot]
            t, q = self.tri[fid], qt[own]
            if bound is not None:
                dc = (t - q[:, None]).norm(dim=-1)                      # (T, 3) corner distances
                near, pos = dc.min(-1)
                keep = (pos == self.ring_corner[slot]) & (near - self.cover[fid] <= bound[own] + self.slack)
                own, fid, t, q = own[keep], fid[keep], t[keep], q[keep]
            pt, b = closest_point_on_triangles(q, t[:, 0], t[:, 1], t[:, 2])
            d = (pt - q).norm(dim=-1)
            low = torch.full((m,), float("inf"), dtype=dt, device=dev).scatter_reduce(0, own, d, reduce="amin")
            hit = torch.nonzero(d == low[own]).reshape(-1)          # ties: the first, deterministically
            pick = torch.full((m,), tot, dtype=torch.int64, device=dev).scatter_reduce(0, own[hit], hit, reduce="amin")
            upd = low < best_d
            best_d[upd], best_f[upd], best_b[upd] = low[upd], fid[pick[upd]], b[pick[upd]]
            s = e
        return best_f, best_b, best_d


def closest_point_on_mesh(queries: Tensor, vertices: Tensor, faces: Tensor, *,
                          candidates: int = DEFAULT_CANDIDATES, backend: str = "auto") -> SurfacePoints:
    """Exact closest point on a triangle mesh for every query point.

    Args:
        queries: ``(B, M, 3)`` or ``(M, 3)``.
        vertices: ``(B, V, 3)`` or ``(V, 3)``: one mesh per batch item, same ``faces``.
        faces: ``(F, 3)`` int64.
        candidates: nearest-centroid triangles tried before the exact fallback.
        backend: see :class:`SurfaceIndex`.

    Returns:
        :class:`SurfacePoints`; ``points`` and ``distances`` are differentiable w.r.t. the
        queries and the vertices (face and barycentric choice held fixed).

    Raises:
        MeshError: the mesh has no faces; ShapeError / NonFiniteError on bad input.
    """
    check_points(queries, "queries")
    check_points(vertices, "vertices")
    q, single = as_batch(queries)
    V, _ = as_batch(vertices)
    if V.shape[0] == 1 and q.shape[0] > 1:
        V = V.expand(q.shape[0], -1, -1)
    faces = faces.to(device=q.device, dtype=torch.int64)
    outs = []
    for b in range(q.shape[0]):
        if q.shape[1] <= FEW_QUERIES and faces.shape[0] > FEW_QUERY_FACES:     # a few points on a big mesh
            r = _query_nearby_faces(q[b], V[b], faces, candidates, backend)
        else:
            r = SurfaceIndex(V[b], faces, candidates, backend).query(q[b])
        outs.append((r.points, r.distances, r.face_index, r.barycentric, r.on_boundary))
    res = [torch.stack(x) for x in zip(*outs)]
    if single:
        res = [r[0] for r in res]
    return SurfacePoints(*res)


#: Above this many faces, :func:`closest_point_on_mesh` answers at most ``FEW_QUERIES`` queries
#: from the faces that can hold their closest points (building a triangle tree of a 600k-vertex
#: scan costs 1.5 s; 23 landmarks' nearby faces, a few thousand, milliseconds).
FEW_QUERY_FACES = 20_000


def _query_nearby_faces(q: Tensor, V: Tensor, faces: Tensor, candidates: int, backend: str) -> SurfacePoints:
    """:class:`SurfaceIndex` query of ``q`` on only the faces that can hold a closest point,
    with the whole mesh's boundary flags, face ids into ``faces``. The closest point lies in a
    face with a vertex within ``d + e`` of the query, ``d`` the distance to its nearest
    surface vertex (a vertex in a face) and ``e`` that face's longest edge."""
    used = torch.zeros(V.shape[0], dtype=torch.bool, device=V.device)
    used[faces.reshape(-1)] = True
    surf = V[used]
    d = nearest_neighbors(q.detach(), surf.detach()).distances                  # (M,) few queries
    to_q = torch.full((V.shape[0],), float("inf"), dtype=d.dtype, device=V.device)
    to_q[used] = nearest_neighbors(surf.detach(), q.detach()).distances.to(d.dtype)   # each vertex to its nearest query
    keep = torch.empty(faces.shape[0], dtype=torch.bool, device=V.device)
    for s in range(0, faces.shape[0], 1 << 18):                                  # chunked: bounded memory
        fc = faces[s:s + (1 << 18)]
        a, b, c = V[fc[:, 0]].detach(), V[fc[:, 1]].detach(), V[fc[:, 2]].detach()
        longest = torch.maximum(torch.maximum((a - b).norm(dim=-1), (b - c).norm(dim=-1)), (c - a).norm(dim=-1))
        keep[s:s + fc.shape[0]] = to_q[fc].min(1).values <= float(d.max()) + longest.to(d.dtype)
    near = torch.nonzero(keep).reshape(-1)
    # the whole mesh's boundary at those faces: from every face around their vertices (a face
    # holding an edge of a near face holds that edge's vertices)
    mark = torch.zeros(V.shape[0], dtype=torch.bool, device=V.device)
    mark[faces[near].reshape(-1)] = True
    around = mark[faces].any(1)
    edge_b, vert_b = boundary_edges(faces[around], V.shape[0])
    pos = torch.cumsum(around.to(torch.int64), 0) - 1
    r = SurfaceIndex(V, faces[near], candidates, backend, boundary=(edge_b[pos[near]], vert_b)).query(q)
    return SurfacePoints(r.points, r.distances, near[r.face_index], r.barycentric, r.on_boundary)


def _on_boundary(bary: Tensor, fv: Tensor, edge_b: Tensor, vert_b: Tensor, tol: float = 1e-9) -> Tensor:
    zero = bary <= tol                                           # (M, 3): corner weight vanishes
    nz = (~zero).sum(-1)
    # on an edge: exactly one zero weight; edge k joins corners k, k+1, i.e. opposite corner k+2
    opp = torch.stack([edge_b[:, 1], edge_b[:, 2], edge_b[:, 0]], -1)   # edge opposite corner j
    on_edge = (nz == 2) & (zero & opp).any(-1)
    corner = bary.argmax(-1)
    on_vertex = (nz == 1) & vert_b[fv.gather(1, corner[:, None])[:, 0]]
    return on_edge | on_vertex


def _sub_centroids(n: int, dtype, device) -> Tensor:
    """Barycentric coordinates ``(n*n, 3)`` of the centroids of the ``n x n`` split of a triangle."""
    out = []
    for i in range(n):
        for j in range(n - i):
            out.append(((i + 1 / 3) / n, (j + 1 / 3) / n))
            if i + j <= n - 2:
                out.append(((i + 2 / 3) / n, (j + 2 / 3) / n))
    uv = torch.tensor(out, dtype=dtype, device=device)
    return torch.stack([1 - uv.sum(1), uv[:, 0], uv[:, 1]], 1)
