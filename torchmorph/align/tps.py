"""3-D thin-plate splines with the paper's cubic kernel.

The spline maps source points ``x`` to ``f(x) = sum_i w_i U(|x - p_i|) + a0 + A x`` and is
fitted on control points ``p_i -> q_i`` by the block system (L control points)::

    [ K + lambda I   P ] [ W ]   [ Q ]        K_ij = U(|p_i - p_j|)      K: (L, L)
    [ P^T            0 ] [ a ] = [ 0 ]        P_i  = [1, p_i]            P: (L, 4)
                                              W: (L, 3) kernel weights, a: (4, 3) affine

Kernels: ``"cubic"`` ``U(r) = r^3`` (the paper's, default) and ``"linear"`` ``U(r) = r`` (the
3-D biharmonic). ``r^3`` is conditionally positive definite of order 2 and ``-r`` of order 1,
so with a linear polynomial the system has a unique solution when the control points are
distinct and not coplanar. The bending energy is ``sigma trace(W^T K W)`` with ``sigma = +1``
(cubic) or ``-1`` (linear), and regularization penalises it: ``lambda`` enters as
``K + sigma lambda I`` (and ``sigma lambda K`` in :func:`fit_tps_smoothing`), so that larger
values always smooth toward an affine map.

Precision: coordinates are centred on the control points' centroid and divided by their
RMS radius before anything else (scans come in mm, m or micrometres); the linear system is
solved in float64; evaluation runs in the caller's dtype, in chunks bounded by a memory
budget.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from .._checks import as_batch, check_finite, check_point_pair, check_points
from ..errors import DegenerateError, LandmarkError, ShapeError

KERNELS = ("cubic", "linear")
#: Default memory budget for the ``(n, L)`` kernel matrix of one evaluation chunk. Small on
#: purpose: a chunk that stays in the CPU cache evaluates ~1.7x faster than one huge matrix
#: (measured: 600,000 points, 23 control points, 0.045 s vs 0.078 s).
DEFAULT_CHUNK_BYTES = 2 * 2**20
#: Sign of each kernel's bending energy ``sigma trace(W^T K W)`` (see the module docstring).
ENERGY_SIGN = {"cubic": 1.0, "linear": -1.0}
#: Minimum number of control points.
MIN_CONTROL_POINTS = 5
#: Relative thresholds (in normalised units) for coincident and coplanar control points.
DUPLICATE_TOL = 1e-7
COPLANAR_TOL = 1e-6


def _kernel(d2: Tensor, kernel: str, inplace: bool) -> Tensor:
    """``U`` as a function of the squared distance ``d2`` (gradient-safe at 0)."""
    if kernel == "cubic":
        if inplace:
            d2.clamp_(min=0)
            return d2.mul_(d2.sqrt())                              # r^2 * r
        return d2.clamp(min=0).pow(1.5)
    if inplace:
        return d2.clamp_(min=0).sqrt_()
    pos = d2 > 0
    return torch.where(pos, d2, torch.ones_like(d2)).sqrt() * pos   # grad 0 at r = 0


def _sq_dist(x: Tensor, p: Tensor) -> Tensor:
    """Squared distances ``(B, n, L)`` between ``x (B, n, 3)`` and ``p (B, L, 3)``."""
    p2 = p.square().sum(-1)[:, None, :]
    x2 = x.square().sum(-1, keepdim=True)
    return torch.baddbmm(p2, x, p.transpose(1, 2), alpha=-2.0).add_(x2) if not (
        x.requires_grad or p.requires_grad) else torch.baddbmm(p2, x, p.transpose(1, 2), alpha=-2.0) + x2


@dataclass
class ThinPlateSpline:
    """A fitted batch of 3-D thin-plate splines (see the module docstring).

    Attributes:
        control_points: ``(B, L, 3)`` source control points ``p`` (original units).
        target_points: ``(B, L, 3)`` their images ``q``.
        weights: ``(B, L, 3)`` kernel weights ``W`` (in normalised source coordinates).
        affine: ``(B, 4, 3)`` affine part ``a`` (rows: constant, x, y, z of normalised coords).
        center: ``(B, 3)`` and ``scale``: ``(B,)`` normalisation ``x' = (x - center) / scale``.
        kernel: ``"cubic"`` or ``"linear"``.
        regularization: the ``lambda`` used in the fit.
        chunk_bytes: memory budget of one evaluation chunk's kernel matrix.
    """

    control_points: Tensor
    target_points: Tensor
    weights: Tensor
    affine: Tensor
    center: Tensor
    scale: Tensor
    kernel: str = "cubic"
    regularization: float = 0.0
    chunk_bytes: int = DEFAULT_CHUNK_BYTES

    @property
    def num_control_points(self) -> int:
        return int(self.control_points.shape[1])

    def __call__(self, points: Tensor) -> Tensor:
        """Evaluate ``f`` at ``points (B, N, 3)`` (or ``(N, 3)`` for ``B == 1``); same shape out."""
        return tps_transform(self, points)

    def jacobian(self, points: Tensor) -> Tensor:
        """Jacobians ``df/dx`` ``(B, N, 3, 3)`` at ``points (B, N, 3)``."""
        return tps_jacobian(self, points)

    def inverse(self) -> "ThinPlateSpline":
        """The spline fitted from the targets back to the sources (the paper's inverse TPS).

        It interpolates ``q_i -> p_i`` but is only an approximate inverse between control points;
        :meth:`invert` computes the exact one.
        """
        return fit_tps(self.target_points, self.control_points, kernel=self.kernel,
                       regularization=self.regularization, chunk_bytes=self.chunk_bytes)

    def invert(self, points: Tensor, **kwargs) -> "TPSInversion":
        """Exact inverse images of ``points`` by Newton's method; see :func:`tps_invert`."""
        return tps_invert(self, points, **kwargs)

    def __getitem__(self, idx) -> "ThinPlateSpline":
        """Select splines from the batch (keeps the batch axis for int indices)."""
        if isinstance(idx, int):
            idx = slice(idx, idx + 1 if idx != -1 else None)
        return ThinPlateSpline(self.control_points[idx], self.target_points[idx], self.weights[idx], self.affine[idx],
                               self.center[idx], self.scale[idx], self.kernel, self.regularization, self.chunk_bytes)

    def to(self, *args, **kwargs) -> "ThinPlateSpline":
        """The same splines with their tensors moved (``Tensor.to`` arguments)."""
        return ThinPlateSpline(*(t.to(*args, **kwargs) for t in (self.control_points, self.target_points, self.weights,
                                                                  self.affine, self.center, self.scale)),
                               self.kernel, self.regularization, self.chunk_bytes)

    def bending_energy(self) -> Tensor:
        """``sigma * trace(W^T K W)`` per spline, ``(B,)``: >= 0, and zero exactly for affine maps.

        ``sigma = +1`` for the cubic kernel (conditionally positive definite) and ``-1`` for the
        linear one (conditionally negative definite), so the energy is the spline's squared
        native-space semi-norm. Computed in normalised source coordinates (comparable across units).
        """
        p = (self.control_points.to(self.weights.dtype) - self.center[:, None]) / self.scale[:, None, None]
        K = _kernel(_sq_dist(p, p), self.kernel, inplace=False)
        return ENERGY_SIGN[self.kernel] * torch.einsum("bli,blm,bmi->b", self.weights, K, self.weights)


def _normalisation(p: Tensor) -> tuple[Tensor, Tensor]:
    center = p.mean(1)                                              # (B, 3)
    scale = (p - center[:, None]).square().sum(-1).mean(-1).sqrt()  # (B,) RMS radius
    return center, scale


def _check_control_points(pn: Tensor, regularization: float) -> None:
    B, L, _ = pn.shape
    sv = torch.linalg.svdvals(pn - pn.mean(1, keepdim=True))        # (B, 3)
    bad = sv[:, 2] <= COPLANAR_TOL * sv[:, 0]
    if bool(bad.any()):
        b = int(torch.nonzero(bad)[0])
        raise DegenerateError(
            f"TPS control points of batch item {b} are coplanar or collinear (singular values "
            f"{sv[b].tolist()}); the affine part is undetermined. Add control points off the plane.")
    if regularization == 0.0:
        d2 = _sq_dist(pn, pn) + torch.eye(L, dtype=pn.dtype, device=pn.device) * 1e30
        m = d2.flatten(1).min(-1)
        if bool((m.values <= DUPLICATE_TOL ** 2).any()):
            b = int(torch.nonzero(m.values <= DUPLICATE_TOL ** 2)[0])
            i, j = divmod(int(m.indices[b]), L)
            raise DegenerateError(
                f"TPS control points {i} and {j} of batch item {b} coincide; remove duplicates or "
                f"fit with regularization > 0")


def interpolation_system(pn: Tensor, kernel: str, regularization: float = 0.0) -> Tensor:
    """The TPS system ``A = [[K + sigma lambda I, P], [P^T, 0]]`` ``(B, L+4, L+4)`` of control
    points ``pn (B, L, 3)`` (normalised units; ``P = [1, pn]``): ``A [w; a] = [q; 0]`` gives the
    kernel weights ``w`` and the affine part ``a`` of the spline through targets ``q``."""
    B, L, _ = pn.shape
    K = _kernel(_sq_dist(pn, pn), kernel, inplace=False)           # (B, L, L)
    if regularization:
        K = K + ENERGY_SIGN[kernel] * regularization * torch.eye(L, dtype=K.dtype, device=K.device)
    P = torch.cat([torch.ones(B, L, 1, dtype=pn.dtype, device=pn.device), pn], -1)  # (B, L, 4)
    zeros = torch.zeros(B, 4, 4, dtype=pn.dtype, device=pn.device)
    return torch.cat([torch.cat([K, P], 2), torch.cat([P.transpose(1, 2), zeros], 2)], 1)


def fit_tps(source: Tensor, target: Tensor, *, kernel: str = "cubic", regularization: float = 0.0,
            chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> ThinPlateSpline:
    """Fit the 3-D thin-plate spline ``f`` with ``f(source_i) ~= target_i``.

    Args:
        source: ``(B, L, 3)`` or ``(L, 3)`` control points ``p``.
        target: same shape, their images ``q``.
        kernel: ``"cubic"`` (``U(r) = r^3``, the paper's) or ``"linear"`` (``U(r) = r``).
        regularization: ``lambda >= 0`` (in normalised units), the weight of the bending energy
            against the residuals: ``K + sigma lambda I`` (``sigma = -1`` for the linear kernel,
            whose ``K`` is negative on the weights' space); 0 interpolates exactly; larger
            values smooth noisy landmarks toward an affine map.
        chunk_bytes: memory budget of the kernel matrix of one evaluation chunk.

    Returns:
        :class:`ThinPlateSpline` (differentiable w.r.t. ``source`` and ``target``).

    Raises:
        ShapeError: shapes differ or are not ``(B, L, 3)``; NonFiniteError: NaN/inf;
        LandmarkError: fewer than 5 control points; DegenerateError: coplanar control points,
        or coincident ones without regularization; ValueError: unknown kernel.
    """
    if kernel not in KERNELS:
        raise ValueError(f"unknown TPS kernel {kernel!r}; expected one of {KERNELS}")
    if regularization < 0:
        raise ValueError(f"regularization must be >= 0, got {regularization}")
    check_point_pair(source, target)
    p, _ = as_batch(source)
    q, _ = as_batch(target)
    B, L, _ = p.shape
    if L < MIN_CONTROL_POINTS:
        raise LandmarkError(f"a 3-D TPS needs at least {MIN_CONTROL_POINTS} control points, got {L}")
    p64, q64 = p.double(), q.double()
    center, scale = _normalisation(p64)
    pn = (p64 - center[:, None]) / scale[:, None, None]
    _check_control_points(pn.detach(), regularization)
    A = interpolation_system(pn, kernel, regularization)           # (B, L+4, L+4)
    rhs = torch.cat([q64, torch.zeros(B, 4, 3, dtype=q64.dtype, device=q64.device)], 1)
    sol = torch.linalg.solve(A, rhs)                                 # (B, L+4, 3)
    dt = source.dtype
    return ThinPlateSpline(p, q, sol[:, :L].to(dt), sol[:, L:].to(dt), center.to(dt), scale.to(dt),
                           kernel, float(regularization), int(chunk_bytes))


def _chunk_rows(spline: ThinPlateSpline, B: int, elem: int) -> int:
    return max(256, spline.chunk_bytes // max(1, B * spline.num_control_points * elem))


def _params(spline: ThinPlateSpline, dtype):
    c, s = spline.center.to(dtype), spline.scale.to(dtype)
    pn = (spline.control_points.to(dtype) - c[:, None]) / s[:, None, None]
    return c, s, pn, spline.weights.to(dtype), spline.affine.to(dtype)


def _prepare(spline: ThinPlateSpline, points: Tensor):
    check_points(points, "points")
    x, single = as_batch(points)
    B = spline.control_points.shape[0]
    if x.shape[0] != B:
        raise ShapeError("points must have the spline's batch size", f"({B}, N, 3)", points.shape)
    return x, single, B


def tps_transform(spline: ThinPlateSpline, points: Tensor) -> Tensor:
    """Evaluate ``f(x) = U(|x' - p'|) W + a0 + x' A`` in chunks of the memory budget.

    Args:
        spline: the fitted spline (batch ``B``).
        points: ``(B, N, 3)`` (or ``(N, 3)`` when ``B == 1``), any floating dtype.

    Returns:
        Warped points, same shape and dtype as ``points``.
    """
    x, single, B = _prepare(spline, points)
    c, s, pn, W, a = _params(spline, x.dtype)
    grad = torch.is_grad_enabled() and (x.requires_grad or W.requires_grad or pn.requires_grad)
    step = _chunk_rows(spline, B, x.element_size())
    outs = []
    for i in range(0, x.shape[1], step):
        xn = (x[:, i:i + step] - c[:, None]) / s[:, None, None]      # (B, n, 3)
        U = _kernel(_sq_dist(xn, pn), spline.kernel, inplace=not grad)  # (B, n, L)
        out = torch.baddbmm(a[:, :1], U, W)                           # U W + a0
        outs.append(torch.baddbmm(out, xn, a[:, 1:]))                 # + x' A
    y = torch.cat(outs, 1) if len(outs) != 1 else outs[0]
    return y[0] if single else y


def tps_jacobian(spline: ThinPlateSpline, points: Tensor) -> Tensor:
    """Jacobians ``J[k, j] = df_k / dx_j`` ``(B, N, 3, 3)`` at ``points (B, N, 3)``.

    With ``g(r) = U'(r) / r`` (``3 r`` cubic, ``1 / r`` linear):
    ``J^T = (sum_i g(r_i) (x' - p_i) W_i^T + A) / scale``.
    """
    x, single, B = _prepare(spline, points)
    c, s, pn, W, a = _params(spline, x.dtype)
    L = pn.shape[1]
    PW = (pn[:, :, :, None] * W[:, :, None, :]).reshape(B, L, 9)     # p_ij W_ik: (B, L, 9)
    step = _chunk_rows(spline, B, x.element_size())
    outs = []
    for i in range(0, x.shape[1], step):
        xn = (x[:, i:i + step] - c[:, None]) / s[:, None, None]
        d2 = _sq_dist(xn, pn).clamp(min=0)
        if spline.kernel == "cubic":
            g = 3.0 * d2.sqrt()
        else:
            pos = d2 > 0
            g = pos / torch.where(pos, d2, torch.ones_like(d2)).sqrt()
        gW = g @ W                                                    # (B, n, 3)
        Jt = xn[..., :, None] * gW[..., None, :] - (g @ PW).reshape(*xn.shape[:2], 3, 3)
        Jt = Jt + a[:, None, 1:]
        outs.append(Jt.transpose(-1, -2) / s[:, None, None, None])
    J = torch.cat(outs, 1)
    return J[0] if single else J


@dataclass
class TPSInversion:
    """Result of :func:`tps_invert`.

    Attributes:
        points: ``(B, N, 3)`` (or ``(N, 3)``) preimages ``x`` with ``f(x) ~= y``.
        residuals: ``(B, N)`` (or ``(N,)``) ``|f(x) - y|``.
        converged: whether every residual fell below the tolerance.
        iterations: Newton iterations run.
        history: max residual after each iteration.
    """

    points: Tensor
    residuals: Tensor
    converged: bool
    iterations: int
    history: list


def tps_invert(spline: ThinPlateSpline, points: Tensor, *, max_iter: int = 20, tol: float = 1e-9,
               initial: Optional[Tensor] = None) -> TPSInversion:
    """Solve ``f(x) = y`` for ``x`` by Newton's method, started from ``spline.inverse()(y)``.

    Runs in float64 internally; the result has the dtype of ``points``.

    Args:
        spline: the spline ``f``.
        points: ``y``, ``(B, N, 3)`` or ``(N, 3)``.
        max_iter: Newton iteration cap.
        tol: stop when ``max |f(x) - y|`` falls below ``tol * spline.scale`` (relative).
        initial: optional starting points (default: the inverse spline's images).

    Returns:
        :class:`TPSInversion`.
    """
    y, single, B = _prepare(spline, points)
    y64 = y.double()
    f = _to_double(spline)
    x = initial.double() if initial is not None else f.inverse()(y64)
    x = x[None] if x.ndim == 2 else x
    lim = tol * f.scale.max()
    history, converged, it = [], False, 0
    r = f(x) - y64
    for it in range(1, max_iter + 1):
        J = f.jacobian(x)
        x = x - torch.linalg.solve(J, r[..., None])[..., 0]
        r = f(x) - y64
        err = float(r.norm(dim=-1).max()) if r.numel() else 0.0
        history.append(err)
        if err < lim:
            converged = True
            break
    res = r.norm(dim=-1)
    xo, ro = x.to(points.dtype), res.to(points.dtype)
    if single:
        xo, ro = xo[0], ro[0]
    return TPSInversion(xo, ro, converged, it, history)


def _to_double(s: ThinPlateSpline) -> ThinPlateSpline:
    return ThinPlateSpline(s.control_points.double(), s.target_points.double(), s.weights.double(),
                           s.affine.double(), s.center.double(), s.scale.double(), s.kernel,
                           s.regularization, s.chunk_bytes)


def fit_tps_smoothing(nodes: Tensor, source: Tensor, target: Tensor, *, weights: Optional[Tensor] = None,
                      kernel: str = "cubic", regularization: float = 1.0,
                      chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> ThinPlateSpline:
    """Least-squares TPS on fixed ``nodes``: many noisy pairs, few kernel centres.

    Minimises ``sum_i w_i |f(x_i) - y_i|^2 + lambda' sigma trace(W^T K W)`` subject to
    ``P_nodes^T W = 0``, with ``f(x) = sum_m W_m U(|x - c_m|) + a0 + A x`` and
    ``lambda' = regularization * sum_i w_i / M``, by the KKT system (``M`` nodes, ``n`` pairs)::

        [ G^T Omega G + sigma lambda' [K 0; 0 0]   C^T ] [theta]   [ G^T Omega Y ]
        [ C                                         0  ] [ mu  ] = [ 0           ]

    with ``G = [U(|x_i - c_m|), 1, x_i]`` ``(n, M + 4)`` and ``C = [P_nodes^T, 0]`` ``(4, M + 4)``.

    Args:
        nodes: ``(B, M, 3)`` kernel centres (``M >= 5``, not coplanar).
        source, target: ``(B, n, 3)`` pairs ``x_i -> y_i``.
        weights: optional ``(B, n)`` non-negative weights.
        kernel: ``"cubic"`` or ``"linear"``.
        regularization: stiffness ``lambda`` (0 = plain least squares; large -> affine).

    Returns:
        :class:`ThinPlateSpline` with ``control_points = nodes`` and ``target_points = f(nodes)``.
    """
    if kernel not in KERNELS:
        raise ValueError(f"unknown TPS kernel {kernel!r}; expected one of {KERNELS}")
    check_points(nodes, "nodes", batched=True)
    check_finite(nodes, "nodes")
    check_point_pair(source, target, batched=True)
    B, M, _ = nodes.shape
    if M < MIN_CONTROL_POINTS:
        raise LandmarkError(f"a 3-D TPS needs at least {MIN_CONTROL_POINTS} nodes, got {M}")
    c64, x64, y64 = nodes.double(), source.double(), target.double()
    center, scale = _normalisation(c64)
    cn = (c64 - center[:, None]) / scale[:, None, None]
    _check_control_points(cn.detach(), 1.0)
    xn = (x64 - center[:, None]) / scale[:, None, None]
    n = xn.shape[1]
    w = torch.ones(B, n, dtype=torch.float64, device=xn.device) if weights is None else weights.double()
    G = torch.cat([_kernel(_sq_dist(xn, cn), kernel, inplace=False),
                   torch.ones(B, n, 1, dtype=xn.dtype, device=xn.device), xn], -1)   # (B, n, M+4)
    Gw = G * w[..., None]
    H = Gw.transpose(1, 2) @ G                                                       # (B, M+4, M+4)
    K = _kernel(_sq_dist(cn, cn), kernel, inplace=False)
    lam = _smoothing_lambda(regularization, w, M)                                    # (B,)
    H[:, :M, :M] = H[:, :M, :M] + ENERGY_SIGN[kernel] * lam[:, None, None] * K     # the bending energy
    C = torch.cat([torch.ones(B, M, 1, dtype=cn.dtype, device=cn.device), cn], -1).transpose(1, 2)  # (B, 4, M)
    C = torch.cat([C, torch.zeros(B, 4, 4, dtype=cn.dtype, device=cn.device)], -1)  # (B, 4, M+4)
    top = torch.cat([H, C.transpose(1, 2)], -1)
    bot = torch.cat([C, torch.zeros(B, 4, 4, dtype=cn.dtype, device=cn.device)], -1)
    rhs = torch.cat([Gw.transpose(1, 2) @ y64, torch.zeros(B, 4, 3, dtype=y64.dtype, device=y64.device)], 1)
    sol = torch.linalg.solve(torch.cat([top, bot], 1), rhs)
    dt = nodes.dtype
    spline = ThinPlateSpline(nodes, nodes, sol[:, :M].to(dt), sol[:, M:M + 4].to(dt), center.to(dt), scale.to(dt),
                             kernel, float(regularization), int(chunk_bytes))
    spline.target_points = spline(nodes)
    return spline


def _smoothing_lambda(regularization: float, weights: Tensor, num_nodes: int) -> Tensor:
    """``lambda' = regularization * sum_i w_i / M`` of :func:`fit_tps_smoothing`, ``(B,)``."""
    return regularization * weights.sum(-1) / num_nodes


def smoothing_objective(spline: ThinPlateSpline, source: Tensor, target: Tensor,
                        weights: Optional[Tensor] = None) -> Tensor:
    """The objective :func:`fit_tps_smoothing` minimises, at ``spline`` (its nodes and
    regularization): ``sum_i w_i |f(x_i) - y_i|^2 + lambda' bending_energy`` per batch item
    ``(B,)``, for pairs ``source -> target`` ``(B, n, 3)`` with optional weights ``(B, n)``."""
    r2 = (spline(source) - target).square().sum(-1).double()
    w = torch.ones_like(r2) if weights is None else weights.double()
    lam = _smoothing_lambda(spline.regularization, w, spline.num_control_points)
    return (w * r2).sum(-1) + lam * spline.bending_energy().double()
