"""Landmark sanity check: rows that lie far from the reference's once the shapes are aligned,
or far from where the other rows put them, far more than faces differ (a swapped left / right
pair, a file in another order, a landmark clicked on the wrong feature)."""
from __future__ import annotations

import warnings
from typing import Optional, Sequence

import torch
from torch import Tensor

from .._checks import bounding_box_diagonal, check_finite, check_points, check_same_shape
from ..errors import LandmarkError, LandmarkWarning, MirroredLandmarksError
from .procrustes import procrustes, procrustes_rms
from .tps import MIN_CONTROL_POINTS

#: A landmark is reported as suspect where its residual after the similarity alignment exceeds
#: this fraction of the landmark configuration's size (the reference landmarks' RMS distance
#: from their centroid, about 55 mm for the 23 control points of a face) ...
LANDMARK_OUTLIER_FRACTION = 0.75
#: ... and this many times the median landmark's residual (one of a few wrong rows, not a
#: different face). Faces alone stay below both: among 200 SFM faces (the 23 control points,
#: with and without 1 mm picking noise) the largest residual is 0.54 of the size and the largest
#: ratio 8.5; among 117 procedural faces 0.48 and 10.3; template -> james 0.34 and 4.4. A
#: swapped left / right pair of eye corners lies at 1.55 and 12x; a landmark clicked 40 mm off
#: (0.73) is within what faces do here, and is left to the prediction check below.
LANDMARK_OUTLIER_FACTOR = 4.0
#: ... checked only with at least this many landmarks (a median of fewer says little).
LANDMARK_OUTLIER_MIN_COUNT = 8
#: A landmark is also suspect where the other rows put it farther than this fraction of the
#: size, and its distance, in units of the spread that the other rows leave it (rows at the
#: configuration's edge, the jaw contour's ends, are extrapolated and may err more), exceeds
#: :data:`LANDMARK_OUTLIER_FACTOR` times the median row's: see :func:`prediction_residuals`.
#: Faces vary smoothly, so neighbours predict a landmark far better than the global similarity.
#: Measured on the 23 control points and on the 11 and 12 of either half face: no row flagged
#: among 200 SFM faces with 1 mm picking noise, 119 procedural faces, nor between james, the
#: template and the SFM mean in either direction (their jaw-contour rows follow different
#: conventions: without the spread, rows 0 and 16 of half faces were flagged); one row moved
#: across the face on 100 other SFM faces: found 85 times at 25 mm, 93 at 30 mm, 97 at 40 mm
#: (the similarity's residual alone: 0, 0 and 5), no other row named
#: (``experiments/landmark_check.py``).
LANDMARK_PREDICTION_FRACTION = 0.4
#: The prediction check needs at least this many landmarks: among 300 SFM faces (1 mm noise)
#: it flags none with the 11 or 12 control points of either half face or the 15 of the upper
#: face, one with the 8 of the lower face (7 with unstandardised distances, above 0.45).
LANDMARK_PREDICTION_MIN_COUNT = 11


#: Landmarks are a mirror image of the reference's (the scan mirrored, or its left and right
#: labels exchanged) where the best similarity with a reflection fits them onto the reference's
#: with an RMS below this share of the best similarity without one (:func:`mirror_ratio`).
#: Measured on the 68 iBUG landmarks: a correct pair gives 1.00 (no reflection fits better:
#: template -> james, james -> the SFM mean's 50); james mirrored onto the SFM mean 0.21, the
#: template mirrored onto james 0.18, the template with its left and right rows exchanged 0.18.
#: Landmarks in a plane give 1 (a reflection through it changes nothing), so they never trip it.
MIRROR_RMS_SHARE = 0.5


def mirror_ratio(landmarks: Tensor, reference: Tensor) -> float:
    """The RMS residual of the best similarity with a reflection mapping ``landmarks (L, 3)``
    onto ``reference (L, 3)`` over that of the best one without (float64); 1 where no reflection
    fits better."""
    x, y = landmarks.to(torch.float64), reference.to(torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")                 # degenerate sets: the callers' checks say so
        proper = float(procrustes_rms(x, y, procrustes(x, y)).reshape(-1)[0])
        best = procrustes(x, y, allow_reflection=True)
        if float(torch.det(best.rotation.reshape(-1, 3, 3)[0])) > 0 or proper <= 0:
            return 1.0
        return float(procrustes_rms(x, y, best).reshape(-1)[0]) / proper


def check_not_mirrored(landmarks: Tensor, reference: Tensor, what: str = "the scan's landmarks",
                       against: str = "the reference's") -> None:
    """Raise :class:`~torchmorph.errors.MirroredLandmarksError` (a :class:`LandmarkError`) where
    ``landmarks (L, 3)`` fit the mirror image of ``reference (L, 3)`` (its landmarks, row for
    row) far better than the reference itself
    (:func:`mirror_ratio` below :data:`MIRROR_RMS_SHARE`): a similarity cannot align them, so
    the correspondence or fit would pair the subject's left with the reference's right."""
    ratio = mirror_ratio(landmarks, reference)
    if ratio < MIRROR_RMS_SHARE:
        raise MirroredLandmarksError(f"{what} fit a mirror image of {against} landmarks far better than those "
                                     f"landmarks themselves (a reflection leaves {ratio:.2f} of the best rotation's "
                                     f"RMS residual): the scan is mirrored (an axis flipped on export: negate one "
                                     f"coordinate of the scan and its landmarks), or its landmarks' left and right are "
                                     f"exchanged (named from the viewer's side instead of the subject's, or the other "
                                     f"way round)")


def landmark_size(points: Tensor) -> float:
    """The size of a landmark configuration ``(L, 3)``: its RMS distance from its centroid."""
    return float((points - points.mean(0)).norm(dim=-1).square().mean().sqrt())


#: Landmarks farther than this fraction of their mesh's bounding-box diagonal from its nearest
#: vertex are not on it (other units, another frame, another file); one in a hole is far nearer.
LANDMARK_MAX_OFFSET = 0.25
#: The median landmark may lie at most this fraction of the landmarks' size
#: (:func:`landmark_size`) off its mesh's surface. Measured (median distance / size): james
#: 0.0006 and the template 0.00001 (their 68 landmarks); 20 SFM faces scanned with the
#: benchmark's corruptions (holes among them) at 256 x 256, their 23 control points with 3-D
#: picking noise of 1 mm: at most 0.024 (mean 0.015), of 3 mm: at most 0.059. The same
#: landmarks in cm on those scans in mm, with the origin at each of the 23 in turn (on the
#: surface): 451 of 460 caught (the lowest 0.045, the 10th percentile 0.14). Such landmarks
#: shrink by 10 about a point of the surface, so the check of :data:`LANDMARK_MAX_OFFSET`
#: passes them, and so does the extent check of
#: :func:`~torchmorph._checks.check_landmark_extent` (face landmarks on a whole body span as
#: little of their mesh); correspondence ran to 25% coverage, recorded as done.
LANDMARK_MEDIAN_OFFSET = 0.1


def check_near_mesh(vertices: Tensor, points: Tensor, name: str) -> None:
    """Raise :class:`LandmarkError` where one of the landmarks ``points`` ``(L, 3)`` lies farther
    than :data:`LANDMARK_MAX_OFFSET` of its mesh's size (bounding-box diagonal) from the mesh's
    vertices ``(V, 3)``: landmarks of another frame, file or units."""
    from ..ops import nearest_neighbors

    v = vertices
    diag = bounding_box_diagonal(v)
    # every k-th vertex is enough at this tolerance (a 580k-vertex scan: 20k of them, a few ms)
    d = nearest_neighbors(points.to(v.dtype), v[:: max(1, v.shape[0] // 20_000)]).distances
    i = int(d.argmax())
    if float(d[i]) > LANDMARK_MAX_OFFSET * diag:
        raise LandmarkError(f"{name}: landmark {i} lies {float(d[i]):.4g} units from the mesh, whose size is "
                            f"{diag:.4g} (other units, another frame or another file?)")


def check_on_surface(vertices: Tensor, faces: Tensor, points: Tensor, name: str) -> None:
    """Raise :class:`LandmarkError` where the median of the landmarks ``points`` ``(L, 3)`` lies
    farther than :data:`LANDMARK_MEDIAN_OFFSET` of the landmarks' size off the mesh's surface (a
    few in holes of a scan are fine). A point cloud (no ``faces``) is not checked: its points'
    spacing, not the landmarks, would decide.

    A few milliseconds on a large scan: distances to every k-th vertex bound the surface
    distance from above; only where they do not settle it is the surface searched."""
    from ..ops import closest_point_on_mesh, nearest_neighbors

    if faces is None or not faces.numel():
        return
    v = vertices
    d = nearest_neighbors(points.to(v.dtype), v[:: max(1, v.shape[0] // 20_000)]).distances
    if surface_offset(d, points)[1] <= LANDMARK_MEDIAN_OFFSET:     # an upper bound already within the limit
        return
    check_surface_distances(closest_point_on_mesh(points.double(), v.double(), faces).distances, points, name)


def surface_offset(distances: Tensor, points: Tensor) -> tuple:
    """``(median distance, median distance / landmark size)`` of landmarks ``points`` ``(L, 3)``
    from their surface (``distances`` ``(L,)``): the figure :data:`LANDMARK_MEDIAN_OFFSET` bounds."""
    med = float(distances.median())
    return med, med / max(landmark_size(points.double()), 1e-300)


def check_surface_distances(distances: Tensor, points: Tensor, name: str) -> None:
    """:func:`check_on_surface` on the landmarks' surface distances ``(L,)``, where a caller has
    them already."""
    med, ratio = surface_offset(distances, points)
    if ratio > LANDMARK_MEDIAN_OFFSET:
        raise LandmarkError(f"{name} lie off their mesh's surface: the median one {med:.4g} units from it, "
                            f"{ratio:.2g} of the landmarks' size (at most "
                            f"{LANDMARK_MEDIAN_OFFSET}); landmarks in other units than their mesh (cm or m "
                            f"against mm), of another scan, or in another frame?")


def row_labels(rows: Sequence[int], names: Optional[Sequence[str]]) -> list:
    """``rows`` by landmark name where there are names, else as they are (for reports)."""
    return [names[r] for r in rows] if names else list(rows)


def suspect_landmarks(residuals: Tensor, size: float, fraction: Optional[float] = None,
                      factor: Optional[float] = None) -> Tensor:
    """Rows ``(k,)`` of the landmarks that look misplaced, swapped or out of order: residual
    ``(L,)`` (after the similarity alignment, reference units) above ``fraction * size`` and
    ``factor`` times the median residual, far more than faces differ (defaults, read at each
    call: :data:`LANDMARK_OUTLIER_FRACTION`, :data:`LANDMARK_OUTLIER_FACTOR`). ``size``: the
    reference landmarks' :func:`landmark_size`. None are suspect with fewer than
    :data:`LANDMARK_OUTLIER_MIN_COUNT` landmarks."""
    fraction = LANDMARK_OUTLIER_FRACTION if fraction is None else fraction
    factor = LANDMARK_OUTLIER_FACTOR if factor is None else factor
    if residuals.shape[0] < LANDMARK_OUTLIER_MIN_COUNT:
        return torch.zeros(0, dtype=torch.int64, device=residuals.device)
    bad = (residuals > fraction * size) & (residuals > factor * residuals.median())
    return torch.nonzero(bad).reshape(-1)


def _check_sets(landmarks: Tensor, reference: Tensor) -> None:
    """Both ``(L, 3)``, of one shape, finite (:class:`~torchmorph.errors.ShapeError`,
    :class:`~torchmorph.errors.NonFiniteError` naming which)."""
    check_points(landmarks, "landmarks", batched=False)
    check_points(reference, "reference landmarks", batched=False)
    check_same_shape(landmarks, reference, ("landmarks", "reference landmarks"))
    check_finite(landmarks, "landmarks")
    check_finite(reference, "reference landmarks")


def _leave_one_out(landmarks: Tensor, reference: Tensor) -> tuple:
    """``(distances (L,), standardised (L,))`` of :func:`prediction_residuals` (unchecked)."""
    from .tps import _normalisation, interpolation_system

    ref = reference.to(torch.float64)
    y = _aligned(landmarks, ref)
    center, scale = _normalisation(ref[None])
    Ai = torch.linalg.inv(interpolation_system(((ref - center) / scale)[None], "linear")[0])
    L = ref.shape[0]
    diag = torch.diagonal(Ai)[:L]
    e = ((Ai[:L, :L] @ y) / diag[:, None]).norm(dim=-1)         # the spline's weights (rhs [y; 0]) / (A^-1)_ii
    return e, e * diag.abs().sqrt()


def prediction_residuals(landmarks: Tensor, reference: Tensor, standardized: bool = False) -> Tensor:
    """Each landmark's distance ``(L,)`` from where the other rows put it: ``landmarks (L, 3)``
    aligned onto ``reference (L, 3)`` by the similarity Procrustes, then the linear-kernel
    (``U(r) = r``) thin-plate spline of the other ``L - 1`` rows, reference -> aligned landmarks,
    evaluated at the row's reference point (reference units, float64). All ``L`` leave-one-out
    fits in closed form from one inverse of the interpolation system ``A`` (Rippa 1999): the
    residual of row ``i`` is ``c_i / (A^-1)_ii``, ``c`` the spline's weights on all the rows.

    ``standardized``: each distance in units of the spread the other rows leave that row,
    ``|c_i| / sqrt|(A^-1)_ii|`` (the spline as kriging with the generalised covariance
    ``-r``: ``1 / (A^-1)_ii`` is the leave-one-out prediction's variance up to one common
    factor, large where a row is extrapolated); comparable between the rows of one set only."""
    _check_sets(landmarks, reference)
    e, z = _leave_one_out(landmarks, reference)
    return z if standardized else e


def mispredicted_landmarks(landmarks: Tensor, reference: Tensor, fraction: Optional[float] = None,
                           factor: Optional[float] = None) -> Tensor:
    """Rows ``(k,)`` of ``landmarks (L, 3)`` that the other rows put far from where they are:
    :func:`prediction_residuals` above ``fraction`` (default :data:`LANDMARK_PREDICTION_FRACTION`,
    read at each call) of the reference's :func:`landmark_size`, and standardised above
    ``factor`` (default :data:`LANDMARK_OUTLIER_FACTOR`) times the median row's. The worst row
    is set aside and the rest checked again, up to ``L // 4`` rows; then each row set aside is
    checked once more among the rows kept and stays suspect only if it still fails (a wrong row
    spoils its neighbours' predictions too: a sparse jaw-contour row next to a misplaced brow
    end). None with fewer than :data:`LANDMARK_PREDICTION_MIN_COUNT` landmarks, or where the
    rows kept lie in a plane."""
    _check_sets(landmarks, reference)
    return _mispredicted(landmarks, reference, fraction, factor)


def _mispredicted(landmarks: Tensor, reference: Tensor, fraction: Optional[float] = None,
                  factor: Optional[float] = None) -> Tensor:
    """:func:`mispredicted_landmarks` without the input checks."""
    L = landmarks.shape[0]
    none = torch.zeros(0, dtype=torch.int64, device=landmarks.device)
    if L < LANDMARK_PREDICTION_MIN_COUNT:
        return none
    fraction = LANDMARK_PREDICTION_FRACTION if fraction is None else fraction
    factor = LANDMARK_OUTLIER_FACTOR if factor is None else factor
    x, ref = landmarks.to(torch.float64), reference.to(torch.float64)
    limit = fraction * landmark_size(ref)

    def failing(rows: Tensor) -> tuple:               # ((len(rows),) bool, standardised), within ``rows``
        e, z = _leave_one_out(x[rows], ref[rows])
        return (e > limit) & (z > factor * z.median()), z

    keep = torch.ones(L, dtype=torch.bool, device=x.device)
    out = []
    try:
        for _ in range(L // 4):
            rows = torch.nonzero(keep)[:, 0]
            bad, z = failing(rows)
            j = int(z.argmax())
            if not bad[j]:
                break
            out.append(int(rows[j]))
            keep[rows[j]] = False
        kept = []
        for i in out:                                    # each row set aside, among the rows kept
            rows = torch.sort(torch.cat([torch.nonzero(keep)[:, 0], torch.tensor([i], device=x.device)])).values
            if bool(failing(rows)[0][rows == i]):
                kept.append(i)
    except torch.linalg.LinAlgError:                     # rows in a plane: the spline's own checks say so
        return none
    return torch.tensor(sorted(kept), dtype=torch.int64, device=landmarks.device)


def _suspect_rows(residuals: Tensor, landmarks: Tensor, reference: Tensor) -> list:
    """Sorted rows that either check names: ``residuals`` after the similarity alignment
    (:func:`suspect_landmarks`), or the other rows' spline (:func:`mispredicted_landmarks`)."""
    rows = set(suspect_landmarks(residuals, landmark_size(reference)).tolist())
    return sorted(rows | set(_mispredicted(landmarks, reference).tolist()))


def landmark_suspects(landmarks: Tensor, reference: Tensor) -> Tensor:
    """Rows ``(k,)`` of ``landmarks (L, 3)`` that look misplaced, swapped or out of order against
    ``reference (L, 3)``: far after the similarity alignment (:func:`suspect_landmarks`) or far
    from where the other rows put them (:func:`mispredicted_landmarks`), sorted."""
    _check_sets(landmarks, reference)
    rows = _suspect_rows(_residuals(landmarks, reference), landmarks, reference)
    return torch.tensor(rows, dtype=torch.int64, device=landmarks.device)


def check_landmarks(residuals: Tensor, reference: Tensor, names: Optional[Sequence[str]] = None,
                    what: str = "scan landmarks", against: str = "the reference's",
                    landmarks: Optional[Tensor] = None) -> dict:
    """Each landmark's residual ``residuals (L,)`` (after the similarity alignment onto the
    ``reference (L, 3)`` landmarks, reference units) and the suspect rows, as
    ``{"landmark_residuals": [...], "suspect_landmarks": [rows], "swapped_landmarks": [[i, j],
    ...]}``; warns (:class:`~torchmorph.errors.LandmarkWarning`) naming the rows (and ``names``)
    when there are any (``what`` and ``against`` name the two sets in its message). Given the
    ``landmarks (L, 3)`` themselves, a row is also suspect where the other rows put it far off
    (:func:`mispredicted_landmarks`; the dict then holds ``"landmark_prediction_residuals"`` too),
    and pairs of suspect rows that fit once exchanged are named as swapped
    (:func:`swapped_pairs`); without them only the residuals count (:func:`suspect_landmarks`)."""
    size = landmark_size(reference)
    predicted = None
    if landmarks is None:
        rows = suspect_landmarks(residuals, size).tolist()
    else:                                                       # the caller's residuals, and the spline's check
        rows = _suspect_rows(residuals, landmarks, reference)
        if landmarks.shape[0] >= MIN_CONTROL_POINTS:
            try:
                predicted = prediction_residuals(landmarks, reference)
            except torch.linalg.LinAlgError:                    # rows in a plane: no spline through them
                pass
    pairs = swapped_pairs(landmarks, reference, rows) if landmarks is not None else []
    if rows:
        label = [f"{r}{f' ({names[r]})' if names else ''}" for r in range(residuals.shape[0])]
        which = ", ".join(f"row {label[r]} {float(residuals[r]) / size:.2f}"
                          + ("" if predicted is None else f" | {float(predicted[r]) / size:.2f}") for r in rows)
        how = "after the similarity alignment" + ("" if predicted is None else
                                                  " | from where the other rows put them")
        swaps = "".join(f"; rows {label[i]} and {label[j]} fit once exchanged" for i, j in pairs)
        warnings.warn(f"{what}: {len(rows)} lie far from {against} ({which} of the landmarks' size {how}, "
                      f"more than faces differ{swaps}): misplaced, swapped or in another order?",
                      LandmarkWarning, stacklevel=3)
    out = {"landmark_residuals": residuals.tolist(), "suspect_landmarks": rows, "swapped_landmarks": pairs}
    if predicted is not None:
        out["landmark_prediction_residuals"] = predicted.tolist()
    return out


#: At most this many suspect rows are tried pairwise by :func:`swapped_pairs`.
SWAP_MAX_SUSPECTS = 6


def aligned_residuals(landmarks: Tensor, reference: Tensor) -> Tensor:
    """Each landmark's distance ``(L,)`` from the ``reference (L, 3)`` once ``landmarks (L, 3)``
    are aligned onto it by the similarity Procrustes (float64)."""
    _check_sets(landmarks, reference)
    return _residuals(landmarks, reference)


def _aligned(landmarks: Tensor, reference: Tensor) -> Tensor:
    """``landmarks`` aligned onto ``reference`` by the similarity Procrustes (float64, unchecked)."""
    from .procrustes import procrustes

    x, ref = landmarks.to(torch.float64), reference.to(torch.float64)
    return procrustes(x, ref).apply(x)


def _residuals(landmarks: Tensor, reference: Tensor) -> Tensor:
    """:func:`aligned_residuals` without the input checks."""
    return (_aligned(landmarks, reference) - reference.to(torch.float64)).norm(dim=-1)


def swapped_pairs(landmarks: Tensor, reference: Tensor, rows: Sequence[int]) -> list:
    """Pairs ``[i, j]`` of the suspect ``rows`` of ``landmarks (L, 3)`` that, exchanged, are
    suspect no more and leave no new suspect (:func:`landmark_suspects` against ``reference
    (L, 3)`` again), each row in at most one pair, the best first."""
    if not 2 <= len(rows) <= SWAP_MAX_SUSPECTS:
        return []
    x, ref = landmarks.to(torch.float64), reference.to(torch.float64)
    found = []
    for a in range(len(rows)):
        for b in range(a + 1, len(rows)):
            i, j = rows[a], rows[b]
            y = x.clone()
            y[[i, j]] = y[[j, i]]
            res = _residuals(y, ref)
            still = set(_suspect_rows(res, y, ref))
            if not still & {i, j} and still <= set(rows):
                found.append((float(res[i] + res[j]), i, j))
    pairs, used = [], set()
    for _, i, j in sorted(found):
        if i not in used and j not in used:
            pairs.append([i, j])
            used |= {i, j}
    return pairs
