"""Fitting a shape model to a new (possibly partial) scan whose correspondence is unknown.

Alternates (1) closest points from every (sampled) scan point to the current model surface,
so a partial scan constrains only what it covers; (2) a similarity update of the pose; (3)
the model posterior given those points, through their barycentric coordinates on the model's
triangles. Matches farther than ``outlier_threshold``, on the model's boundary, or with
incompatible normals are rejected.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Union

import torch
from torch import Tensor

from ..align import SimilarityTransform, procrustes
from ..errors import LandmarkError, MeshError
from ..model import PCAModel
from ..ops import SurfaceIndex
from ..structures import Landmarks, Mesh, compute_vertex_normals


@dataclass
class FitResult:
    """Result of :func:`fit_scan`.

    Attributes:
        coefficients: ``(K,)`` standardised posterior-mean coefficients.
        transform: model -> scan similarity.
        reconstruction: ``(N, 3)`` the fitted model shape in scan coordinates.
        reconstruction_stddev: ``(N,)`` posterior standard deviation per vertex (scan units).
        converged: whether the coefficient change fell below the tolerance.
        history: per iteration: matches used, mean match distance, coefficient change.
    """

    coefficients: Tensor
    transform: SimilarityTransform
    reconstruction: Tensor
    reconstruction_stddev: Tensor
    converged: bool
    history: list = field(default_factory=list)


def coefficient_posterior(model: PCAModel, vertex_weights: Tensor, vertex_ids: Tensor, points: Tensor,
                          noise_variance: float, weights: Optional[Tensor] = None, prior: float = 1.0):
    """Posterior ``N(mu, Sigma)`` of standardised coefficients given observed surface points.

    Point ``j`` observes ``sum_k vertex_weights[j, k] * x[vertex_ids[j, k]]`` (barycentric
    combinations; one-hot for vertices) with isotropic noise ``noise_variance``:
    ``Sigma = (prior I + A^T W A / s^2)^-1``, ``mu = Sigma A^T W (y - m) / s^2``, float64.

    Args:
        vertex_weights: ``(M, 3)``. vertex_ids: ``(M, 3)``. points: ``(M, 3)`` in the model frame.
        weights: optional ``(M,)`` per-observation weights. prior: prior precision multiplier.

    Returns:
        ``(mu (K,), Sigma (K, K))``.
    """
    K = model.num_components
    Q = (model.components * model.stddev[:, None, None]).double()           # (K, N, 3)
    A = torch.einsum("mj,kmjd->mdk", vertex_weights.double(), Q[:, vertex_ids])  # (M, 3, K)
    m = torch.einsum("mj,mjd->md", vertex_weights.double(), model.mean.double()[vertex_ids])
    r = points.double() - m                                                # (M, 3)
    w = torch.ones(points.shape[0], dtype=torch.float64, device=points.device) if weights is None else weights.double()
    Aw = A * w[:, None, None]
    H = prior * torch.eye(K, dtype=torch.float64, device=A.device) + torch.einsum("mdk,mdj->kj", Aw, A) / noise_variance
    b = torch.einsum("mdk,md->k", Aw, r) / noise_variance
    Sigma = torch.linalg.inv(H)
    return Sigma @ b, 0.5 * (Sigma + Sigma.T)


def _initial_pose(model: PCAModel, scan: Mesh, landmarks, model_landmark_ids) -> SimilarityTransform:
    dt = model.mean.dtype
    if landmarks is not None:
        if model_landmark_ids is None:
            if not model.landmark_ids.numel():
                raise LandmarkError("landmarks given but the model has none: pass model_landmark_ids")
            model_landmark_ids = model.landmark_ids
        pts = landmarks.points if isinstance(landmarks, Landmarks) else landmarks
        ids = torch.as_tensor(model_landmark_ids, dtype=torch.int64)
        if pts.shape[0] != ids.shape[0]:
            raise LandmarkError(f"{pts.shape[0]} scan landmarks for {ids.shape[0]} model landmarks")
        return procrustes(model.mean[ids][None], pts.to(dt)[None])
    # coarse rigid alignment: centroids and scale only (the model's frame is kept)
    v = scan.vertices.to(dt)
    s = (v - v.mean(0)).norm(dim=-1).mean() / (model.mean - model.mean.mean(0)).norm(dim=-1).mean()
    t = v.mean(0) - s * model.mean.mean(0)
    return SimilarityTransform(s[None], torch.eye(3, dtype=dt)[None], t[None])


def fit_scan(model: PCAModel, scan: Mesh, landmarks: Union[None, Landmarks, Tensor] = None,
             model_landmark_ids: Optional[Tensor] = None, *, max_iter: int = 30, noise_std: float = 1.0,
             outlier_threshold: float = 10.0, regularization: float = 1.0, max_normal_angle: float = 60.0,
             num_samples: int = 8000, tol: float = 1e-3, landmark_weight: float = 10.0,
             update_pose: bool = True, relaxation: float = 1.5, seed: int = 0) -> FitResult:
    """Fit ``model`` to ``scan``: pose and shape, robust to partial scans and outliers.

    Args:
        model: the shape model (model units, e.g. mm).
        scan: the scan (its own coordinates).
        landmarks: optional ``(L, 3)`` scan landmarks for the pose initialisation (and as extra
            observations), matching ``model_landmark_ids`` (default: the model's landmarks).
        max_iter: iteration cap. tol: stop when the coefficient change (max abs) falls below it.
        noise_std: observation noise (model units).
        outlier_threshold: reject matches farther than this (model units).
        regularization: prior precision multiplier (1: the Bayesian posterior).
        max_normal_angle: reject matches whose normals differ by more (degrees).
        num_samples: scan points used per iteration.
        landmark_weight: weight of each landmark observation relative to a surface point.
        update_pose: refine the similarity transform each iteration.
        relaxation: step factor of the coefficient updates (1: plain alternation; measured on an
            in-span SFM scan, 30 iterations: 1.0 -> 0.60 mm, 1.5 -> 0.49 mm, 2.0 -> 0.42 mm, 3.0 diverges).

    Returns:
        :class:`FitResult`.

    Raises:
        MeshError: empty scan or model without faces; LandmarkError: landmark count mismatch.
    """
    if model.faces.numel() == 0:
        raise MeshError("fit_scan needs a model with faces (closest points on its surface)")
    if scan.num_vertices == 0:
        raise MeshError("empty scan")
    dt = model.mean.dtype
    T = _initial_pose(model, scan, landmarks, model_landmark_ids)
    g = torch.Generator().manual_seed(seed)
    sel = torch.randperm(scan.num_vertices, generator=g)[:num_samples]
    S = scan.vertices.to(dt)[sel]
    Sn = compute_vertex_normals(scan.vertices.to(dt), scan.faces)[sel] if scan.num_faces else None
    lm_obs = None
    if landmarks is not None:
        ids = torch.as_tensor(model_landmark_ids if model_landmark_ids is not None else model.landmark_ids)
        lm_pts = (landmarks.points if isinstance(landmarks, Landmarks) else landmarks).to(dt)
        lm_obs = (ids, lm_pts)
    s2 = noise_std ** 2
    c = torch.zeros(model.num_components, dtype=torch.float64)
    Sigma = torch.eye(model.num_components, dtype=torch.float64)
    history, converged = [], False
    cos_max = math.cos(math.radians(max_normal_angle))
    for it in range(max_iter):
        x = model(c.to(dt)[None])[0]                                     # model frame
        Tinv = T.inverse()
        Sm = Tinv.apply(S[None])[0]                                      # scan samples in the model frame
        sp = SurfaceIndex(x, model.faces).query(Sm, max_distance=outlier_threshold, exact=False)
        ok = (sp.distances <= outlier_threshold) & ~sp.on_boundary
        if Sn is not None:
            xn = compute_vertex_normals(x, model.faces)
            fnrm = torch.nn.functional.normalize((sp.barycentric[:, :, None] * xn[model.faces[sp.face_index]]).sum(1), dim=-1)
            ok &= (fnrm * (Sn @ T.rotation[0].to(dt))).sum(-1) >= cos_max   # scan normals into the model frame
        if int(ok.sum()) < 10:
            raise MeshError(f"fit_scan: only {int(ok.sum())} scan points match the model within "
                            f"{outlier_threshold} units; check the pose/landmarks or the threshold")
        vid, bw, obs = model.faces[sp.face_index[ok]], sp.barycentric[ok], Sm[ok]
        w = torch.ones(obs.shape[0], dtype=dt)
        if lm_obs is not None:
            lid, lp = lm_obs
            vid = torch.cat([vid, lid[:, None].expand(-1, 3)])
            bw = torch.cat([bw, torch.tensor([[1.0, 0.0, 0.0]], dtype=bw.dtype).expand(len(lid), 3)])
            obs = torch.cat([obs, Tinv.apply(lp[None])[0]])
            w = torch.cat([w, torch.full((len(lid),), landmark_weight, dtype=dt)])
        if update_pose and it > 0:
            # similarity from the matched model points to the scan points (scan coordinates)
            scan_pts = T.apply(obs[None])[0]
            mp = (bw[:, :, None] * x[vid]).sum(1)
            T = procrustes(mp[None], scan_pts[None], w[None])
            obs = T.inverse().apply(scan_pts[None])[0]
        mu, Sigma = coefficient_posterior(model, bw, vid, obs, s2, w, regularization)
        change = float((mu - c).abs().max())
        # over-relaxed step: closest points lag behind the true correspondents, so plain
        # alternation creeps; extrapolating the step converges several times faster
        c = mu if it == 0 else c + relaxation * (mu - c)
        history.append({"iteration": it, "matches": int(ok.sum()), "mean_distance": float(sp.distances[ok].mean()),
                        "coefficient_change": change})
        if change < tol and it > 0:
            converged = True
            break
    x = model(c.to(dt)[None])[0]
    B = (model.components * model.stddev[:, None, None]).double().reshape(model.num_components, -1)
    var = torch.einsum("kd,kj,jd->d", B, Sigma, B).reshape(-1, 3).sum(-1).clamp_min(0)
    return FitResult(c.to(dt), T, T.apply(x[None])[0], (var.sqrt() * float(T.scale[0])).to(dt), converged, history)
