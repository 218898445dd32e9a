"""Result files: ``.npz`` with the arrays of a
:class:`~torchmorph.correspond.Correspondence` or a :class:`~torchmorph.fit.FitResult`
(written atomically), and their loaders, which give the objects back."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from ..errors import FileFormatError, MissingFileError
from ._atomic import atomic_path
from .models import _plain

#: The arrays a correspondence file and a fit file hold at least (what their loaders require).
_CORRESPONDENCE_ARRAYS = ("points", "valid", "distances", "face_index", "barycentric", "scale", "rotation",
                          "translation")
_FIT_ARRAYS = ("coefficients", "reconstruction", "reconstruction_stddev", "converged", "scale", "rotation",
               "translation")
#: The arrays of a thin-plate spline, saved as ``<prefix>_<name>``.
_TPS_ARRAYS = ("control_points", "target_points", "weights", "affine", "center", "scale")


def _save_npz(path, arrays: dict) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **{k: v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else np.asarray(v)
                           for k, v in arrays.items()})


def _tps_arrays(prefix: str, tps) -> dict:
    out = {f"{prefix}_{k}": getattr(tps, k) for k in _TPS_ARRAYS}
    out[f"{prefix}_kernel"] = np.asarray(tps.kernel)
    out[f"{prefix}_regularization"] = np.asarray(float(tps.regularization))
    return out


def save_correspondence(path, corr) -> None:
    """Write a :class:`~torchmorph.correspond.Correspondence` to ``path`` (``.npz``): ``points,
    valid, distances, face_index, barycentric``, the global transform (``scale, rotation,
    translation``), each landmark's residual after it (``landmark_residuals``, reference units;
    empty where not recorded), the landmark TPS (``tps_*``), the refined deformation where there
    is one (``deformation_*``) and the diagnostics but their timings (``diagnostics_json``, as
    JSON text: the file depends on its inputs alone, bit for bit). :func:`load_correspondence`
    reads it back."""
    res = np.asarray(corr.diagnostics.get("landmark_residuals", []), dtype=np.float64)
    arrays = dict(points=corr.points, valid=corr.valid, distances=corr.distances, face_index=corr.face_index,
                  barycentric=corr.barycentric, scale=corr.transform.scale, rotation=corr.transform.rotation,
                  translation=corr.transform.translation, landmark_residuals=res,
                  diagnostics_json=np.asarray(json.dumps(_plain({k: v for k, v in corr.diagnostics.items()
                                                                      if k != "timings"}))))
    if corr.tps is not None:
        arrays.update(_tps_arrays("tps", corr.tps))
    if corr.deformation is not None:
        arrays.update(_tps_arrays("deformation", corr.deformation))
    _save_npz(path, arrays)


def save_fit(path, result) -> None:
    """Write a :class:`~torchmorph.fit.FitResult` to ``path`` (``.npz``): ``coefficients``,
    ``reconstruction``, ``reconstruction_stddev``, ``converged``, the model -> scan transform
    (``scale, rotation, translation``) and the iterations (``history_json``, JSON text).
    :func:`load_fit` reads it back."""
    T = result.transform
    _save_npz(path, dict(coefficients=result.coefficients, reconstruction=result.reconstruction,
                         reconstruction_stddev=result.reconstruction_stddev, converged=bool(result.converged),
                         scale=T.scale, rotation=T.rotation, translation=T.translation,
                         history_json=np.asarray(json.dumps(_plain(result.history)))))


def _read_npz(path, what: str, required: tuple) -> dict:
    """The arrays of ``path`` as a dict, or an error naming the file (missing, corrupt, or lacking
    one of ``required``)."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, f"{what} file")
    try:
        with np.load(path, allow_pickle=False) as d:
            arrays = {k: d[k] for k in d.files}
    except Exception as e:                  # zip, format and pickle errors of a corrupt file
        raise FileFormatError(path, f"cannot read as a {what} (corrupt, truncated or another format: "
                                    f"{type(e).__name__}: {e})") from e
    lacking = [k for k in required if k not in arrays]
    if lacking:
        raise FileFormatError(path, f"is not a {what} file: it lacks {', '.join(lacking)}")
    return arrays


def _tps_from(arrays: dict, prefix: str):
    from ..align import ThinPlateSpline

    if f"{prefix}_weights" not in arrays:
        return None
    t = {k: torch.from_numpy(arrays[f"{prefix}_{k}"]) for k in _TPS_ARRAYS}
    return ThinPlateSpline(**t, kernel=str(arrays[f"{prefix}_kernel"]),
                           regularization=float(arrays[f"{prefix}_regularization"]))


def _json_from(arrays: dict, key: str, default):
    return json.loads(str(arrays[key])) if key in arrays else default


def load_correspondence(path):
    """The :class:`~torchmorph.correspond.Correspondence` :func:`save_correspondence` wrote to
    ``path`` (as the ``correspond`` command writes per scan): its arrays, transform, landmark TPS,
    refined deformation (None without refinement) and diagnostics (JSON types: lists for
    tensors; without the timings). A file written before the TPS and diagnostics were saved loads with ``tps`` None
    and the diagnostics its ``landmark_residuals`` alone.

    Raises:
        MissingFileError: no such file. FileFormatError: corrupt, or not a correspondence file.
    """
    from ..align import SimilarityTransform
    from ..correspond import Correspondence

    a = _read_npz(path, "correspondence", _CORRESPONDENCE_ARRAYS)
    n = a["points"].shape[0] if a["points"].ndim == 2 else -1
    if a["points"].shape != (n, 3) or a["valid"].shape != (n,) or a["barycentric"].shape != (n, 3):
        raise FileFormatError(path, f"is not a correspondence file: points {a['points'].shape}, valid "
                                    f"{a['valid'].shape}, barycentric {a['barycentric'].shape} do not agree")
    bad = a["valid"].astype(bool) & ~np.isfinite(a["points"]).all(-1)
    if bad.any():
        n = int(bad.sum())
        raise FileFormatError(path, f"{n} {'vertex' if n == 1 else 'vertices'} marked found "
                                    f"{'has' if n == 1 else 'have'} NaN/inf points (the first {int(np.argmax(bad))}): "
                                    f"the file is corrupt; correspond the scan again")
    t = {k: torch.from_numpy(a[k]) for k in a if a[k].dtype.kind in "fiub"}
    diagnostics = _json_from(a, "diagnostics_json", {"landmark_residuals": a.get("landmark_residuals",
                                                                                  np.zeros(0)).tolist()})
    return Correspondence(t["points"], t["valid"].bool(), t["distances"], t["face_index"], t["barycentric"],
                          SimilarityTransform(t["scale"], t["rotation"], t["translation"]), _tps_from(a, "tps"),
                          _tps_from(a, "deformation"), diagnostics)


def load_fit(path):
    """The :class:`~torchmorph.fit.FitResult` :func:`save_fit` wrote to ``path`` (as the ``fit``
    command writes per scan); ``history`` empty for a file written before it was saved.

    Raises:
        MissingFileError: no such file. FileFormatError: corrupt, or not a fit file.
    """
    from ..align import SimilarityTransform
    from ..fit import FitResult

    a = _read_npz(path, "fit", _FIT_ARRAYS)
    t = {k: torch.from_numpy(a[k]) for k in a if a[k].dtype.kind in "fiub"}
    return FitResult(t["coefficients"], SimilarityTransform(t["scale"], t["rotation"], t["translation"]),
                     t["reconstruction"], t["reconstruction_stddev"], bool(a["converged"]),
                     _json_from(a, "history_json", []))


def result_kind(path) -> "str | None":
    """``"correspondence"`` or ``"fit"`` where ``path`` is an ``.npz`` holding the arrays
    :func:`load_correspondence` or :func:`load_fit` require, else None (another file, such as a
    model, or one that cannot be read: its own reader says why)."""
    try:
        with np.load(path, allow_pickle=False) as d:
            keys = set(d.files)
    except Exception:                       # corrupt, or not an npz
        return None
    return "correspondence" if keys >= set(_CORRESPONDENCE_ARRAYS) else "fit" if keys >= set(_FIT_ARRAYS) else None
