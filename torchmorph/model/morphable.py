"""The morphable model as an ``nn.Module`` decoder.

``x = mean + sum_k c_k * stddev_k * component_k`` with standardised coefficients
``c ~ N(0, I)`` and orthonormal components (``components.reshape(K, -1)`` has orthonormal rows).
Buffers (mean, components, stddev, faces, landmark ids) follow ``.to()``, ``state_dict()`` and
autograd; operations such as :meth:`truncate`, :meth:`marginal` and :meth:`posterior` return
new models.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
from torch import Tensor, nn

from .._checks import check_faces, check_finite, check_index_range, check_points
from ..errors import DegenerateError, LandmarkError, ShapeError
from ..structures import Mesh


class PCAModel(nn.Module):
    """A linear Gaussian shape model (see the module docstring).

    Args:
        mean: ``(N, 3)``.
        components: ``(K, N, 3)`` orthonormal principal directions.
        stddev: ``(K,)`` standard deviations (descending).
        faces: ``(F, 3)`` int64 triangles of the shared topology (may be empty).
        landmark_ids: optional ``(L,)`` vertex ids of named landmarks.
        landmark_names: optional ``L`` names.
    """

    def __init__(self, mean: Tensor, components: Tensor, stddev: Tensor, faces: Optional[Tensor] = None,
                 landmark_ids: Optional[Tensor] = None, landmark_names: Optional[Sequence[str]] = None):
        super().__init__()
        check_points(mean, "mean", batched=False)
        N = mean.shape[0]
        if components.ndim != 3 or components.shape[1:] != (N, 3):
            raise ShapeError("components must be (K, N, 3)", f"(K, {N}, 3)", components.shape)
        if stddev.shape != (components.shape[0],):
            raise ShapeError("stddev must be (K,)", f"({components.shape[0]},)", stddev.shape)
        check_finite(mean, "mean")
        check_finite(components, "components")
        faces = (faces if faces is not None else torch.zeros(0, 3)).to(torch.int64)
        check_faces(faces, N, "model")
        landmark_ids = (landmark_ids if landmark_ids is not None else torch.zeros(0)).to(torch.int64)
        check_index_range(landmark_ids, N, "model landmark ids", LandmarkError)
        if landmark_names is not None and len(landmark_names) != landmark_ids.numel():
            raise LandmarkError(f"{len(landmark_names)} landmark names for {landmark_ids.numel()} landmark ids")
        self.register_buffer("mean", mean)
        self.register_buffer("components", components.to(mean.dtype))
        self.register_buffer("stddev", stddev.to(mean.dtype))
        self.register_buffer("faces", faces)
        self.register_buffer("landmark_ids", landmark_ids)
        self.landmark_names = tuple(landmark_names) if landmark_names is not None else None
        self.fit_report: dict = {}

    # -- sizes ---------------------------------------------------------------------------------
    @property
    def num_vertices(self) -> int:
        return int(self.mean.shape[0])

    @property
    def num_components(self) -> int:
        return int(self.components.shape[0])

    @property
    def variance(self) -> Tensor:
        return self.stddev.square()

    def explained_variance_ratio(self) -> Tensor:
        """``(K,)`` share of the model's total variance carried by each component."""
        v = self.variance
        return v / v.sum()

    # -- decoder -------------------------------------------------------------------------------
    def forward(self, coefficients: Tensor) -> Tensor:
        """Decode standardised coefficients ``(B, K')`` (``K' <= K``; the rest are 0) to ``(B, N, 3)``
        in the model's dtype (coefficients of another are cast, gradients flow through); any
        leading dimensions: ``(K',)`` gives one shape ``(N, 3)``."""
        if coefficients.ndim == 0:
            raise ShapeError("coefficients must be (..., K')", "(B, K')", coefficients.shape)
        k = coefficients.shape[-1]
        if k > self.num_components:
            raise ShapeError("too many coefficients", f"(B, <= {self.num_components})", coefficients.shape)
        c = coefficients.to(self.mean.dtype)                          # shapes come in the model's dtype
        return self.mean + torch.einsum("...k,knd->...nd", c * self.stddev[:k], self.components[:k])

    decode = forward

    def encode(self, points: Tensor, mask: Optional[Tensor] = None, weights: Optional[Tensor] = None,
               noise_variance: float = 0.0) -> Tensor:
        """Least-squares coefficients ``(B, K)`` of shapes ``points`` ``(B, N, 3)``.

        Minimises ``sum_n w_n |decode(c)_n - x_n|^2 + noise_variance * |c|^2`` (the second term:
        the MAP estimate under ``c ~ N(0, I)``). ``mask`` ``(B, N)`` bool or ``weights`` ``(B, N)``
        restrict it to observed vertices (the points of unobserved ones may be NaN); with neither
        and no noise it is a plain projection.

        Raises:
            ShapeError: ``points``, ``mask`` or ``weights`` of the wrong shape. NonFiniteError: a
            point that counts (non-zero weight) is NaN or inf. DegenerateError: without noise,
            the observed vertices of a shape do not determine all ``K`` coefficients.
        """
        check_points(points, "points", batched=True)
        if points.shape[1] != self.num_vertices:
            raise ShapeError("points must have the model's vertices", f"(B, {self.num_vertices}, 3)", points.shape)
        for name, m in (("mask", mask), ("weights", weights)):
            if m is not None and tuple(m.shape) != tuple(points.shape[:2]):
                raise ShapeError(f"{name} must be (B, N)", f"{tuple(points.shape[:2])}", m.shape)
        w = None if mask is None and weights is None else (mask if weights is None else weights).to(points.dtype)
        check_finite(points if w is None else torch.where(w[..., None] != 0, points, 0.0), "points")
        d = points - self.mean
        Q = self.components * self.stddev[:, None, None]                     # (K, N, 3) scaled basis
        if mask is None and weights is None:
            if noise_variance == 0.0:
                return torch.einsum("bnd,knd->bk", d, self.components) / self.stddev
            w = torch.ones(points.shape[:2], dtype=points.dtype, device=points.device)
        else:
            d = torch.nan_to_num(d) * w[..., None]
        G = torch.einsum("knd,bn,jnd->bkj", Q, w, Q).double()                 # (B, K, K)
        G = G + noise_variance * torch.eye(self.num_components, dtype=G.dtype, device=G.device)
        rhs = torch.einsum("knd,bnd->bk", Q, d).double()
        if noise_variance == 0.0:
            # rank-deficient where the observed vertices are too few (a full mask never is)
            L, info = torch.linalg.cholesky_ex(G)
            cond = torch.diagonal(L, dim1=-2, dim2=-1).square()
            bad = (info > 0) | (cond.min(-1).values <= 1e-12 * cond.max(-1).values)
            if bool(bad.any()):
                items = torch.nonzero(bad).reshape(-1).tolist()
                raise DegenerateError(f"the observed vertices of shape(s) {items[:10]} (of {len(bad)}) do not "
                                      f"determine all {self.num_components} coefficients; pass noise_variance > 0 "
                                      f"for the MAP estimate under the prior")
        return torch.linalg.solve(G, rhs[..., None])[..., 0].to(points.dtype)

    def project(self, points: Tensor, mask: Optional[Tensor] = None, noise_variance: float = 0.0) -> Tensor:
        """The model's reconstruction ``(B, N, 3)`` of ``points`` (see :meth:`encode`)."""
        return self.forward(self.encode(points, mask=mask, noise_variance=noise_variance))

    def sample(self, n: int, generator: Optional[torch.Generator] = None) -> Tensor:
        """``n`` random shapes ``(n, N, 3)``."""
        if not isinstance(n, int) or n < 0:
            raise ValueError(f"n must be an integer of at least 0, got {n!r}")
        c = torch.randn(n, self.num_components, generator=generator, dtype=self.mean.dtype)
        return self.forward(c.to(self.mean.device))

    def log_prob(self, coefficients: Tensor) -> Tensor:
        """Log density ``(B,)`` of standardised coefficients ``(B, K')`` under ``N(0, I)``."""
        k = coefficients.shape[-1]
        return -0.5 * coefficients.square().sum(-1) - 0.5 * k * math.log(2 * math.pi)

    # -- new models ----------------------------------------------------------------------------
    def truncate(self, k: int) -> "PCAModel":
        """The model with its first ``k`` components."""
        if not 1 <= k <= self.num_components:
            raise ValueError(f"k must be in [1, {self.num_components}], got {k}")
        return self._like(self.mean, self.components[:k], self.stddev[:k], self.faces, self.landmark_ids)

    def marginal(self, vertex_ids: Tensor) -> "PCAModel":
        """The model of vertices ``vertex_ids`` ``(M,)`` alone (faces kept where all corners are)."""
        ids = torch.as_tensor(vertex_ids, dtype=torch.int64, device=self.mean.device)
        check_index_range(ids, self.num_vertices, "vertex ids", ShapeError)
        B = (self.components[:, ids] * self.stddev[:, None, None]).double()     # (K, M, 3)
        comps, sd = _orthonormal_basis(B)
        remap = torch.full((self.num_vertices,), -1, dtype=torch.int64, device=ids.device)
        remap[ids] = torch.arange(len(ids), device=ids.device)
        f = remap[self.faces] if self.faces.numel() else self.faces
        f = f[(f >= 0).all(1)] if f.numel() else f
        lm = remap[self.landmark_ids] if self.landmark_ids.numel() else self.landmark_ids
        keep = lm >= 0
        names = None if self.landmark_names is None else tuple(n for n, k in zip(self.landmark_names, keep) if k)
        return PCAModel(self.mean[ids], comps.to(self.mean.dtype), sd.to(self.mean.dtype), f, lm[keep], names)

    def posterior(self, vertex_ids: Tensor, points: Tensor, noise_variance: float) -> "PCAModel":
        """Gaussian conditioning on observed positions of vertices ``vertex_ids``.

        With ``Q = (stddev * components)[:, ids]`` ``(K, 3M)`` and observations ``y`` ``(M, 3)``:
        ``Sigma = (I + Q Q^T / s^2)^-1``, ``mu = Sigma Q (y - mean_ids) / s^2``; the posterior shape
        is ``mean + (stddev * components)^T mu`` with covariance ``B^T Sigma B``, returned as a
        new :class:`PCAModel` with orthonormal components. Solved in float64.

        Args:
            vertex_ids: ``(M,)`` observed vertices. points: ``(M, 3)`` their positions.
            noise_variance: ``s^2 > 0`` observation noise variance (units^2).
        """
        if noise_variance <= 0:
            raise ValueError("noise_variance must be > 0 (use a small value for near-exact observations)")
        ids = torch.as_tensor(vertex_ids, dtype=torch.int64, device=self.mean.device)
        check_index_range(ids, self.num_vertices, "vertex ids", ShapeError)
        check_points(points, "points", batched=False)
        if points.shape[0] != ids.shape[0]:
            raise ShapeError("one point per observed vertex", f"({ids.shape[0]}, 3)", points.shape)
        check_finite(points, "points")
        K = self.num_components
        sd = self.stddev.double()
        Q = (self.components[:, ids].double() * sd[:, None, None]).reshape(K, -1)   # (K, 3M)
        r = (points.double() - self.mean[ids].double()).reshape(-1)
        A = torch.eye(K, dtype=torch.float64, device=Q.device) + Q @ Q.T / noise_variance
        Sigma = torch.linalg.inv(A)
        Sigma = 0.5 * (Sigma + Sigma.T)
        mu = Sigma @ (Q @ r) / noise_variance                                       # (K,)
        mean = self.mean.double() + torch.einsum("k,knd->nd", mu * sd, self.components.double())
        # covariance B^T Sigma B with B = diag(sd) Phi: re-diagonalise M = Sigma^1/2 diag(sd)
        evals, U = torch.linalg.eigh(Sigma)
        M = (U * evals.clamp_min(0).sqrt()).T * sd                                  # (K, K): Sigma^1/2 diag(sd)
        P, S, Vh = torch.linalg.svd(M)
        comps = torch.einsum("kj,jnd->knd", Vh, self.components.double())
        dt = self.mean.dtype
        post = self._like(mean.to(dt), comps.to(dt), S.to(dt), self.faces, self.landmark_ids)
        post.fit_report = {"posterior_mean_coefficients": mu.tolist()}
        return post

    def with_landmarks(self, landmark_ids: Tensor, landmark_names: Optional[Sequence[str]] = None) -> "PCAModel":
        """The same model with other landmarks: vertex ids ``(L,)`` and optional names (a model
        file without them, such as a Basel Face Model's, given the landmarks of its mean)."""
        m = PCAModel(self.mean, self.components, self.stddev, self.faces,
                     torch.as_tensor(landmark_ids, dtype=torch.int64, device=self.mean.device), landmark_names)
        m.fit_report, m.metadata = self.fit_report, getattr(self, "metadata", {})
        return m

    def _like(self, mean, components, stddev, faces, landmark_ids) -> "PCAModel":
        return PCAModel(mean, components, stddev, faces, landmark_ids, self.landmark_names)

    # -- conveniences --------------------------------------------------------------------------
    def mesh(self, vertices: Optional[Tensor] = None) -> Mesh:
        """The mean (or ``vertices (N, 3)``) as a :class:`Mesh`."""
        return Mesh((self.mean if vertices is None else vertices).detach(), self.faces)

    def extra_repr(self) -> str:
        return f"vertices={self.num_vertices}, components={self.num_components}, faces={self.faces.shape[0]}"


def _orthonormal_basis(B: Tensor) -> tuple[Tensor, Tensor]:
    """Orthonormal components and stddev of the Gaussian with scaled basis ``B`` ``(K, M, 3)``."""
    K = B.shape[0]
    flat = B.reshape(K, -1)
    U, S, Vh = torch.linalg.svd(flat, full_matrices=False)                     # flat = U S Vh
    return Vh.reshape(-1, *B.shape[1:]), S
