"""Loader and sampler for the Surrey Face Model (shape only, 3448 vertices).

The model is free for NON-COMMERCIAL use only (see the data folder's README); it is read from
the data folder, never shipped. Coefficients are standardised:
``x = mean + sum_k c_k sqrt(eigenvalue_k) component_k`` with ``c ~ N(0, I)``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from torch import Tensor

from ..errors import FileFormatError, MissingFileError
from ..structures import Landmarks, Mesh

#: 23 control points as 0-based iBUG-68 rows: jaw ends near the ears and chin, brows, nose,
#: eye corners and lids, mouth corners and lip midpoints.
IBUG_CONTROL_23 = (0, 8, 16, 17, 21, 22, 26, 27, 30, 31, 35, 36, 37, 39, 41, 42, 44, 45, 46, 48, 51, 54, 57)
#: iBUG rows the SFM leaves undefined but that the control set needs: eos's model contour
#: vertex at about the height of iBUG 1 / 17 (near the ears) stands in for them.
_SFM_CONTOUR_STANDIN = {0: ("contour_right", 2), 16: ("contour_left", 2)}


@dataclass
class SurreyFaceModel:
    """The SFM shape model as tensors.

    Attributes:
        mean: ``(N, 3)`` mm. components: ``(K, N, 3)`` orthonormal. eigenvalues: ``(K,)`` mm^2.
        faces: ``(F, 3)``. landmarks_ibug68: ``(68,)`` vertex ids, -1 where undefined.
        contour_right, contour_left: ``(17,)`` eos contour vertex ids.
    """

    mean: Tensor
    components: Tensor
    eigenvalues: Tensor
    faces: Tensor
    landmarks_ibug68: Tensor
    contour_right: Tensor
    contour_left: Tensor
    raw: dict

    @property
    def stddev(self) -> Tensor:
        return self.eigenvalues.sqrt()

    def model(self):
        """The shape model as a :class:`~torchmorph.model.PCAModel` (with its 50 landmarks)."""
        from ..model import PCAModel

        rows = torch.nonzero(self.landmarks_ibug68 >= 0).reshape(-1)
        return PCAModel(self.mean, self.components, self.stddev, self.faces, self.landmarks_ibug68[rows],
                        [f"ibug_{int(r)}" for r in rows])

    def decode(self, coefficients: Tensor) -> Tensor:
        """Shapes ``(B, N, 3)`` from standardised coefficients ``(B, K')``, ``K' <= K``."""
        return self.model()(coefficients.to(self.mean.dtype))

    def sample(self, n: int, seed: Optional[int] = None, n_components: Optional[int] = None) -> Tensor:
        """``n`` random faces ``(n, N, 3)`` with ``c ~ N(0, I)`` (reproducible by ``seed``)."""
        g = torch.Generator().manual_seed(seed) if seed is not None else None
        k = n_components or self.components.shape[0]
        return self.decode(torch.randn(n, k, generator=g, dtype=self.mean.dtype))

    def control_vertex_ids(self) -> Tensor:
        """Vertex ids ``(23,)`` of :data:`IBUG_CONTROL_23` (contour stand-ins for rows 0 and 16)."""
        ids = []
        for r in IBUG_CONTROL_23:
            if r in _SFM_CONTOUR_STANDIN:
                key, i = _SFM_CONTOUR_STANDIN[r]
                ids.append(int(getattr(self, key)[i]))
            else:
                ids.append(int(self.landmarks_ibug68[r]))
        return torch.tensor(ids)

    def control_landmarks(self, vertices: Optional[Tensor] = None) -> Landmarks:
        """The 23 control landmarks on ``vertices`` ``(N, 3)`` (default: the mean)."""
        v = self.mean if vertices is None else vertices
        ids = self.control_vertex_ids()
        return Landmarks(v[ids], tuple(f"ibug_{r}" for r in IBUG_CONTROL_23), ids)

    def mesh(self, vertices: Optional[Tensor] = None) -> Mesh:
        return Mesh(self.mean if vertices is None else vertices, self.faces)


def load_sfm(path) -> SurreyFaceModel:
    """Read ``sfm_shape_3448.npz`` (as converted in the data folder).

    Raises:
        MissingFileError, FileFormatError: missing file or keys.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "Surrey Face Model file")
    try:
        d = dict(np.load(path, allow_pickle=False))
    except Exception as e:
        raise FileFormatError(path, f"cannot read as .npz ({type(e).__name__}: {e})") from e
    need = ("mean", "components", "eigenvalues", "triangles", "landmarks_ibug68", "contour_right", "contour_left")
    missing = [k for k in need if k not in d]
    if missing:
        raise FileFormatError(path, f"missing arrays {missing}")
    t = {k: torch.from_numpy(np.ascontiguousarray(d[k])) for k in need}
    return SurreyFaceModel(t["mean"].float(), t["components"].float(), t["eigenvalues"].float(),
                           t["triangles"].long(), t["landmarks_ibug68"].long(), t["contour_right"].long(),
                           t["contour_left"].long(), d)
