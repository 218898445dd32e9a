"""Model files, written atomically, never able to run code when read:

* ``.pt``: tensors and a versioned metadata dict, loaded with ``torch.load(weights_only=True)``
  once its records match their CRC-32s;
* ``.h5`` / ``.hdf5``: statismo's format (scalismo, the Basel Face Models; :mod:`.statismo`,
  with h5py);
* ``.npz``: the same as plain NumPy arrays (read with ``allow_pickle=False``), for code that does
  not use torch: ``mean (N, 3)``, ``components (K, N, 3)`` (orthonormal rows), ``stddev (K,)``,
  ``eigenvalues (K,)`` (``stddev ** 2``, the Surrey / Basel models' name), ``faces (F, 3)``,
  ``landmark_ids (L,)``, ``landmark_names (L,)`` (empty where unnamed), ``format``, ``version``
  and ``info`` (JSON: fit report and metadata). A shape is
  ``mean + sum_k c_k * stddev_k * components_k`` for standardised coefficients ``c``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from ..errors import FileFormatError, MissingFileError, ModelFileError, TorchmorphError
from ._atomic import atomic_path

FORMAT = "torchmorph.PCAModel"
VERSION = 1


#: The arrays of a model's ``.npz`` (besides ``format``, ``version`` and ``info``).
NPZ_ARRAYS = ("mean", "components", "stddev", "eigenvalues", "faces", "landmark_ids", "landmark_names")


def save_model(path, model, metadata: dict | None = None) -> None:
    """Write a :class:`~torchmorph.model.PCAModel` to ``path`` atomically: ``.npz`` as plain
    NumPy arrays (see the module docstring), ``.h5`` / ``.hdf5`` as a statismo file that
    scalismo reads (:func:`~torchmorph.io.statismo.save_statismo`, needs h5py), any other name
    (``.pt``) in torch's format.

    ``metadata`` (JSON-like: str, numbers, lists, dicts) is stored beside the tensors.
    """
    from .statismo import STATISMO_EXTENSIONS, save_statismo

    path = Path(path)
    names = list(model.landmark_names) if model.landmark_names else None
    if path.suffix.lower() in STATISMO_EXTENSIONS:
        save_statismo(path, model, metadata)
        return
    if path.suffix.lower() == ".npz":
        arrays = {k: getattr(model, k).detach().cpu().numpy() for k in ("mean", "components", "stddev", "faces",
                                                                        "landmark_ids")}
        arrays.update(eigenvalues=arrays["stddev"] ** 2, landmark_names=np.array(names or [], dtype=str),
                      format=np.array(FORMAT), version=np.array(VERSION),
                      info=np.array(json.dumps({"fit_report": _plain(model.fit_report),
                                                "metadata": _plain(metadata or {})})))
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)
        return
    # a view (a truncated model's components) is cloned: torch.save writes a tensor's whole storage
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    state = {k: v if v.untyped_storage().nbytes() == v.numel() * v.element_size() else v.clone()
             for k, v in state.items()}
    payload = {"format": FORMAT, "version": VERSION, "state": state, "landmark_names": names,
               "fit_report": _plain(model.fit_report), "metadata": _plain(metadata or {})}
    # through a file object the archive's folder is "archive/", not the temporary file's name: the
    # same model writes the same bytes
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        torch.save(payload, f)


def _plain(obj):
    """``obj`` as plain data, what JSON and ``weights_only`` loading take: tensors and arrays as
    (nested) lists, numpy scalars as numbers, anything else but None, bool, int, float, str as text."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, (torch.Tensor, np.ndarray)):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    return str(obj)


def load_model(path, map_location=None):
    """Read a model written by :func:`save_model` (``.pt``, ``.npz``, or a statismo ``.h5``:
    :func:`~torchmorph.io.statismo.load_statismo`, which reads any statismo shape model).

    Raises:
        MissingFileError: no such file. ModelFileError: not a torchmorph model, an unknown
        version, corrupt, or holding anything but tensors and plain data (e.g. a pickle payload).
    """
    from .statismo import STATISMO_EXTENSIONS, load_statismo

    path = Path(path)
    if path.is_dir():
        raise ModelFileError(path, "is a folder, not a model file")
    if not path.is_file():
        raise MissingFileError(path, "model file")
    if path.suffix.lower() in (".npz", *STATISMO_EXTENSIONS):
        model = load_statismo(path) if path.suffix.lower() in STATISMO_EXTENSIONS else _load_npz(path)
        return model if map_location is None else model.to(map_location)
    import zipfile

    if not zipfile.is_zipfile(path):                # torch.save writes a zip archive
        raise ModelFileError(path, "not a torchmorph model file (not a PyTorch archive: corrupt, truncated or "
                                   "another format)")
    _check_archive(path)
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
    return _model(path, payload["state"], payload.get("landmark_names"), payload)


def _model(path: Path, st: dict, names, info: dict):
    """A :class:`~torchmorph.model.PCAModel` from a file's tensors ``st``, names and info."""
    from ..model import PCAModel

    try:
        model = PCAModel(st["mean"], st["components"], st["stddev"], st["faces"], st["landmark_ids"], names)
    except (KeyError, ValueError, TorchmorphError) as e:
        raise ModelFileError(path, f"corrupt model ({type(e).__name__}: {e})") from e
    model.fit_report = info.get("fit_report") or {}
    model.metadata = info.get("metadata") or {}
    return model


def _check_archive(path: Path) -> None:
    """Every record of the zip archive ``path`` against its CRC-32, as ``np.load`` does for an
    ``.npz`` and ``torch.load`` does not: a ``.pt`` damaged after writing (a flipped byte in the
    mean or the components) would otherwise load with wrong numbers and no error. About 0.05 s
    per 124 MB (a Basel-Face-Model-size ``.pt``)."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise ModelFileError(path, f"corrupt archive ({type(e).__name__}: {e})") from e
    if bad is not None:
        raise ModelFileError(path, f"corrupt: its record {bad.split('/', 1)[-1]!r} fails its checksum (the file "
                                   f"was damaged after it was written)")


def _load_npz(path: Path):
    """A model from the ``.npz`` layout of :func:`save_model`."""
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ModelFileError(path, f"cannot read as .npz (corrupt, truncated or another format: "
                                   f"{type(e).__name__})") from e
    if "format" not in d or str(d["format"]) != FORMAT:
        hint = "; the Surrey Face Model's .npz is read by load_sfm_model" if "eigenvalues" in d else ""
        raise ModelFileError(path, f"not a torchmorph model file{hint}")
    try:
        version = int(d["version"])
    except (KeyError, ValueError, TypeError):
        version = None
    if version != VERSION:
        raise ModelFileError(path, f"unsupported model file version {d.get('version')!r} (expected {VERSION})")
    missing = [k for k in NPZ_ARRAYS if k not in d]
    if missing:
        raise ModelFileError(path, f"corrupt model (missing arrays {missing})")
    try:
        info = json.loads(str(d["info"])) if "info" in d else {}
    except ValueError as e:
        raise ModelFileError(path, f"corrupt model (info is not JSON: {e})") from e
    names = [str(n) for n in d["landmark_names"]] or None
    return _model(path, {k: torch.from_numpy(np.ascontiguousarray(d[k])) for k in NPZ_ARRAYS[:6]}, names, info)


def load_any_model(path):
    """A torchmorph model (``.pt`` or ``.npz``), a statismo ``.h5`` (scalismo's, the Basel Face
    Models' shape model), or the Surrey Face Model's ``.npz`` (an ``.npz`` that is not a torchmorph one)."""
    path = Path(path)
    if path.suffix.lower() == ".npz" and path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                ours = "format" in z.files and str(z["format"]) == FORMAT
        except Exception:                       # unreadable: load_model says why, naming the file
            ours = True
        if not ours:
            try:
                return load_sfm_model(path)
            except FileFormatError as e:          # neither layout: say both were tried
                raise ModelFileError(path, f"neither a torchmorph model file (no format entry) nor the Surrey Face "
                                           f"Model's .npz ({e.problem})") from e
    return load_model(path)


def load_sfm_model(path):
    """The Surrey Face Model ``.npz`` as a :class:`~torchmorph.model.PCAModel` (stddev =
    sqrt(eigenvalues); landmarks: the iBUG-68 rows it defines, named ``ibug_<row>``)."""
    from ..data.sfm import load_sfm

    return load_sfm(path).model()


def export_meshes(folder, model, n_samples: int = 0, seed: int = 0, ext: str = ".ply", modes: int = 0,
                  sd: float = 3.0) -> list:
    """Write the model's mean, its first ``modes`` modes at ``+sd`` and ``-sd`` standard
    deviations, and ``n_samples`` random shapes (``seed``) as meshes; returns the paths.

    Files: ``mean``, ``mode_01_plus3sd`` / ``mode_01_minus3sd`` ... and ``sample_000`` ...
    with ``ext`` (``.ply``, ``.obj``, ``.off``, ``.stl``). The mode meshes are coloured by how
    far each vertex moved from the mean (blue: not, red: the most; PLY, OFF and OBJ). A model
    without faces gives point clouds (PLY, OFF, OBJ).

    Raises:
        ValueError: ``modes`` beyond the model's components, a negative count, or ``sd`` not a
            positive number.
    """
    from .meshes import heat_colors, save_mesh

    if not 0 <= modes <= model.num_components:
        raise ValueError(f"modes must be in [0, {model.num_components}] (the model's components), got {modes}")
    if n_samples < 0:
        raise ValueError(f"n_samples must be 0 or more, got {n_samples}")
    if not 0 < sd < math.inf:
        raise ValueError(f"sd must be a positive number, got {sd}")
    folder = Path(folder)
    mean = model.mean.detach().cpu()
    shapes = [(folder / f"mean{ext}", mean, None)]
    tag = f"{sd:g}sd"
    with torch.no_grad():
        for k in range(modes):
            for sign, word in ((1.0, "plus"), (-1.0, "minus")):
                c = torch.zeros(1, k + 1, dtype=model.mean.dtype, device=model.mean.device)
                c[0, k] = sign * sd
                x = model(c)[0].cpu()
                shapes.append((folder / f"mode_{k + 1:02d}_{word}{tag}{ext}", x, heat_colors((x - mean).norm(dim=-1))))
        g = torch.Generator().manual_seed(seed)
        for i, x in enumerate(model.sample(n_samples, generator=g) if n_samples else []):
            shapes.append((folder / f"sample_{i:03d}{ext}", x.cpu(), None))
    for p, x, colors in shapes:
        save_mesh(p, model.mesh(x), vertex_colors=colors)
    return [p for p, _, _ in shapes]
