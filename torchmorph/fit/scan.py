"""Fitting a shape model to a new (possibly partial) scan whose correspondence is unknown.

The pose starts from the landmarks (or, without them, from :func:`~torchmorph.align.coarse_align`).
Each iteration pairs every sampled scan point with its closest point on the current model
surface, so a partial scan constrains only what it covers, rejects matches farther than
``outlier_threshold``, on the model's boundary or with incompatible normals, and takes one
joint Gauss-Newton step of the similarity pose and the coefficients on the point-to-plane
residuals, under the coefficients' Gaussian prior.
"""
from __future__ import annotations

import copy
import math
import warnings
from dataclasses import dataclass, field
from typing import Optional, Sequence, Union

import torch
from torch import Tensor

from .._checks import (bounding_box_diagonal, check_finite, check_index_range, check_landmark_extent, check_spread,
                       prefixed_warnings)
from ..align import SimilarityTransform, check_landmarks, check_not_mirrored, coarse_align, procrustes
from ..errors import DegenerateError, LandmarkError, LandmarkWarning, MeshError, NonFiniteError, UnitsWarning
from ..model import PCAModel
from ..ops import SurfaceIndex, boundary_edges
from ..structures import Landmarks, Mesh, compute_face_normals, compute_vertex_normals, orientation_sign


@dataclass
class FitResult:
    """Result of :func:`fit_scan`.

    Attributes:
        coefficients: ``(K,)`` standardised posterior-mean coefficients.
        transform: model -> scan similarity.
        reconstruction: ``(N, 3)`` the fitted model shape in scan coordinates.
        reconstruction_stddev: ``(N,)`` posterior standard deviation per vertex (scan units).
        converged: whether an iteration stopped lowering the residual, with a settled step
            (:data:`SETTLED_STEP`), before ``max_iter`` (``fit_scan``; ``fit_points``: a small step).
            Iterations while the fit slides pair only :data:`EARLY_FRACTION` of the samples.
        history: per iteration: matches used (of the samples paired: fewer while sliding, see
            :data:`EARLY_FRACTION`), RMS point-to-plane residual (model units), mean match
            distance, ``max_step`` (how far the full Gauss-Newton step moves any model point),
            ``step_scale`` (the share of it taken, see :data:`STEP_SCALES`) and ``start`` (which
            coarse pose the fit started from: 0, or more after a retry, see :data:`RETRY_POSES`).
    """

    coefficients: Tensor
    transform: SimilarityTransform
    reconstruction: Tensor
    reconstruction_stddev: Tensor
    converged: bool
    history: list = field(default_factory=list)

    def to(self, device) -> "FitResult":
        """The same result on ``device`` (e.g. ``"cpu"`` to save a fit made on a GPU)."""
        return FitResult(self.coefficients.to(device), self.transform.to(device), self.reconstruction.to(device),
                         self.reconstruction_stddev.to(device), self.converged, self.history)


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


def _initial_pose(model: PCAModel, scan: Mesh, landmarks, model_landmark_ids, used: Tensor,
                  scan_normals: Optional[Tensor], mean_normals: Optional[Tensor]) -> SimilarityTransform:
    """Model -> scan pose from the landmarks (batch 1), else from :func:`coarse_align` of the
    scan's vertices in faces ``used`` (with ``scan_normals`` of all vertices, and ``mean_normals``
    of the model's mean): its best :data:`RETRY_POSES` poses, best first."""
    dt = model.mean.dtype
    if landmarks is not None:
        if model_landmark_ids is None:
            if not model.landmark_ids.numel():
                raise LandmarkError("landmarks given but the model has none: pass model_landmark_ids")
            model_landmark_ids = model.landmark_ids
        pts = landmarks.points if isinstance(landmarks, Landmarks) else landmarks
        ids = torch.as_tensor(model_landmark_ids, dtype=torch.int64)
        check_index_range(ids, model.num_vertices, "model landmark ids", LandmarkError)
        if pts.shape[0] != ids.shape[0]:
            raise LandmarkError(f"{pts.shape[0]} scan landmarks for {ids.shape[0]} model landmarks")
        check_finite(pts, "scan landmarks")
        if pts.shape[0] < 3:
            raise LandmarkError(f"the pose needs at least 3 scan landmarks, got {pts.shape[0]}")
        check_spread(pts, "scan landmarks")
        ref = model.mean[ids]
        check_landmark_extent(pts, scan.vertices, "the scan's landmarks", ref, model.mean, "the model's")
        check_not_mirrored(pts, ref, against="the model's")
        T = procrustes(ref[None], pts.to(dt)[None])
        by_id = dict(zip(model.landmark_ids.tolist(), model.landmark_names or ()))     # a subset keeps its names
        names = [by_id.get(i, f"vertex {i}") for i in ids.tolist()] if by_id else None
        check_landmarks((T.inverse().apply(pts.to(dt)[None])[0] - ref).norm(dim=-1), ref, names,
                        against="the model's", landmarks=pts.to(dt))
        return T
    # no landmarks: trimmed similarity ICP, scan -> model mean (and the mean -> scan where that fits poorly: a head)
    v = scan.vertices.to(torch.float64)[used]
    if scan_normals is None:
        return coarse_align(model.mean, v, candidates=RETRY_POSES).to(dt)
    return coarse_align(model.mean, v, template_normals=mean_normals, data_normals=scan_normals[used],
                        candidates=RETRY_POSES).to(dt)


#: Scan points sampled per iteration. Measured on simulated 100k-vertex SFM scans against a
#: 60-component model (complete / half scan, mean error mm): 8000 -> 0.58 / 1.51,
#: 16000 -> 0.52 / 1.30, 20000 -> 0.46 / 1.03, 32000 -> 0.49 / 1.12; cost grows in proportion
#: (measured before residuals were taken in data units; with them, 20000 -> 0.49 / 1.11).
NUM_SAMPLES = 20000
#: Weight of a landmark (3 rows) relative to one sampled surface point (landmarks with 1 mm
#: picking noise; measured at 8000 samples: 10 -> 0.69 / 2.27 mm, 3 -> 0.57 / 1.72, 1 -> 0.58 / 1.51).
LANDMARK_WEIGHT = 1.0
#: An iteration that no longer lowers the residual ends the fit, except where its step moves
#: some model point by more than this fraction of the model's radius (its largest distance
#: from its centroid; 12 mm for the SFM): the fit is then still sliding into place, as from a
#: poor start (a simulated half scan, 102k vertices, from a coarse pose of 40 ICP iterations
#: stopped after 3 iterations at 3.8 mm mean error, its step 25 mm; it now goes on to 0.055 mm
#: after 9). Smaller steps are the jitter of pairs flipping in and out of the rejections: on
#: james (the SFM against a real scan) they stay at 1-7 mm for 30 iterations, and 0.01 sent
#: such fits to ``max_iter``, no better (the cut-away half 1.05 -> 1.39 mm).
SETTLED_STEP = 0.1
#: While the fit slides (the first iteration, and each one after a step beyond
#: :data:`SETTLED_STEP`) it pairs only this fraction of its samples (at least 1,000): such a
#: step is far from the answer anyway, and the last iterations, on all the samples, decide.
#: Convergence is judged only between two iterations on all the samples. Against a 54k-vertex
#: model (3 runs each, in one process, against 1.0): a 102k-vertex half scan 1.48-1.60 s with
#: landmarks (1.59-2.18), 4.44-4.59 s without (4.55-5.49); a 196k-vertex complete scan turned
#: by 152 degrees 4.40-4.72 s (4.55-5.10); the same errors (0.03 mm). The partial-scan table
#: moves by at most 0.06 mm in its means, 0.19 in its 95th percentiles (each iteration still
#: builds one AABB tree of the model, 0.11 s).
EARLY_FRACTION = 0.25
#: ``(smallest share, growth)`` of the Gauss-Newton step: after an iteration whose residual rose
#: (on the same samples) the next step is halved, down to the smallest share, otherwise it grows
#: back to the full step. Without it a weakly regularised fit to a scan the model cannot match
#: swung for ever: the Surrey Face Model on the real head james, no landmarks, noise 1, moved by
#: 13-21 mm every iteration for 30 (with it: settled in 11, RMS 0.92 against 1.38).
STEP_SCALES = (1 / 16, 1.5)
#: Without landmarks or a given pose, a fit that has not converged after ``max_iter``
#: iterations from the coarse search's best pose starts again from its next best, up to this
#: many poses in all, and the first fit stands unless another converges with an RMS residual
#: below :data:`RETRY_GAIN` of it. A fit in a wrong basin keeps sliding (face 7's right half in
#: ``experiments/fit_without_landmarks.py``: 30 iterations, 11.7 mm off, RMS 0.45 mm; from the
#: second pose it converges after 16, 0.9 mm off, RMS 0.13 mm). On the experiment's 54 scans
#: that is the only retry: all 54 found (53 before), the others' errors and times unchanged,
#: that one 3.3 -> 4.4 s. A fit that never settles costs up to ``RETRY_POSES * max_iter``
#: iterations.
RETRY_POSES = 3
RETRY_GAIN = 0.8


def _axis_angle(w: Tensor) -> Tensor:
    """Rotation matrix ``(3, 3)`` of the rotation vector ``w`` (Rodrigues)."""
    a = w.norm()
    K = torch.zeros(3, 3, dtype=w.dtype, device=w.device)
    K[0, 1], K[0, 2], K[1, 2] = -w[2], w[1], -w[0]
    K = K - K.T
    if float(a) < 1e-12:
        return torch.eye(3, dtype=w.dtype, device=w.device) + K
    return torch.eye(3, dtype=w.dtype, device=w.device) + torch.sin(a) / a * K + (1 - torch.cos(a)) / a ** 2 * K @ K


def _pose_step(delta: Tensor, c0: Tensor) -> SimilarityTransform:
    """The similarity ``y -> e^s R(w) (y - c0) + c0 + t`` of a Gauss-Newton step ``(s, w, t)``."""
    s, R = torch.exp(delta[0]), _axis_angle(delta[1:4])
    t = c0 + delta[4:7] - s * (R @ c0)
    return SimilarityTransform(s[None], R[None], t[None])


def _skew(v: Tensor) -> Tensor:
    """``(M, 3, 3)`` matrices ``[v]_x`` with ``[v]_x u = v x u``."""
    z = torch.zeros_like(v[:, 0])
    return torch.stack([torch.stack([z, -v[:, 2], v[:, 1]], -1), torch.stack([v[:, 2], z, -v[:, 0]], -1),
                        torch.stack([-v[:, 1], v[:, 0], z], -1)], 1)


#: Defaults of the observation noise (``noise_std``) and of the outlier cut
#: (``outlier_threshold``), as shares of the model's size (the bounding-box diagonal of its mean,
#: the size correspond's relative threshold is a share of), so that a model in metres or
#: micrometres fits as one in millimetres: 1.05 mm and 10.5 mm on the Surrey Face Model (262 mm),
#: 0.98 and 9.8 mm on the demo's model (246 mm), near the fixed 1 and 10 model units they replace.
#: With those, a half-face scan of an SFM face (30 components, landmarks) was fitted 0.03 mm
#: (observed half) / 0.07 mm (missing half) off in mm, but 6.3 / 6.3 mm in metres (a noise of 1 m:
#: the prior won, the posed mean shape came out) and 0.40 / 1.77 mm in micrometres (a cut of 10 um).
NOISE_STD_SHARE = 0.004
OUTLIER_SHARE = 0.04
#: A ``noise_std`` above this share of the model's size (26 mm on the SFM) lets the prior
#: decide (the fit returns about the mean shape): it warns (:class:`~torchmorph.errors.UnitsWarning`),
#: as given in other units than the model's (mm for a model in metres).
NOISE_STD_WARN_SHARE = 0.1


def fit_distances(model: PCAModel, noise_std: Optional[float] = None,
                  outlier_threshold: Optional[float] = None) -> tuple[float, float]:
    """``(noise_std, outlier_threshold)`` of a fit of ``model`` in its units: each as given,
    or where None its default share of the model's size (:data:`NOISE_STD_SHARE`,
    :data:`OUTLIER_SHARE`). A given ``noise_std`` above :data:`NOISE_STD_WARN_SHARE` of that
    size warns (:class:`~torchmorph.errors.UnitsWarning`)."""
    size = bounding_box_diagonal(model.mean)
    if noise_std is not None and math.isfinite(noise_std) and noise_std > NOISE_STD_WARN_SHARE * size:
        warnings.warn(f"noise_std {noise_std:g} is {noise_std / size:.2g} times the model's size ({size:.4g}, the "
                      f"diagonal of its mean's bounding box): the prior decides and the fit returns about the mean "
                      f"shape; given in other units than the model's? (its default: {NOISE_STD_SHARE:g} of the size, "
                      f"{NOISE_STD_SHARE * size:.3g})", UnitsWarning, stacklevel=3)
    return (NOISE_STD_SHARE * size if noise_std is None else float(noise_std),
            OUTLIER_SHARE * size if outlier_threshold is None else float(outlier_threshold))


def _check_options(noise_std: float, regularization: float, outlier_threshold: Optional[float] = None,
                   max_normal_angle: Optional[float] = None) -> None:
    """Raise ``ValueError`` for an option no fit can use (a zero noise divides by zero); the
    options left None are not the caller's (``fit_points`` has no threshold nor angle)."""
    rules = [("noise_std", noise_std, math.isfinite(noise_std) and noise_std > 0, "a positive number"),
             ("regularization", regularization, math.isfinite(regularization) and regularization >= 0, "0 or more")]
    if outlier_threshold is not None:
        rules.append(("outlier_threshold", outlier_threshold, outlier_threshold > 0, "positive (inf: no threshold)"))
    if max_normal_angle is not None:
        rules.append(("max_normal_angle", max_normal_angle, 0 < max_normal_angle <= 180, "in (0, 180] degrees"))
    bad = [f"{name} must be {rule}, got {value}" for name, value, ok, rule in rules if not ok]
    if bad:
        raise ValueError("; ".join(bad))


class _GaussNewton:
    """Joint Gauss-Newton steps of a similarity pose and standardised coefficients.

    The state is ``(T, c)``: ``T`` model -> data similarity, ``c`` coefficients. Data points are
    mapped into the model frame (``y = T^-1(data)``); a step moves them by the small similarity
    ``y -> y + s (y - c0) + w x (y - c0) + t`` and the model by ``dc``. Residual rows are
    point-to-plane (1 per point) or point-to-point (3 per point); the coefficients carry the
    Gaussian prior ``regularization * |c|^2`` against rows weighted by ``1 / noise_variance``.
    """

    def __init__(self, model: PCAModel, noise_variance: float, regularization: float, update_pose: bool):
        f64 = torch.float64
        self.Q = (model.components * model.stddev[:, None, None]).to(f64)     # (K, N, 3)
        self.Qv = self.Q.permute(1, 2, 0).contiguous()                       # (N, 3, K): rows gathered per vertex
        self.mean = model.mean.to(f64)
        self.c0 = self.mean.mean(0)                                          # pose steps about the centroid
        self.radius = float((self.mean - self.c0).norm(dim=-1).max())
        self.K, self.s2, self.reg, self.update_pose = model.num_components, noise_variance, regularization, update_pose
        self.rows = []
        self.scale_ratio = 1.0                # current pose scale / the first pose's scale

    def shape(self, c: Tensor) -> Tensor:
        return self.mean + torch.einsum("k,knd->nd", c, self.Q)

    def _add(self, J: Tensor, r: Tensor, weight: float) -> None:
        # Residuals are measured in data units (relative to the first pose's scale): in the
        # model frame alone, growing the pose's scale would shrink every residual and the fit
        # could collapse onto a small patch of a cluttered scan (measured on james). A step's
        # scale change e^-s rescales them too: d(rho r)/ds = rho (dr/ds - r).
        rho = self.scale_ratio
        J = J * rho
        J[:, 0] -= rho * r
        self.rows.append((J, r * rho, weight))

    def plane_rows(self, y: Tensor, p: Tensor, n: Tensor, A: Tensor, weight: float = 1.0) -> Tensor:
        """Rows ``n . (y - p)`` for points ``y`` matched to model points ``p`` (normals ``n``,
        ``A = d p / d c`` ``(M, 3, K)``); returns the residuals (model frame)."""
        v = y - self.c0
        r = (n * (y - p)).sum(-1)
        self._add(torch.cat([(n * v).sum(-1, keepdim=True), torch.linalg.cross(v, n, dim=-1), n,
                             -torch.einsum("md,mdk->mk", n, A)], 1), r, weight)
        return r

    def point_rows(self, y: Tensor, p: Tensor, A: Tensor, weight: float = 1.0) -> Tensor:
        """Rows ``y - p`` (3 per point); returns the residual vectors (model frame)."""
        v = y - self.c0
        eye = torch.eye(3, dtype=v.dtype, device=v.device).expand(v.shape[0], 3, 3)
        self._add(torch.cat([v[:, :, None], -_skew(v), eye, -A], 2).reshape(-1, 7 + self.K),
                  (y - p).reshape(-1), weight)
        return y - p

    def normal_equations(self, c: Tensor):
        """``(H, grad)`` of the collected rows and the prior at ``c`` (the rows are consumed)."""
        J = torch.cat([j for j, _, _ in self.rows])
        r = torch.cat([r for _, r, _ in self.rows])
        w = torch.cat([torch.full_like(r_, float(w_)) for _, r_, w_ in self.rows]) / self.s2
        self.rows = []
        if not self.update_pose:
            J = J[:, 7:]
        K = self.K
        Jw = J * w[:, None]
        H = Jw.T @ J
        grad = Jw.T @ r
        H[-K:, -K:] += self.reg * torch.eye(K, dtype=H.dtype, device=H.device)
        grad[-K:] += self.reg * c
        return H, grad

    def step(self, T: SimilarityTransform, c: Tensor):
        """One Gauss-Newton step of the collected rows; returns ``(T, c, H, max move)`` where
        the move bounds how far any model point went (model units)."""
        H, grad = self.normal_equations(c)
        T, c, move = self.apply(T, c, -torch.linalg.solve(H, grad))
        return T, c, H, move

    def for_another_problem(self) -> "_GaussNewton":
        """A solver for another scan sharing this one's model tensors (own rows and scale)."""
        other = copy.copy(self)
        other.rows, other.scale_ratio = [], 1.0
        return other

    def apply(self, T: SimilarityTransform, c: Tensor, delta: Tensor):
        """The state after the step ``delta`` (pose block first); returns ``(T, c, max move)``."""
        dc = delta[-self.K:]
        move = float(torch.einsum("k,knd->nd", dc, self.Q).norm(dim=-1).max())
        if self.update_pose:
            D = _pose_step(delta[:7], self.c0)
            T = D.inverse().compose(T)                                    # new T^-1 = D o T^-1
            move += float(delta[0].abs() + delta[1:4].norm()) * self.radius + float(delta[4:7].norm())
        return T, c + dc, move

    def stddev(self, H: Tensor, T: SimilarityTransform) -> Tensor:
        """Per-vertex posterior standard deviation ``(N,)`` in data units, pose marginalised."""
        K = self.K
        Sigma = torch.linalg.inv(H)[-K:, -K:]
        Sigma = 0.5 * (Sigma + Sigma.T)
        B = self.Q.reshape(K, -1)
        var = torch.einsum("kd,kj,jd->d", B, Sigma, B).reshape(-1, 3).sum(-1).clamp_min(0)
        return var.sqrt() * float(T.scale[0])


def _landmark_ids(model: PCAModel, model_landmark_ids) -> Tensor:
    ids = model.landmark_ids if model_landmark_ids is None else model_landmark_ids
    return torch.as_tensor(ids, dtype=torch.int64, device=model.mean.device)


def fit_points(model: PCAModel, vertex_ids: Tensor, points: Tensor, *, noise_std: Optional[float] = None,
               regularization: float = 1.0, max_iter: int = 20, tol: float = 1e-6,
               update_pose: bool = True, normals: Optional[Tensor] = None) -> FitResult:
    """Fit ``model`` to known correspondences: model vertex ``vertex_ids[i]`` is at ``points[i]``
    (data coordinates). Joint Gauss-Newton of pose and coefficients on the point-to-point
    residuals with the coefficient prior; the oracle of :func:`fit_scan` (and a landmark fit).

    With ``normals`` (``(M, 3)`` unit normals at ``points``, data frame) the residuals are
    point-to-plane, ``n_i . (T^-1 points[i] - x[vertex_ids[i]])``: only each point's offset along
    the surface normal is observed, as in :func:`fit_scan`, and the model may slide along the
    surface (the start pose still comes from the known correspondences).

    Args:
        vertex_ids: ``(M,)``. points: ``(M, 3)``. noise_std: per-coordinate noise (model units;
            default :data:`NOISE_STD_SHARE` of the model's size, see :func:`fit_distances`).
        tol: stop when a step moves no model point by more than this (model units).
        normals: optional ``(M, 3)``: observe only the normal offsets.

    Returns:
        :class:`FitResult`.
    """
    ids = torch.as_tensor(vertex_ids, dtype=torch.int64, device=model.mean.device)
    if points.shape != (ids.shape[0], 3):
        raise LandmarkError(f"{tuple(points.shape)} points for {ids.shape[0]} vertex ids; expected ({ids.shape[0]}, 3)")
    if ids.shape[0] < 3:
        raise LandmarkError(f"fit_points needs at least 3 corresponding points, got {ids.shape[0]}")
    check_index_range(ids, model.num_vertices, "vertex ids", LandmarkError)
    noise_std, _ = fit_distances(model, noise_std)
    _check_options(noise_std, regularization)
    if normals is not None and normals.shape != points.shape:
        raise LandmarkError(f"{tuple(normals.shape)} normals for {tuple(points.shape)} points")
    dt, f64 = model.mean.dtype, torch.float64
    gn = _GaussNewton(model, noise_std ** 2, regularization, update_pose)
    y_data = points.to(f64)
    if update_pose:
        T = procrustes(gn.mean[ids][None], y_data[None])
    else:
        T = SimilarityTransform.identity(dtype=f64, device=gn.mean.device)
    c = torch.zeros(gn.K, dtype=f64, device=gn.mean.device)
    A = gn.Qv[ids]
    history, converged = [], False
    s_init = float(T.scale[0])
    for it in range(max_iter):
        x = gn.shape(c)
        gn.scale_ratio = float(T.scale[0]) / s_init
        y = T.inverse().apply(y_data[None])[0]
        if normals is None:
            res = gn.point_rows(y, x[ids], A).square().sum(-1)
        else:                                   # data-frame normals into the model frame: n R
            n = normals.to(f64) @ T.rotation[0].to(f64)
            res = gn.plane_rows(y, x[ids], n, A).square()
        T, c, H, move = gn.step(T, c)
        history.append({"iteration": it, "rms": float(res.mean().sqrt()), "max_step": move})
        if move < tol:
            converged = True
            break
    x = gn.shape(c)
    return FitResult(c.to(dt), T.to(dt), T.apply(x[None])[0].to(dt), gn.stddev(H, T).to(dt), converged, history)


def fit_scan(model: PCAModel, scan: Mesh, landmarks: Union[None, Landmarks, Tensor] = None,
             model_landmark_ids: Optional[Tensor] = None, *, max_iter: int = 30, noise_std: Optional[float] = None,
             outlier_threshold: Optional[float] = None, regularization: float = 1.0, max_normal_angle: float = 60.0,
             num_samples: int = NUM_SAMPLES, tol: float = 1e-3, landmark_weight: float = LANDMARK_WEIGHT,
             point_weight: float = 0.0, update_pose: bool = True, initial_pose: Optional[SimilarityTransform] = None,
             seed: int = 0) -> FitResult:
    """Fit ``model`` to ``scan``: pose and shape, robust to partial scans and outliers.

    Each iteration pairs every sampled scan point with its closest point on the current model
    surface (so a partial scan constrains only what it covers), rejects pairs beyond
    ``outlier_threshold``, on the model's boundary or with incompatible normals, and takes one
    Gauss-Newton step of the joint pose (similarity) and coefficients on the point-to-plane
    residuals ``n . (T^-1 s - x(c))`` (plus landmark and optional point-to-point terms) with
    the Gaussian prior on the coefficients. Point-to-plane lets the surfaces slide along each
    other, which plain closest-point alternation cannot, so it converges in a few iterations
    where alternation creeps (an in-span scan: 0.0002 mm after 8 iterations, against 0.5 mm
    after 30 alternations).

    Args:
        model: the shape model (model units, e.g. mm).
        scan: the scan (its own coordinates).
        landmarks: optional ``(L, 3)`` scan landmarks for the pose initialisation (and as extra
            observations), matching ``model_landmark_ids`` (default: the model's landmarks;
            named :class:`~torchmorph.structures.Landmarks` are then matched to the model's
            names, and may hold more). Without them the scan may lie in any pose, and :func:`~torchmorph.align.coarse_align`
            (trimmed ICP, scan points paired with the model's, and the model's with the scan's
            where the scan does not fit within the model)
            finds it: measured on 9 SFM faces, complete, blob-occluded and single-view scans
            27/27, half faces 18/18 (17/18 without the retry of :data:`RETRY_POSES`) and lower
            faces 9/9 (pass landmarks where a wrong pose would cost much). A whole head with
            hair and neck works too: james.obj (raw and cleaned) against the SFM, in 8 random
            poses each, lands 1.1-2.3 mm (mean) from its fit with 21 control landmarks (with
            the reverse search pruned after 10 iterations, as before
            :data:`~torchmorph.align.coarse.REVERSE_PRUNE_AFTER`, the face was found in 8 of 16).
        max_iter: iteration cap. tol: stop when an iteration lowers the RMS point-to-plane
            residual by less than this fraction and its step moves no model point by more than
            :data:`SETTLED_STEP` of the model's radius (both it and the iteration before on all
            the samples, see :data:`EARLY_FRACTION`).
        noise_std: observation noise (model units) of a sampled scan point along the normal: set
            it to the model's mismatch with such scans, not only the scanner's noise. Default
            :data:`NOISE_STD_SHARE` of the model's size (1.05 mm on the SFM; see :func:`fit_distances`).
            Measured on
            the partial-scan experiment (mm): 0.3 for a model from true correspondences (it spans
            a held-out face to ~0.2 mm), 3 for one from the pipeline's ~1.7 mm correspondences,
            4 for those SFM-trained models fitted to the real scan james.
        outlier_threshold: reject matches farther than this (model units; default
            :data:`OUTLIER_SHARE` of the model's size, 10.5 mm on the SFM).
        regularization: prior precision multiplier (1: the Bayesian posterior).
        max_normal_angle: reject matches whose normals differ by more (degrees), once the scan's
            orientation agrees with the model's (a scan wound the other way is read reversed).
        num_samples: scan points used per iteration.
        landmark_weight: weight of each landmark observation relative to a surface point.
        point_weight: weight of the point-to-point term (0: point-to-plane only).
        update_pose: refine the similarity transform jointly with the coefficients.
        initial_pose: a model -> scan :class:`~torchmorph.align.SimilarityTransform` (batch 1)
            to start from instead of the landmarks' or the coarse alignment's, e.g. a previous
            fit's ``transform``, or ``coarse_align(model.mean, scan.vertices, subset="data")``
            for scans known to show no more than the model (the default search runs the
            reverse one too where the scan does not fit within the model). Landmarks, when
            given, still count as observations.

    Returns:
        :class:`FitResult`; ``reconstruction_stddev`` comes from the coefficients' posterior
        covariance with the pose marginalised.

    Raises:
        MeshError: model without faces, or too few matches;
        LandmarkError: landmark count mismatch.
    """
    return fit_scans(model, [scan], None if landmarks is None else [landmarks], [model_landmark_ids],
                     max_iter=max_iter, noise_std=noise_std, outlier_threshold=outlier_threshold,
                     regularization=regularization, max_normal_angle=max_normal_angle, num_samples=num_samples, tol=tol,
                     landmark_weight=landmark_weight, point_weight=point_weight, update_pose=update_pose,
                     initial_poses=None if initial_pose is None else [initial_pose], seed=seed)[0]


@dataclass
class _Problem:
    """The state of one scan in :func:`fit_scans`."""

    gn: _GaussNewton
    S: Tensor
    Sn: Optional[Tensor]
    lm: Optional[tuple]
    T: SimilarityTransform
    c: Tensor
    s_init: float
    history: list = field(default_factory=list)
    H: Optional[Tensor] = None
    prev: Optional[float] = None
    sliding: bool = True
    done: bool = False
    converged: bool = False
    last_rms: Optional[float] = None            # the last iteration's on all the samples
    retries: list = field(default_factory=list)  # further coarse poses (no landmarks, no given pose)
    start: int = 0                              # which of the coarse poses this fit started from
    step_scale: float = 1.0                     # the share of the Gauss-Newton step taken (STEP_SCALES)
    rms_before: Optional[tuple] = None          # (sliding, RMS residual) of the iteration before


def fit_scans(model: PCAModel, scans: Sequence[Mesh], landmarks: Optional[Sequence] = None,
              model_landmark_ids=None, *, max_iter: int = 30, noise_std: Optional[float] = None,
              outlier_threshold: Optional[float] = None,
              regularization: float = 1.0, max_normal_angle: float = 60.0, num_samples: int = NUM_SAMPLES,
              tol: float = 1e-3, landmark_weight: float = LANDMARK_WEIGHT, point_weight: float = 0.0,
              update_pose: bool = True, initial_poses: Optional[Sequence] = None, seed: int = 0) -> list:
    """:func:`fit_scan` of many scans in lockstep: each iteration queries every unfinished scan
    against its own model shape, then solves all their Gauss-Newton systems as one batch (on the
    model's device). Each scan stops on its own; every result equals fitting that scan alone.
    Scans posed by the landmark-free search whose fit has not converged by ``max_iter`` are
    fitted again, together, from the search's next pose (see :data:`RETRY_POSES`).

    Args:
        scans: the scans. landmarks: None, or one entry per scan (``(L_i, 3)`` or None).
        model_landmark_ids: one id tensor for all scans, or one per scan (partial scans keep
            different landmarks); default the model's landmarks.
        initial_poses: None, or one entry per scan (a model -> scan similarity, or None).
        Other arguments as :func:`fit_scan`; ``seed`` seeds scan ``i``'s sampling as ``seed + i``.

    Returns:
        a list of :class:`FitResult`, one per scan.

    Raises:
        MeshError: a model without faces, or too few matches (naming the scan);
        LandmarkError: landmark count mismatch (naming the scan); DegenerateError: coincident
        or collinear landmarks (naming the scan); ValueError: ``max_iter < 1``, ``noise_std`` not
        positive, a negative ``regularization``, ``outlier_threshold`` not positive or
        ``max_normal_angle`` outside (0, 180].
    """
    if model.faces.numel() == 0:
        raise MeshError("fit_scan needs a model with faces (closest points on its surface)")
    if max_iter < 1:
        raise ValueError(f"max_iter must be at least 1, got {max_iter}")
    noise_std, outlier_threshold = fit_distances(model, noise_std, outlier_threshold)
    _check_options(noise_std, regularization, outlier_threshold, max_normal_angle)
    if landmarks is not None and len(landmarks) != len(scans):
        raise LandmarkError(f"{len(scans)} scans but {len(landmarks)} landmark sets")
    if initial_poses is not None and len(initial_poses) != len(scans):
        raise ValueError(f"{len(scans)} scans but {len(initial_poses)} initial poses")
    # one id set per scan: a list/tuple of id tensors (or None); a flat list of ints is one set for all
    per_scan_ids = isinstance(model_landmark_ids, (list, tuple)) and len(model_landmark_ids) > 0 and all(
        i is None or (isinstance(i, Tensor) and i.ndim == 1) or isinstance(i, (list, tuple)) for i in model_landmark_ids)
    if per_scan_ids and len(model_landmark_ids) != len(scans):
        raise LandmarkError(f"{len(scans)} scans but {len(model_landmark_ids)} model landmark id sets")
    dt, f64 = model.mean.dtype, torch.float64
    proto = _GaussNewton(model, noise_std ** 2, regularization, update_pose)
    boundary = boundary_edges(model.faces, model.num_vertices)          # one topology, many shapes
    run = dict(outlier_threshold=outlier_threshold, cos_max=math.cos(math.radians(max_normal_angle)),
               point_weight=point_weight, landmark_weight=landmark_weight)
    name = (lambda i: "") if len(scans) == 1 else (lambda i: f"scan {i}: ")  # noqa: E731
    # the model mean's normals, for the scans posed by the landmark-free search (no landmarks, no pose)
    searched = [(landmarks is None or landmarks[i] is None) and (initial_poses is None or initial_poses[i] is None)
                for i in range(len(scans))]
    mean_normals = compute_vertex_normals(model.mean.to(f64), model.faces) if any(searched) else None
    model_sign = orientation_sign(model.mean.to(f64), model.faces)    # a scan wound the other way: normals flipped
    probs = []
    for i, scan in enumerate(scans):
        lm_i = None if landmarks is None else landmarks[i]
        ids_i = model_landmark_ids[i] if per_scan_ids else model_landmark_ids
        if isinstance(lm_i, Landmarks) and ids_i is None:
            lm_i = lm_i.matched_to(model.landmark_names, f"{name(i)}the scan's landmarks do not name the model's: ")
        try:
            with prefixed_warnings(name(i), LandmarkWarning):
                probs.append(_problem(model, proto, scan, lm_i, ids_i, mean_normals, model_sign, num_samples,
                                      seed + i, None if initial_poses is None else initial_poses[i]))
        except (MeshError, LandmarkError, NonFiniteError, DegenerateError) as e:
            raise type(e)(f"{name(i)}{e}") from e
    _run_lockstep(probs, max_iter, model, boundary, run, tol, name)
    while True:                     # unconverged landmark-free fits: again from the next coarse pose
        again = {i: _restarted(p) for i, p in enumerate(probs) if not p.converged and p.retries}
        if not again:
            break
        _run_lockstep(list(again.values()), max_iter, model, boundary, run, tol, name, index=list(again))
        for i, q in again.items():
            p = probs[i]
            if q.converged and q.last_rms is not None and (p.last_rms is None or q.last_rms < RETRY_GAIN * p.last_rms):
                probs[i] = q
            else:
                p.retries = q.retries               # the first fit stands; the next pose, if any
    out = []
    for p in probs:
        x = p.gn.shape(p.c)
        out.append(FitResult(p.c.to(dt), p.T.to(dt), p.T.apply(x[None])[0].to(dt), p.gn.stddev(p.H, p.T).to(dt),
                             p.converged, p.history))
    return out


def _problem(model: PCAModel, proto: "_GaussNewton", scan: Mesh, lm_i, ids_i, mean_normals: Optional[Tensor],
             model_sign: float, num_samples: int, seed: int, pose: Optional[SimilarityTransform] = None) -> "_Problem":
    """One scan's fitting problem: its initial pose (``pose`` where given; landmarks are then
    still checked), its surface samples (seeded by ``seed``) with normals in the model's
    orientation, its landmarks."""
    dev, f64 = model.mean.device, torch.float64
    # the scan's surface: vertices in faces only (a cropped scan may keep unreferenced ones)
    used = torch.unique(scan.faces.reshape(-1)) if scan.num_faces else \
        torch.arange(scan.num_vertices, device=scan.vertices.device)
    normals = None
    if scan.num_faces:
        normals = compute_vertex_normals(scan.vertices.to(f64), scan.faces)
        normals = normals * (model_sign * orientation_sign(scan.vertices.to(f64), scan.faces))
    retries = []                                       # further coarse poses: searched, no pose given
    if pose is None or lm_i is not None:               # landmarks: cheap, and their checks still apply
        T = _initial_pose(model, scan, lm_i, ids_i, used, normals, mean_normals).to(f64)   # (a Mesh has vertices)
        T, retries = T[0], [T[j] for j in range(1, T.batch_size)]
    if pose is not None:
        if pose.batch_size != 1:
            raise ValueError(f"initial_pose must be one similarity (batch 1), got batch {pose.batch_size}")
        T = pose.to(f64).to(dev)
    g = torch.Generator().manual_seed(seed)
    sel = used.cpu()[torch.randperm(used.numel(), generator=g)[:num_samples]].to(scan.vertices.device)
    S = scan.vertices.to(f64)[sel].to(dev)
    Sn = normals[sel].to(dev) if normals is not None else None
    lm = None
    if lm_i is not None:
        lm = (_landmark_ids(model, ids_i), (lm_i.points if isinstance(lm_i, Landmarks) else lm_i).to(f64).to(dev))
    return _Problem(proto.for_another_problem(), S, Sn, lm, T, torch.zeros(proto.K, dtype=f64, device=dev),
                    float(T.scale[0]), retries=retries)


def _restarted(p: _Problem) -> _Problem:
    """``p``'s scan from its next coarse pose: its samples, a fresh solver, the mean shape."""
    T = p.retries[0]
    return _Problem(p.gn.for_another_problem(), p.S, p.Sn, p.lm, T, torch.zeros_like(p.c), float(T.scale[0]),
                    retries=p.retries[1:], start=p.start + 1)


def _run_lockstep(probs: list, max_iter: int, model: PCAModel, boundary, run: dict, tol: float, name,
                  index: Optional[list] = None) -> None:
    """Iterate the problems ``probs`` in lockstep until each is done or ``max_iter``; ``index``:
    their scans' numbers (for errors; default ``0, 1, ...``)."""
    index = list(range(len(probs))) if index is None else index
    for it in range(max_iter):
        active = [(i, p) for i, p in zip(index, probs) if not p.done]
        if not active:
            break
        _lockstep_iteration(active, it, model, boundary, run, tol, name)


def _lockstep_iteration(active: list, it: int, model: PCAModel, boundary, run: dict, tol: float, name) -> None:
    """One iteration of the unfinished problems ``active`` (``(scan index, problem)`` pairs):
    each pairs its samples with its model surface, then all Gauss-Newton systems are solved as
    one batch and each problem updates its pose, coefficients, history and convergence."""
    stats = []
    for i, p in active:
        try:
            stats.append(_add_rows(p, model, boundary, **run))
        except MeshError as e:
            raise MeshError(f"{name(i)}{e}") from e
    systems = [p.gn.normal_equations(p.c) for _, p in active]
    H = torch.stack([h for h, _ in systems])
    delta = -torch.linalg.solve(H, torch.stack([gr for _, gr in systems])[..., None])[..., 0]
    for (_, p), H_b, d_b, (rms, matches, mean_d) in zip(active, H, delta, stats):
        # a step after which the residual rose (on the same samples: a sliding fit pairs fewer)
        # overshot: the next steps are shortened (halved, down to STEP_SCALES[0]) until it falls
        # again, then lengthened back (STEP_SCALES[1] times, up to the full step)
        if p.rms_before is not None and p.rms_before[0] == p.sliding and rms > p.rms_before[1]:
            p.step_scale = max(0.5 * p.step_scale, STEP_SCALES[0])
        else:
            p.step_scale = min(STEP_SCALES[1] * p.step_scale, 1.0)
        p.rms_before = (p.sliding, rms)
        p.T, p.c, move = p.gn.apply(p.T, p.c, d_b * p.step_scale)
        move /= p.step_scale                         # the full step's: how far the fit still is from settled
        p.H = H_b
        p.history.append({"iteration": it, "matches": matches, "rms": rms, "mean_distance": mean_d,
                          "max_step": move, "step_scale": p.step_scale, "start": p.start})
        # converged once an iteration no longer lowers the residual: near the optimum a few
        # pairs flip in and out of the rejections and the RMS jitters by a few percent for ever
        # ... unless the step still moves the model far (SETTLED_STEP): the residual rose mid-slide
        settled = move <= SETTLED_STEP * p.gn.radius
        if p.prev is not None and not p.sliding and rms >= (1 - tol) * p.prev - 1e-9 * p.gn.radius and settled:
            p.done = p.converged = True
        p.prev = None if p.sliding else rms          # residuals compared on all the samples only
        p.last_rms = p.last_rms if p.sliding else rms
        p.sliding = not settled


def _add_rows(p: _Problem, model: PCAModel, boundary, *, outlier_threshold: float, cos_max: float,
              point_weight: float, landmark_weight: float) -> tuple:
    """Pair ``p``'s scan samples with its current model surface and add the Gauss-Newton rows;
    returns ``(rms point-to-plane residual, matches, mean match distance)``."""
    dt, f64 = model.mean.dtype, torch.float64
    gn, T = p.gn, p.T
    x = gn.shape(p.c)
    gn.scale_ratio = float(T.scale[0]) / p.s_init
    n = p.S.shape[0] if not p.sliding else max(1000, int(EARLY_FRACTION * p.S.shape[0]))
    Sm = T.inverse().apply(p.S[:n][None])[0]                             # scan samples in the model frame
    sp = SurfaceIndex(x.to(dt), model.faces, boundary=boundary).query(Sm.to(dt), max_distance=outlier_threshold,
                                                                      exact=False)
    ok = (sp.distances <= outlier_threshold) & ~sp.on_boundary
    fid = sp.face_index
    if p.Sn is not None:
        xn = compute_vertex_normals(x, model.faces)
        vn = torch.nn.functional.normalize((sp.barycentric.to(f64)[:, :, None] * xn[model.faces[fid]]).sum(1), dim=-1)
        ok &= (vn * (p.Sn[:n] @ T.rotation[0])).sum(-1) >= cos_max              # scan normals into the model frame
    if int(ok.sum()) < 10:
        raise MeshError(f"fit_scan: only {int(ok.sum())} scan points match the model within "
                        f"{outlier_threshold} units; check the pose/landmarks or the threshold")
    vid, bw, y = model.faces[fid[ok]], sp.barycentric[ok].to(f64), Sm[ok]
    pt = (bw[:, :, None] * x[vid]).sum(1)
    A = torch.einsum("mj,mjdk->mdk", bw, gn.Qv[vid])                       # (M, 3, K) d p / d c
    res = gn.plane_rows(y, pt, compute_face_normals(x, model.faces[fid[ok]]), A)     # the matched triangles' planes
    if point_weight > 0:
        gn.point_rows(y, pt, A, point_weight)
    if p.lm is not None:
        lid, lp = p.lm
        gn.point_rows(T.inverse().apply(lp[None])[0], x[lid], gn.Qv[lid], landmark_weight)
    return float(res.square().mean().sqrt()), int(ok.sum()), float(sp.distances[ok].mean())
