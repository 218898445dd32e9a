"""Validation helpers used at the public boundary (see kornia's ``core/check.py``)."""
from __future__ import annotations

import warnings
from contextlib import contextmanager
from typing import Optional, Sequence

import torch
from torch import Tensor

from .errors import DegenerateError, LandmarkError, MeshError, NonFiniteError, ShapeError


def check_points(x: Tensor, name: str, *, batched: Optional[bool] = None, dim: int = 3) -> Tensor:
    """Check that ``x`` is a floating tensor of points ``(B, N, dim)`` or ``(N, dim)``.

    Args:
        x: the tensor.
        name: its name in error messages.
        batched: True requires ``(B, N, dim)``, False requires ``(N, dim)``, None accepts both.
        dim: size of the last axis.

    Returns:
        ``x`` unchanged.

    Raises:
        ShapeError: wrong number of axes or wrong last axis; TypeError: not a float tensor.
    """
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {x.dtype}")
    ok_ndim = {True: (3,), False: (2,), None: (2, 3)}[batched]
    expected = {True: f"(B, N, {dim})", False: f"(N, {dim})", None: f"(B, N, {dim}) or (N, {dim})"}[batched]
    if x.ndim not in ok_ndim or x.shape[-1] != dim:
        raise ShapeError(f"{name} has the wrong shape", expected, x.shape)
    return x


def check_finite(x: Tensor, name: str) -> Tensor:
    """Raise :class:`NonFiniteError` if ``x`` holds NaN or inf, naming how many and where."""
    if not (x.is_floating_point() or x.is_complex()) or bool(torch.isfinite(x.detach().sum())):
        return x                                # a finite sum has no NaN or inf: no mask allocated
    bad = ~torch.isfinite(x)
    if bool(bad.any()):                         # else the sum overflowed
        n = int(bad.sum())
        first = [int(i) for i in torch.nonzero(bad)[0].tolist()]
        raise NonFiniteError(f"{name} contains {n} NaN/inf value(s), first at index {tuple(first)}")
    return x


def check_index_range(index: Tensor, size: int, what: str, error=MeshError) -> None:
    """Raise ``error`` (a :class:`MeshError` by default) where an entry of ``index`` lies
    outside ``[0, size)``; ``what`` names the indices in the message."""
    if index.numel():
        lo, hi = int(index.min()), int(index.max())
        if lo < 0 or hi >= size:
            raise error(f"{what} must lie in [0, {size - 1}], found range [{lo}, {hi}]")


def check_faces(faces: Tensor, num_vertices: int, name: str = "mesh") -> None:
    """Raise :class:`ShapeError` unless ``faces`` is ``(F, 3)``, and :class:`MeshError` where
    an index lies outside ``[0, num_vertices)``; ``name`` (whose faces) starts the messages."""
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ShapeError(f"{name} faces must be triangles", "(F, 3)", faces.shape)
    check_index_range(faces, num_vertices, f"{name} face indices")


def check_same_shape(a: Tensor, b: Tensor, names: Sequence[str]) -> None:
    """Raise :class:`ShapeError` unless ``a`` and ``b`` have the same shape."""
    if a.shape != b.shape:
        raise ShapeError(f"{names[0]} and {names[1]} must have the same shape",
                         tuple(a.shape), b.shape)


def check_point_pair(source: Tensor, target: Tensor, *, batched: Optional[bool] = None) -> None:
    """``source`` and ``target``: float point tensors of one shape, finite (see :func:`check_points`)."""
    check_points(source, "source", batched=batched)
    check_points(target, "target", batched=batched)
    check_same_shape(source, target, ("source", "target"))
    check_finite(source, "source")
    check_finite(target, "target")


def as_batch(x: Tensor) -> tuple[Tensor, bool]:
    """Return ``(x[None] if x is (N, 3) else x, was_unbatched)``."""
    if x.ndim == 2:
        return x.unsqueeze(0), True
    return x, False


def check_spread(points: Tensor, name: str, rel_tol: float = 1e-6) -> None:
    """Raise :class:`DegenerateError` when ``points`` ``(L, 3)`` coincide or lie on a line (a
    similarity between such landmark sets is undetermined)."""
    c = points.detach().double() - points.detach().double().mean(0)
    sv = torch.linalg.svdvals(c) if c.shape[0] >= 2 else torch.zeros(3, dtype=torch.float64)
    if float(sv[0]) <= 1e-12 * max(1.0, float(points.detach().double().abs().max())):
        raise DegenerateError(f"{name}: all {points.shape[0]} points coincide; the pose is undetermined")
    if float(sv[1]) <= rel_tol * float(sv[0]):
        raise DegenerateError(f"{name}: the {points.shape[0]} points lie on a line; the rotation about it is "
                              "undetermined")


#: Two landmarked meshes whose landmarks' extent, relative to their own mesh's, differs by more
#: than this factor: one set is in other units than its mesh (metres on a scan in millimetres:
#: 1000; inches: 25.4). Legitimate pairs stay inside it: against the SFM mean with its 23 control
#: points, a half of it 1.15, its lower half 1.36, james's head 0.67 (measured); face landmarks on
#: a whole body about 8 (estimated: a 0.05 m RMS radius on a 1.9 m diagonal). Centimetres against
#: millimetres (10) are not told from those.
LANDMARK_EXTENT_RATIO = 20.0


def bounding_box_diagonal(points: Tensor) -> float:
    """Length of the diagonal of the axis-aligned bounding box of ``points`` ``(N, 3)`` (in
    their units and dtype): the size that relative thresholds and defaults are shares of."""
    p = points.detach()
    return float(torch.linalg.vector_norm(p.max(0).values - p.min(0).values))


def _relative_extent(points: Tensor, vertices: Tensor) -> float:
    """RMS radius of ``points`` over the bounding-box diagonal of ``vertices``."""
    p = points.detach().double()
    diag = bounding_box_diagonal(vertices.double())
    return float((p - p.mean(0)).pow(2).sum(-1).mean().sqrt()) / max(diag, 1e-300)


def check_landmark_extent(points: Tensor, vertices: Tensor, name: str, other_points: Tensor,
                          other_vertices: Tensor, other_name: str) -> None:
    """Raise :class:`LandmarkError` when landmarks ``points`` span a share of their mesh
    (``vertices``) that differs from the share ``other_points`` span of ``other_vertices`` by
    more than :data:`LANDMARK_EXTENT_RATIO`: landmarks in other units than their mesh, which a
    similarity alignment would turn into a scan 1000 times the other's size, matching nothing."""
    r, r0 = _relative_extent(points, vertices), _relative_extent(other_points, other_vertices)
    q = r / max(r0, 1e-300)
    if not 1.0 / LANDMARK_EXTENT_RATIO <= q <= LANDMARK_EXTENT_RATIO:
        raise LandmarkError(f"{name} span {r:.3g} of their mesh's size (RMS radius over bounding-box diagonal), "
                            f"{other_name} {r0:.3g} of theirs: {q:.3g} times as much; landmarks in other units "
                            f"than their mesh (metres against millimetres), or of another mesh?")


def available_device(name: str) -> torch.device:
    """The torch device ``name`` names, where this machine has it.

    Raises:
        ValueError: not a device name, CUDA that is not available, or a CUDA index beyond the
            machine's devices (the message does not repeat ``name``).
    """
    try:
        device = torch.device(name)
    except RuntimeError as e:
        raise ValueError(str(e)) from e
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"CUDA is not available here (torch {torch.__version__})")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise ValueError(f"this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device


@contextmanager
def caught_warnings(category):
    """Collect the warnings of ``category`` raised inside the block into the list it yields
    (available once the block ends); the others pass through as they were raised."""
    caught_here: list = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", category)
        yield caught_here
    for w in caught:
        if issubclass(w.category, category):
            caught_here.append(w)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno, source=w.source)


@contextmanager
def prefixed_warnings(prefix: str, category, stacklevel: int = 4):
    """Warnings of ``category`` raised inside the block, raised again with ``prefix`` before
    their message (e.g. ``"scan 3: "``: which item of a batch); nothing changes for ``""``."""
    if not prefix:
        yield
        return
    with caught_warnings(category) as caught:
        yield
    for w in caught:
        warnings.warn(f"{prefix}{w.message}", w.category, stacklevel=stacklevel)
