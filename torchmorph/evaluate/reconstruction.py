"""Ground-truth scoring of shape reconstruction from partial scans (used by
``experiments/reconstruct_partial.py`` through ``torchmorph run``).

A held-out face is scanned (:func:`~torchmorph.evaluate.correspondence.make_case`), part of the
scan is cut away (:func:`cut_scan`), and a model is fitted to what is left. The model's vertex
``i`` has a true position on the held-out face (its ground-truth correspondent); it is
*observed* when that position lies on the remaining scan, else *missing*. Errors (mm) are
distances between the reconstruction and those true positions, on the observed and on the
missing vertices, next to two baselines that know the correspondence: the mean shape posed by
Procrustes on the observed vertices, and the oracle posterior (pose and coefficients from the
true positions of the observed vertices). A third, the surface oracle, sees the true surface of
the observed part but not where each vertex lies on it: what the fit's posterior gives from a
perfect scan without landmarks.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch
from torch import Tensor

from ..align import SimilarityTransform, procrustes
from ..ops import SurfaceIndex
from ..structures import Mesh

#: Cuts of :func:`cut_scan` (in the source frame: +x subject's left, +y up, +z forward).
CUTS = ("complete", "left_half", "right_half", "lower_face", "blobs")


def cut_scan(scan: Mesh, source_points: Tensor, cut: str, seed: int = 0,
             blob_fraction: tuple = (0.1, 0.4), max_blobs: int = 3) -> tuple[Mesh, Tensor, dict]:
    """Cut part of a scan away.

    Args:
        scan: the scan. source_points: ``(N, 3)`` the source-frame position of each scan vertex
            (decides what is cut; NaN rows are cut).
        cut: ``"complete"`` (nothing), ``"left_half"`` (the subject's left half, ``x > 0``,
            missing), ``"right_half"`` (``x < 0`` missing), ``"lower_face"`` (below
            ``y = -30``, mouth and chin, missing) or ``"blobs"``: 1 to ``max_blobs`` round
            occluders at random scan points, together hiding a random fraction in
            ``blob_fraction`` of the scan's vertices.
        seed: RNG seed of the blobs.

    Returns:
        ``(partial mesh, ids of its vertices in scan, info)`` with ``info["missing_fraction"]``.
    """
    p = source_points.double()
    finite = ~torch.isnan(p).any(1)
    if cut == "complete":
        keep = finite
    elif cut == "left_half":
        keep = finite & (p[:, 0] < 0)
    elif cut == "right_half":
        keep = finite & (p[:, 0] > 0)
    elif cut == "lower_face":
        keep = finite & (p[:, 1] > -30)
    elif cut == "blobs":
        rng = np.random.default_rng(seed)
        target = rng.uniform(*blob_fraction)
        fin = torch.nonzero(finite).reshape(-1)
        centres = p[fin[torch.from_numpy(rng.choice(fin.numel(), size=rng.integers(1, max_blobs + 1), replace=False))]]
        d = torch.cdist(torch.nan_to_num(p, nan=1e9), centres).min(1).values      # distance to the nearest centre
        radius = torch.quantile(d[fin], target)                                    # hides ``target`` of the scan
        keep = finite & (d > radius)
    else:
        raise ValueError(f"unknown cut {cut!r}; expected one of {CUTS}")
    part, ids = scan.submesh(keep, drop_unreferenced=True)
    return part, ids, {"missing_fraction": 1.0 - ids.numel() / max(int(finite.sum()), 1)}


def observed_vertices(truth: Tensor, partial_true: Mesh, tolerance: float) -> Tensor:
    """``(N,)`` bool: the true position of each model vertex (scan frame) lies within
    ``tolerance`` of the partial scan's true surface ``partial_true``."""
    sp = SurfaceIndex(partial_true.vertices.float(), partial_true.faces).query(truth.float(), max_distance=tolerance)
    return sp.distances <= tolerance


def oracle_posterior(model, vertex_ids: Tensor, points: Tensor, noise_std: float) -> Tensor:
    """Reconstruction ``(N, 3)`` (in the frame of ``points``) from known correspondences: the
    joint pose and coefficient posterior given the true positions ``points`` of ``vertex_ids``
    (:func:`~torchmorph.fit.fit_points`)."""
    from ..fit import fit_points

    return fit_points(model, vertex_ids, points.to(model.mean.dtype), noise_std=noise_std).reconstruction


def surface_oracle_posterior(model, vertex_ids: Tensor, truth: Tensor, noise_std: float) -> Tensor:
    """Reconstruction ``(N, 3)`` from the true surface alone: the joint pose and coefficient
    posterior given only the offsets along the true surface's normals of the true positions of
    ``vertex_ids`` (point-to-plane at the true vertices; :func:`~torchmorph.fit.fit_points` with
    normals). ``truth`` ``(N, 3)``: the true shape in the model's topology (its normals are used).

    It is :func:`~torchmorph.fit.fit_scan`'s posterior from a perfect scan (noise-free, exact
    closest points, the true pose as its start) without landmarks: the reference for a fit that
    sees the surface but not where each model vertex lies on it. Its gap to
    :func:`oracle_posterior` is the cost of not knowing the correspondence; landmarks, which
    carry some of it, can take a fit below it.
    """
    from ..fit import fit_points
    from ..structures import compute_vertex_normals

    ids = torch.as_tensor(vertex_ids, dtype=torch.int64)
    n = compute_vertex_normals(truth.double(), model.faces)[ids]
    return fit_points(model, ids, truth[ids].to(model.mean.dtype), noise_std=noise_std,
                      normals=n.to(model.mean.dtype)).reconstruction


def posed_mean(model, vertex_ids: Tensor, points: Tensor) -> Tensor:
    """The model mean posed by Procrustes of its ``vertex_ids`` onto ``points``."""
    x = model.mean.double()
    return procrustes(x[vertex_ids][None], points.double()[None]).apply(x[None])[0]


def split_errors(reconstruction: Tensor, truth: Tensor, observed: Tensor, transform: SimilarityTransform,
                 truth_surface: Optional[SurfaceIndex] = None) -> dict:
    """Mean and 95th percentile error (source units) on the observed and the missing vertices.

    ``{part}_mean`` / ``{part}_p95``: distance of each reconstructed vertex to its own true
    position (sensitive to sliding along the surface). With ``truth_surface`` (a
    :class:`SurfaceIndex` of the true shape, built once for all the reconstructions of one
    face), also ``{part}_surface_mean``: distance of each reconstructed vertex to the true
    surface (the shape alone, whatever the vertex's place on it).
    """
    e = (reconstruction.double() - truth.double()).norm(dim=-1) / float(transform.scale[0])
    d = None
    if truth_surface is not None:
        d = truth_surface.query(reconstruction.to(truth_surface.vertices.dtype)).distances.double() \
            / float(transform.scale[0])
    out = {}
    for name, m in (("observed", observed), ("missing", ~observed)):
        v = e[m]
        out[f"{name}_mean"] = float(v.mean()) if v.numel() else float("nan")
        out[f"{name}_p95"] = float(torch.quantile(v, 0.95)) if v.numel() else float("nan")
        if d is not None:
            out[f"{name}_surface_mean"] = float(d[m].mean()) if bool(m.any()) else float("nan")
    return out
