"""Statismo / scalismo model files (``.h5``): the format of the Basel Face Model 2017 and 2019,
of scalismo and of statismo, read and written with h5py (``pip install 'torchmorph[h5]'``; an optional
dependency, asked for only when such a file is read or written).

The layout, as scalismo's ``StatismoIO`` reads and writes it (format 0.9; 0.8 and 1.x are read
too), under a model path (``/``, or ``/shape`` in the Basel Face Models, which also hold
``/color`` and ``/expression`` models):

* ``model/mean`` ``(3N,)``: the mean shape, the points' coordinates one point after another;
* ``model/pcaBasis`` ``(3N, K)``: orthonormal columns (format 0.8: scaled by
  ``sqrt(pcaVariance)``), ``model/pcaVariance`` ``(K,)``, ``model/noiseVariance`` ``(1,)``;
* ``representer``, attributes ``name`` and ``datasetType`` (``POLYGON_MESH`` or ``POINT_SET``):
  ``points`` ``(3, N)`` (the reference shape; the model's points are ``mean``, not these) and
  ``cells`` ``(3, F)``;
* ``/version/majorVersion``, ``/version/minorVersion``.

A shape is ``mean + pcaBasis @ (sqrt(pcaVariance) * c)`` for standardised coefficients ``c``:
:class:`~torchmorph.model.PCAModel`'s ``mean``, ``components`` (``pcaBasis``'s columns as
``(K, N, 3)``) and ``stddev``. torchmorph keeps the model's landmarks under ``torchmorph/``
(which the other readers ignore). Representers that embed a VTK file (``vtkPolyDataRepresenter``,
older statismo files) are not read.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from ..errors import MissingFileError, ModelFileError
from ._atomic import atomic_path
from .models import _model, _plain

#: The file extensions read and written as statismo files.
STATISMO_EXTENSIONS = (".h5", ".hdf5")
#: Tolerance on the unit length of ``pcaBasis``'s columns (float32 files hold them to ~1e-6).
UNIT_TOLERANCE = 1e-3


def _h5py(path: Path, doing: str):
    try:
        import h5py
    except ImportError as e:
        raise ModelFileError(path, f"{doing} statismo .h5 model files needs h5py: pip install 'torchmorph[h5]' "
                                   f"(or pip install h5py)") from e
    return h5py


def save_statismo(path, model, metadata: dict | None = None) -> None:
    """Write ``model`` as a statismo 0.9 file (as scalismo writes one: float32 arrays, so a
    float64 model comes back in float32), atomically; the landmarks and ``metadata`` (JSON)
    under ``torchmorph/``."""
    path = Path(path)
    h5py = _h5py(path, "writing")
    mean = model.mean.detach().cpu().float().numpy()              # the file's dtype: no float64 copy
    comps = model.components.detach().cpu().float().numpy()
    N, K = mean.shape[0], comps.shape[0]
    faces = model.faces.detach().cpu().numpy()
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f["model/mean"] = mean.reshape(-1)
            f["model/pcaBasis"] = np.ascontiguousarray(comps.reshape(K, 3 * N).T)
            f["model/pcaVariance"] = (model.stddev.detach().cpu().double().numpy() ** 2).astype(np.float32)
            f["model/noiseVariance"] = np.zeros(1, dtype=np.float32)
            rep = f.create_group("representer")
            rep.attrs["name"] = "itkStandardMeshRepresenter"
            rep.attrs["datasetType"] = "POLYGON_MESH" if faces.size else "POINT_SET"
            rep["points"] = np.ascontiguousarray(mean.T)
            if faces.size:
                rep["cells"] = faces.T.astype(np.int32)
            f["version/majorVersion"] = np.int32(0)
            f["version/minorVersion"] = np.int32(9)
            f["modelinfo/build-time"] = "torchmorph"
            f["torchmorph/landmark_ids"] = model.landmark_ids.detach().cpu().numpy()
            f.create_dataset("torchmorph/landmark_names", data=np.array([str(n) for n in model.landmark_names or ()],
                                                                        dtype=object), dtype=h5py.string_dtype())
            f["torchmorph/info"] = json.dumps({"fit_report": _plain(model.fit_report), "metadata": _plain(metadata or {})})


def _model_path(f, path: Path, model_path: str | None) -> str:
    """The group holding ``model/`` and ``representer/``: ``model_path``, else ``/`` or ``/shape``."""
    tried = [model_path] if model_path is not None else ["/", "/shape"]
    for p in tried:
        p = "/" + p.strip("/")
        if f.get(f"{p.rstrip('/')}/model/mean") is not None:
            return p.rstrip("/")
    groups = sorted(k for k in f.keys())
    raise ModelFileError(path, f"no statismo model at {' or '.join(repr(p) for p in tried)} (no model/mean there; "
                               f"the file's top-level groups: {groups})")


def load_statismo(path, model_path: str | None = None):
    """A statismo / scalismo ``.h5`` file as a :class:`~torchmorph.model.PCAModel` (see the
    module docstring): the shape model of a Basel Face Model 2017 / 2019 file (at ``/shape``), a
    scalismo model (at ``/``), or one :func:`save_statismo` wrote (landmarks kept).

    Args:
        model_path: the group that holds ``model/`` and ``representer/`` (default ``/``, else
            ``/shape``).

    Raises:
        MissingFileError: no such file. ModelFileError: h5py missing, not an HDF5 file, no
        model there, arrays missing or of inconsistent sizes, a basis that is not orthonormal,
        an unsupported representer or version.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "model file")
    h5py = _h5py(path, "reading")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ModelFileError(path, f"cannot read as HDF5 (corrupt, truncated or another format: {e})") from e
    with f:
        d = _read(f, path, _model_path(f, path, model_path))
    model = _model(path, _tensors(path, d), d["names"] or None, d["info"])
    model.metadata = {**(model.metadata or {}), "statismo": {"model_path": d["root"] or "/", "version": d["version"],
                                                           "representer": d["representer"],
                                                           "noise_variance": d["noise"]}}
    return model


def _read(f, path: Path, root: str) -> dict:
    """The arrays of the model at ``root`` (and torchmorph's landmarks and info at ``/``)."""
    need = [f"{root}/{k}" for k in ("model/mean", "model/pcaBasis", "model/pcaVariance", "representer")]
    missing = [k for k in need if f.get(k) is None]
    if missing:
        raise ModelFileError(path, f"not a statismo model (missing {missing})")
    rep = f[f"{root}/representer"]
    name = _text(rep.attrs.get("name", ""))
    if name in ("vtkPolyDataRepresenter", "itkMeshRepresenter") or "points" not in rep:
        raise ModelFileError(path, f"its representer ({name or 'unnamed'}) embeds a VTK file or has no points: "
                                   f"only the standard representers (points and cells) are read")
    d = {"root": root, "representer": name,
         "version": [_version(f, f"version/{k}", path) for k in ("majorVersion", "minorVersion")],
         "mean": _array(f, f"{root}/model/mean", path, np.float32).reshape(-1),
         "basis_t": _transposed(f, f"{root}/model/pcaBasis", path),
         "var": _array(f, f"{root}/model/pcaVariance", path).reshape(-1),
         "cells": _array(f, f"{root}/representer/cells", path, np.int64) if "cells" in rep else np.zeros((3, 0), np.int64)}
    noise = _array(f, f"{root}/model/noiseVariance", path).reshape(-1) \
        if f.get(f"{root}/model/noiseVariance") is not None else np.zeros(0)
    d["noise"] = float(noise[0]) if noise.size else None
    extra = f.get("torchmorph") if root == "" else None          # save_statismo's landmarks and info
    try:
        d["ids"] = np.asarray(extra["landmark_ids"], np.int64) if extra is not None else np.zeros(0, np.int64)
        d["names"] = [_text(n) for n in extra["landmark_names"]] if extra is not None else []
        d["info"] = json.loads(_text(extra["info"][()])) if extra is not None and "info" in extra else {}
    except (KeyError, TypeError, ValueError, OSError) as e:
        raise ModelFileError(path, f"corrupt torchmorph/ group (landmarks or info: {type(e).__name__}: {e})") from e
    return d


def _tensors(path: Path, d: dict) -> dict:
    """:class:`~torchmorph.model.PCAModel`'s tensors from :func:`_read`'s arrays, checked: 3
    values per point, a ``(3N, K)`` basis of unit columns (0.8's divided by ``sqrt(variance)``),
    ``(3, F)`` cells (``(F, 3)`` taken too), finite non-negative variances."""
    mean, basis_t, var, cells = d["mean"], d["basis_t"], d["var"], d["cells"]
    major, minor = d["version"]
    if mean.size % 3:
        raise ModelFileError(path, f"model/mean holds {mean.size} values, not 3 per point")
    N, K = mean.size // 3, var.size
    if basis_t.shape[::-1] != (3 * N, K):
        raise ModelFileError(path, f"model/pcaBasis is {basis_t.shape[::-1]}, expected (3N, K) = {(3 * N, K)} for "
                                   f"{N} points and {K} variances")
    if cells.ndim == 2 and cells.shape[0] != 3 and cells.shape[1] == 3:
        cells = cells.T                         # (F, 3), as some exporters write them
    if cells.ndim != 2 or cells.shape[0] != 3:
        raise ModelFileError(path, f"representer/cells is {cells.shape}, expected (3, F) triangles")
    if (major, minor) == (0, 8):                # old statismo: the basis holds U sqrt(lambda)
        basis_t /= np.where(var > 1e-16, np.sqrt(np.clip(var, 0, None)), 1.0).astype(np.float32)[:, None]
    elif not (major == 1 or (major, minor) == (0, 9) or major is None):
        raise ModelFileError(path, f"unsupported statismo version {major}.{minor} (read: 0.8, 0.9, 1.x)")
    norms = np.sqrt(np.einsum("ij,ij->i", basis_t, basis_t))    # no (K, 3N) temporary
    if K and not np.all(np.abs(norms - 1) <= UNIT_TOLERANCE):
        worst = float(norms[np.argmax(np.abs(norms - 1))])
        raise ModelFileError(path, f"model/pcaBasis's columns are not unit length (one is {worst:.4g}): not an "
                                   f"orthonormal basis of format {major}.{minor}")
    if np.any(var < 0) or not np.all(np.isfinite(var)):
        raise ModelFileError(path, "model/pcaVariance holds negative or non-finite variances")
    return {"mean": torch.from_numpy(mean.reshape(N, 3)),
            "components": torch.from_numpy(basis_t.reshape(K, N, 3)),
            "stddev": torch.from_numpy(np.sqrt(var)).float(), "faces": torch.from_numpy(np.ascontiguousarray(cells.T)),
            "landmark_ids": torch.from_numpy(d["ids"])}


def _array(f, key: str, path: Path, dtype=np.float64) -> np.ndarray:
    """Dataset ``key`` as an array of ``dtype``, or an error naming it."""
    try:
        return np.asarray(f[key], dtype)
    except (TypeError, ValueError, OSError) as e:
        raise ModelFileError(path, f"{key} is not an array of numbers ({type(e).__name__}: {e})") from e


def _transposed(f, key: str, path: Path, rows: int = 1 << 14) -> np.ndarray:
    """2-D dataset ``key`` ``(R, C)`` transposed, as a contiguous float32 ``(C, R)`` array: read
    ``rows`` rows at a time, so that a Basel-size basis is held once, not also untransposed."""
    d = f[key]
    if not hasattr(d, "shape") or len(d.shape) != 2:
        return _array(f, key, path, np.float32).T               # its error, or a shape _tensors names
    out = np.empty(d.shape[::-1], np.float32)
    try:
        for i in range(0, d.shape[0], rows):
            out[:, i:i + rows] = np.asarray(d[i:i + rows], np.float32).T
    except (TypeError, ValueError, OSError) as e:
        raise ModelFileError(path, f"{key} is not an array of numbers ({type(e).__name__}: {e})") from e
    return out


def _version(f, key: str, path: Path):
    """The integer at ``key``, None where the file has none."""
    if f.get(key) is None:
        return None
    v = _array(f, key, path).reshape(-1)
    if v.size != 1 or not np.isfinite(v[0]) or v[0] != int(v[0]):
        raise ModelFileError(path, f"{key} must be one integer, got {v.tolist()[:4]}")
    return int(v[0])


def _text(x) -> str:
    return x.decode() if isinstance(x, (bytes, bytearray)) else str(x)
