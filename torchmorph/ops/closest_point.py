"""Exact closest point on a triangle mesh (point-to-triangle, not point-to-vertex).

Candidates come from the triangles with the ``k`` nearest centroids; a query is certified
exact when its best distance ``d`` satisfies ``d <= d_k - R`` (``d_k``: distance to the
``k``-th nearest centroid, ``R``: the largest centroid-to-corner distance of any triangle),
since no other triangle can then come closer. Queries that are not certified are resolved
exactly against every triangle whose centroid lies within ``d + R``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .._checks import as_batch, check_finite, check_points
from ..errors import MeshError

#: Number of nearest-centroid candidate triangles tried first.
DEFAULT_CANDIDATES = 8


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


def boundary_edges(faces: Tensor, num_vertices: int) -> tuple[Tensor, Tensor]:
    """Boundary structure of a triangle mesh.

    Returns:
        ``(edge_is_boundary (F, 3), vertex_is_boundary (N,))``: edge ``k`` of face ``f`` joins
        corners ``k`` and ``(k + 1) % 3`` and is a boundary edge when no other face has it.
    """
    F = faces.shape[0]
    e = torch.stack([faces, faces.roll(-1, dims=1)], -1).reshape(-1, 2)   # (3F, 2)
    key = e.min(1).values * num_vertices + e.max(1).values
    _, inv, counts = torch.unique(key, return_inverse=True, return_counts=True)
    edge_b = (counts[inv] == 1).reshape(F, 3)
    vb = torch.zeros(num_vertices, dtype=torch.bool, device=faces.device)
    be = e[edge_b.reshape(-1)]
    vb[be.reshape(-1)] = True
    return edge_b, vb


def _knn_centroids(q: Tensor, cent: Tensor, k: int):
    if q.is_cuda:
        d = torch.cdist(q, cent)
        dist, idx = d.topk(k, dim=-1, largest=False)
        return idx, dist
    from scipy.spatial import cKDTree

    tree = cKDTree(cent.cpu().double().numpy())
    dist, idx = tree.query(q.cpu().double().numpy(), k=k, workers=-1)
    return (torch.from_numpy(np.asarray(idx).reshape(len(q), k).astype(np.int64)),
            torch.from_numpy(np.asarray(dist).reshape(len(q), k)).to(q.dtype))


def _closest_single(q: Tensor, V: Tensor, faces: Tensor, k: int):
    """One mesh: (points, dist, face, bary) for queries q (M, 3)."""
    center = V.detach().mean(0)
    scale = (V.detach() - center).norm(dim=-1).max().clamp_min(1e-30)
    Vn, qn = (V - center) / scale, (q - center) / scale          # precision: unit-size coordinates
    tri = Vn[faces]                                              # (F, 3, 3)
    cent = tri.mean(1)
    R = float((tri.detach() - cent.detach()[:, None]).norm(dim=-1).max())
    k = min(k, faces.shape[0])
    idx, dcent = _knn_centroids(qn.detach(), cent.detach(), k)
    idx, dcent = idx.to(q.device), dcent.to(q.device)
    t = tri[idx]                                                 # (M, k, 3, 3)
    pt, bary = closest_point_on_triangles(qn[:, None], t[..., 0, :], t[..., 1, :], t[..., 2, :])
    d = (pt - qn[:, None]).norm(dim=-1)                          # (M, k)
    best = d.argmin(-1)
    ar = torch.arange(q.shape[0], device=q.device)
    face, bbest, dbest = idx[ar, best], bary[ar, best], d[ar, best]
    if k < faces.shape[0]:
        unsure = torch.nonzero(dbest.detach() > dcent[:, -1] - R).reshape(-1)
        if unsure.numel():
            face, bbest = face.clone(), bbest.clone()
            f2, b2 = _resolve_exact(qn[unsure].detach(), tri.detach(), cent.detach(),
                                    dbest[unsure].detach() + R)
            face[unsure] = f2
            bbest[unsure] = b2.to(bbest.dtype)
    # recompute the point from (face, bary) in original units: differentiable in V
    tri_o = V[faces[face]]
    point = (bbest[:, :, None] * tri_o).sum(1)
    return point, (point - q).norm(dim=-1), face, bbest


def _resolve_exact(qn: Tensor, tri: Tensor, cent: Tensor, radius: Tensor):
    """Exact search over all triangles whose centroid is within ``radius`` of each query."""
    from scipy.spatial import cKDTree

    tree = cKDTree(cent.cpu().double().numpy())
    lists = tree.query_ball_point(qn.cpu().double().numpy(), r=radius.cpu().double().numpy() * (1 + 1e-9),
                                  workers=-1)
    counts = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
    cand = torch.from_numpy(np.concatenate([np.asarray(x, dtype=np.int64) for x in lists]))
    owner = torch.repeat_interleave(torch.arange(len(lists)), torch.from_numpy(counts))
    cand, owner = cand.to(qn.device), owner.to(qn.device)
    t = tri[cand]
    pt, bary = closest_point_on_triangles(qn[owner], t[:, 0], t[:, 1], t[:, 2])
    d = (pt - qn[owner]).norm(dim=-1)
    # per-owner argmin: sort by (owner, d)
    order = torch.argsort(owner.double() * 4.0 + d.double() / (d.max().double() + 1) , stable=True)
    first = torch.ones_like(owner, dtype=torch.bool)
    o_sorted = owner[order]
    first[1:] = o_sorted[1:] != o_sorted[:-1]
    sel = order[first]
    return cand[sel], bary[sel]


def closest_point_on_mesh(queries: Tensor, vertices: Tensor, faces: Tensor, *,
                          candidates: int = DEFAULT_CANDIDATES) -> SurfacePoints:
    """Exact closest point on a triangle mesh for every query point.

    Args:
        queries: ``(B, M, 3)`` or ``(M, 3)``.
        vertices: ``(B, V, 3)`` or ``(V, 3)``: one mesh per batch item, same ``faces``.
        faces: ``(F, 3)`` int64.
        candidates: nearest-centroid triangles tried before the exact fallback.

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
    if faces.ndim != 2 or faces.shape[0] == 0:
        raise MeshError("closest_point_on_mesh needs a mesh with at least one face")
    check_finite(q, "queries")
    edge_b, vert_b = boundary_edges(faces, V.shape[1])
    outs = []
    for b in range(q.shape[0]):
        if q.shape[1] == 0:
            e = q[b].new_zeros(0)
            outs.append((q[b], e, e.long(), q[b], e.bool()))
            continue
        pt, d, f, bary = _closest_single(q[b], V[b], faces, candidates)
        outs.append((pt, d, f, bary, _on_boundary(bary, faces[f], edge_b[f], vert_b)))
    res = [torch.stack(x) for x in zip(*outs)]
    if single:
        res = [r[0] for r in res]
    return SurfacePoints(*res)


def _on_boundary(bary: Tensor, fv: Tensor, edge_b: Tensor, vert_b: Tensor, tol: float = 1e-9) -> Tensor:
    zero = bary <= tol                                           # (M, 3): corner weight vanishes
    nz = (~zero).sum(-1)
    # on an edge: exactly one zero weight; edge k joins corners k, k+1, i.e. opposite corner k+2
    opp = torch.stack([edge_b[:, 1], edge_b[:, 2], edge_b[:, 0]], -1)   # edge opposite corner j
    on_edge = (nz == 2) & (zero & opp).any(-1)
    corner = bary.argmax(-1)
    on_vertex = (nz == 1) & vert_b[fv.gather(1, corner[:, None])[:, 0]]
    return on_edge | on_vertex
