"""Midpoint subdivision as a fixed linear operator, applied identically to every shape.

Because every new vertex is the mean of the two ends of an edge of the shared topology,
subdividing many shapes in correspondence keeps them in correspondence, exactly.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class Subdivision:
    """``levels`` rounds of 1-to-4 midpoint subdivision of one topology.

    Attributes:
        faces: ``(F * 4**levels, 3)`` faces of the subdivided topology.
        edges: per level, ``(E, 2)`` vertex pairs whose midpoints are appended in that level.
        num_vertices: vertex count of the input topology.
    """

    faces: Tensor
    edges: list
    num_vertices: int

    def __call__(self, vertices: Tensor) -> Tensor:
        """Subdivide ``vertices`` ``(..., N, 3)`` -> ``(..., N_sub, 3)`` (batched, differentiable)."""
        v = vertices
        for e in self.edges:
            e = e.to(v.device)
            v = torch.cat([v, 0.5 * (v[..., e[:, 0], :] + v[..., e[:, 1], :])], dim=-2)
        return v


def midpoint_subdivision(faces: Tensor, num_vertices: int, levels: int = 1) -> Subdivision:
    """Build the :class:`Subdivision` operator for ``faces`` ``(F, 3)`` over ``num_vertices``."""
    f = faces.to(torch.int64).cpu()
    n = num_vertices
    all_edges = []
    for _ in range(levels):
        e = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])           # (3F, 2)
        lo, hi = e.min(1).values, e.max(1).values
        key, inv = torch.unique(lo * n + hi, return_inverse=True)
        edges = torch.stack([key // n, key % n], 1)
        mid = (inv + n).reshape(3, -1).T                                   # (F, 3): m01, m12, m20
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        m01, m12, m20 = mid[:, 0], mid[:, 1], mid[:, 2]
        f = torch.cat([torch.stack([a, m01, m20], 1), torch.stack([m01, b, m12], 1),
                       torch.stack([m20, m12, c], 1), torch.stack([m01, m12, m20], 1)])
        all_edges.append(edges)
        n = n + edges.shape[0]
    return Subdivision(f, all_edges, num_vertices)
