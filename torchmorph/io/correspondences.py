"""Correspondence files: ``.npz`` with the arrays of a
:class:`~torchmorph.correspond.Correspondence` (written atomically)."""
from __future__ import annotations

import numpy as np

from ._atomic import atomic_path


def save_correspondence(path, corr) -> None:
    """Write ``points, valid, distances, face_index, barycentric`` and the global transform
    (``scale, rotation, translation``) of ``corr`` to ``path`` (``.npz``)."""
    arrays = dict(points=corr.points, valid=corr.valid, distances=corr.distances, face_index=corr.face_index,
                  barycentric=corr.barycentric, scale=corr.transform.scale, rotation=corr.transform.rotation,
                  translation=corr.transform.translation)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **{k: v.detach().cpu().numpy() for k, v in arrays.items()})
