"""Model files: ``.pt`` holding tensors and a versioned metadata dict, loaded with
``torch.load(weights_only=True)`` so that a model file can never run code; written atomically."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..errors import MissingFileError, ModelFileError
from ._atomic import atomic_path

FORMAT = "torchmorph.PCAModel"
VERSION = 1


def save_model(path, model, metadata: dict | None = None) -> None:
    """Write a :class:`~torchmorph.model.PCAModel` to ``path`` (``.pt``) atomically.

    ``metadata`` (JSON-like: str, numbers, lists, dicts) is stored beside the tensors.
    """
    path = Path(path)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    payload = {"format": FORMAT, "version": VERSION, "state": state,
               "landmark_names": list(model.landmark_names) if model.landmark_names else None,
               "fit_report": _plain(model.fit_report), "metadata": _plain(metadata or {})}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def _plain(obj):
    """Keep only what ``weights_only`` loading accepts (no numpy scalars, no tensors inside)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, (np.generic,)):
        return obj.item()
    if isinstance(obj, torch.Tensor):
        return obj.tolist()
    return obj


def load_model(path, map_location=None):
    """Read a model written by :func:`save_model`.

    Raises:
        MissingFileError: no such file. ModelFileError: not a torchmorph model, an unknown
        version, corrupt, or holding anything but tensors and plain data (e.g. a pickle payload).
    """
    from ..model import PCAModel

    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "model file")
    import zipfile

    if not zipfile.is_zipfile(path):                # torch.save writes a zip archive
        raise ModelFileError(path, "not a torchmorph model file (not a PyTorch archive: corrupt, truncated or "
                                   "another format)")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        # not echoing PyTorch's advice to load with weights_only=False: that runs the file's code
        raise ModelFileError(path, f"refused: holds more than tensors and plain data, or is corrupt "
                                   f"({type(e).__name__})") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ModelFileError(path, "not a torchmorph model file")
    if payload.get("version") != VERSION:
        raise ModelFileError(path, f"unsupported model file version {payload.get('version')!r} (expected {VERSION})")
    st = payload["state"]
    try:
        model = PCAModel(st["mean"], st["components"], st["stddev"], st["faces"], st["landmark_ids"],
                         payload.get("landmark_names"))
    except (KeyError, ValueError) as e:
        raise ModelFileError(path, f"corrupt model ({e})") from e
    model.fit_report = payload.get("fit_report") or {}
    model.metadata = payload.get("metadata") or {}
    return model


def load_sfm_model(path):
    """The Surrey Face Model ``.npz`` as a :class:`~torchmorph.model.PCAModel` (stddev =
    sqrt(eigenvalues); landmarks: the iBUG-68 rows it defines, named ``ibug_<row>``)."""
    from ..data.sfm import load_sfm

    return load_sfm(path).model()


def export_meshes(folder, model, n_samples: int = 0, seed: int = 0, ext: str = ".ply") -> list:
    """Write the model's mean and ``n_samples`` random shapes as meshes; returns the paths."""
    from .meshes import save_mesh

    folder = Path(folder)
    paths = [folder / f"mean{ext}"]
    save_mesh(paths[0], model.mesh())
    g = torch.Generator().manual_seed(seed)
    for i, x in enumerate(model.sample(n_samples, generator=g) if n_samples else []):
        p = folder / f"sample_{i:03d}{ext}"
        save_mesh(p, model.mesh(x))
        paths.append(p)
    return paths
