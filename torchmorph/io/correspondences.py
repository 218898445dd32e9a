"""Result files: ``.npz`` with the arrays of a
:class:`~torchmorph.correspond.Correspondence` or a :class:`~torchmorph.fit.FitResult`
(written atomically)."""
from __future__ import annotations

import numpy as np
import torch

from ._atomic import atomic_path


def _save_npz(path, arrays: dict) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **{k: v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else np.asarray(v)
                           for k, v in arrays.items()})


def save_correspondence(path, corr) -> None:
    """Write ``points, valid, distances, face_index, barycentric``, the global transform
    (``scale, rotation, translation``) and each landmark's residual after it
    (``landmark_residuals``, reference units; empty where not recorded) of ``corr`` to ``path``
    (``.npz``)."""
    res = np.asarray(corr.diagnostics.get("landmark_residuals", []), dtype=np.float64)
    _save_npz(path, dict(points=corr.points, valid=corr.valid, distances=corr.distances, face_index=corr.face_index,
                         barycentric=corr.barycentric, scale=corr.transform.scale, rotation=corr.transform.rotation,
                         translation=corr.transform.translation, landmark_residuals=res))


def save_fit(path, result) -> None:
    """Write a :class:`~torchmorph.fit.FitResult` to ``path`` (``.npz``): ``coefficients``,
    ``reconstruction``, ``reconstruction_stddev``, ``converged`` and the model -> scan transform
    (``scale, rotation, translation``)."""
    T = result.transform
    _save_npz(path, dict(coefficients=result.coefficients, reconstruction=result.reconstruction,
                         reconstruction_stddev=result.reconstruction_stddev, converged=bool(result.converged),
                         scale=T.scale, rotation=T.rotation, translation=T.translation))
