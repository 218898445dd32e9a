"""The one similarity-transform type: ``y = s * x @ R.T + t`` (points are rows)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .._checks import as_batch, check_points


@dataclass
class SimilarityTransform:
    """A batch of similarity transforms ``y = s * x @ R.T + t``.

    Attributes:
        scale: ``(B,)``.
        rotation: ``(B, 3, 3)`` (orthogonal; det +1 unless a reflection was allowed).
        translation: ``(B, 3)``.
    """

    scale: Tensor
    rotation: Tensor
    translation: Tensor

    @classmethod
    def identity(cls, batch: int = 1, dtype=torch.float32, device=None) -> "SimilarityTransform":
        eye = torch.eye(3, dtype=dtype, device=device).expand(batch, 3, 3).clone()
        return cls(torch.ones(batch, dtype=dtype, device=device), eye,
                   torch.zeros(batch, 3, dtype=dtype, device=device))

    @property
    def batch_size(self) -> int:
        return int(self.scale.shape[0])

    def apply(self, points: Tensor) -> Tensor:
        """Transform ``points`` ``(B, N, 3)`` (or ``(N, 3)`` when ``B == 1``); keeps their dtype."""
        check_points(points, "points")
        x, single = as_batch(points)
        s, R, t = (a.to(x.dtype) for a in (self.scale, self.rotation, self.translation))
        y = s[:, None, None] * (x @ R.transpose(-1, -2)) + t[:, None, :]
        return y[0] if single else y

    __call__ = apply

    def inverse(self) -> "SimilarityTransform":
        """``x = (1/s) * (y - t) @ R`` as a transform."""
        R_inv = self.rotation.transpose(-1, -2)
        s_inv = 1.0 / self.scale
        t_inv = -s_inv[:, None] * (self.translation[:, None, :] @ self.rotation)[:, 0]
        return SimilarityTransform(s_inv, R_inv, t_inv)

    def compose(self, other: "SimilarityTransform") -> "SimilarityTransform":
        """The transform that applies ``self`` first, then ``other``: ``other(self(x))``."""
        s = self.scale * other.scale
        R = other.rotation @ self.rotation
        t = other.scale[:, None] * (self.translation[:, None, :] @ other.rotation.transpose(-1, -2))[:, 0] \
            + other.translation
        return SimilarityTransform(s, R, t)

    def to_matrix(self) -> Tensor:
        """Homogeneous ``(B, 4, 4)`` matrices acting on column vectors."""
        B = self.batch_size
        M = torch.zeros(B, 4, 4, dtype=self.rotation.dtype, device=self.rotation.device)
        M[:, :3, :3] = self.scale[:, None, None] * self.rotation
        M[:, :3, 3] = self.translation
        M[:, 3, 3] = 1
        return M

    def __getitem__(self, idx) -> "SimilarityTransform":
        """Select transforms from the batch (keeps the batch axis for int indices)."""
        if isinstance(idx, int):
            idx = slice(idx, idx + 1 if idx != -1 else None)
        return SimilarityTransform(self.scale[idx], self.rotation[idx], self.translation[idx])

    def to(self, *args, **kwargs) -> "SimilarityTransform":
        return SimilarityTransform(self.scale.to(*args, **kwargs), self.rotation.to(*args, **kwargs),
                                   self.translation.to(*args, **kwargs))

    def rotation_angle_degrees(self) -> Tensor:
        """Rotation angle of each transform, ``(B,)`` in degrees."""
        tr = self.rotation.diagonal(dim1=-2, dim2=-1).sum(-1)
        return torch.rad2deg(torch.arccos(((tr - 1) / 2).clamp(-1, 1)))
