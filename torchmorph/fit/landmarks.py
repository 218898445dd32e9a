"""Landmarks of a scan predicted by a fitted model: the step of the paper done by hand (about 23
control points clicked on every scan), done by a model that carries them.

The model is fitted to the scan (:func:`~torchmorph.fit.fit_scan`, landmark-free unless
landmarks are given), its landmark vertices are read off the fitted shape, and each is moved to
the closest point of the scan's surface; those farther from the surface than ``max_distance``
(in a hole, beyond a partial scan's border) are left out of the result's landmarks, so that what
is written down lies on the scan.

Measured (``experiments/predict_landmarks.py``): a model of 100 SFM faces on scans of 6
held-out faces in random poses puts the 23 control points 0.60 mm (mean; p90 1.21) from the
true points on complete scans, 0.89 mm on half faces (84 of 138 kept), 0.53 mm with the lower
face missing; 1 mm of 3-D picking noise is 1.6 mm on that measure. The Surrey Face Model on the
real head james.obj: 3.25-3.49 mm from james's annotation over its 50 iBUG rows (4 poses).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from .._checks import bounding_box_diagonal
from ..errors import LandmarkError
from ..model import PCAModel
from ..structures import Landmarks, Mesh
from .scan import FitResult, fit_scan

#: Default ``max_distance`` of :func:`predict_landmarks`, as a share of the model mean's
#: bounding-box diagonal (about 5 mm on a face model 250 mm across), in the scan's units.
PREDICTED_MAX_DISTANCE = 0.02


#: :func:`model_with_landmarks` refuses a landmark farther than this share of the model mean's
#: bounding-box diagonal from the mean's nearest vertex (5 mm on a face 250 mm across; a
#: landmark on the surface lies within an edge of a vertex): it is on another shape, in another
#: frame or in other units.
MODEL_LANDMARK_MAX_DISTANCE = 0.02


def model_with_landmarks(model: PCAModel, landmarks: Landmarks, source: str = "the landmarks") -> PCAModel:
    """``model`` with ``landmarks`` of its mean as its landmarks (replacing any it has): each at
    its vertex id where the landmarks hold them (a vertex-id file), else at the mean's vertex
    nearest to it; named as the landmarks are. Then :func:`~torchmorph.fit.fit_scan` and
    ``torchmorph fit`` pose scans by their landmarks of those names.

    Raises:
        LandmarkError: a landmark farther than :data:`MODEL_LANDMARK_MAX_DISTANCE` of the
        model's size from the mean's nearest vertex (``source`` names them), or two landmarks on
        one vertex.
    """
    from ..ops import nearest_neighbors

    mean = model.mean.detach()
    if landmarks.vertex_ids is not None:
        ids = landmarks.vertex_ids.to(torch.int64)
    else:
        pts = landmarks.points.to(device=mean.device, dtype=mean.dtype)
        nn = nearest_neighbors(pts[None], mean[None])
        ids, d = nn.indices.reshape(-1), nn.distances.reshape(-1)
        size = bounding_box_diagonal(mean)
        far = torch.nonzero(d > MODEL_LANDMARK_MAX_DISTANCE * size).reshape(-1).tolist()
        if far:
            label = lambda i: landmarks.names[i] if landmarks.names else f"row {i}"  # noqa: E731
            raise LandmarkError(f"{source}: {len(far)} of {len(landmarks)} lie off the model's mean (beyond "
                                f"{MODEL_LANDMARK_MAX_DISTANCE:g} of its size, {MODEL_LANDMARK_MAX_DISTANCE * size:.3g} "
                                f"units, from any vertex): {[label(i) for i in far[:5]]} at "
                                f"{[round(float(d[i]), 3) for i in far[:5]]}; landmarks of another shape, frame or units?")
    if torch.unique(ids).numel() < ids.numel():
        raise LandmarkError(f"{source}: two landmarks fall on one vertex of the model")
    return model.with_landmarks(ids, landmarks.names)


@dataclass
class PredictedLandmarks:
    """Result of :func:`predict_landmarks`.

    Attributes:
        landmarks: the predicted landmarks on the scan's surface (scan coordinates), named as
            the model's (``vertex <id>`` for a model without names), only those within
            ``max_distance`` of the surface, in the model's order.
        names: ``(L,)`` the names of every model landmark.
        model_points: ``(L, 3)`` every model landmark on the fitted shape (scan coordinates).
        distances: ``(L,)`` from each of those to the scan's surface (scan units).
        on_scan: ``(L,)`` which of them ``landmarks`` holds.
        fit: the model fit they come from.

    The tensors lie on the scan's device (the surface search runs on the CPU).
    """

    landmarks: Landmarks
    names: tuple
    model_points: Tensor
    distances: Tensor
    on_scan: Tensor
    fit: FitResult

    @property
    def off_scan(self) -> list:
        """The names of the model landmarks left out (farther than ``max_distance``)."""
        return [n for n, ok in zip(self.names, self.on_scan.tolist()) if not ok]


def predict_landmarks(model: PCAModel, scan: Mesh, *, result: Optional[FitResult] = None,
                      max_distance: Optional[float] = None, **fit_kwargs) -> PredictedLandmarks:
    """The model's landmarks on ``scan``, from a fit of the model to it.

    Args:
        model: a model with landmarks (``model.landmark_ids``; e.g. one built by ``torchmorph
            build``, which carries the reference's, or the Surrey Face Model's iBUG rows).
        scan: a triangle mesh (a point cloud has no surface to put them on).
        result: a :func:`~torchmorph.fit.fit_scan` result of ``model`` on ``scan`` to use;
            default: fitted here, with ``fit_kwargs`` (landmark-free unless ``landmarks`` are
            among them).
        max_distance: the farthest a model landmark may lie from the scan's surface and be kept
            (scan units); default :data:`PREDICTED_MAX_DISTANCE` of the model's size, scaled by
            the fitted pose into the scan's units.

    Returns:
        :class:`PredictedLandmarks`.

    Raises:
        LandmarkError: the model has no landmarks, or none lies within ``max_distance``.
        MeshError: a scan without faces. As :func:`~torchmorph.fit.fit_scan` otherwise.
    """
    from ..errors import MeshError
    from ..ops import closest_point_on_mesh

    if not model.landmark_ids.numel():
        raise LandmarkError("the model has no landmarks to predict (build it with landmarks, or give "
                            "fit_pca landmark_ids)")
    if scan.num_faces == 0:
        raise MeshError("the scan has no faces (a point cloud): predicted landmarks need a surface to lie on")
    if max_distance is not None and not max_distance > 0:
        raise ValueError(f"max_distance must be positive, got {max_distance}")
    if result is None:
        result = fit_scan(model, scan, **fit_kwargs)
    ids = model.landmark_ids.to(result.reconstruction.device)
    pts = result.reconstruction[ids].detach().cpu()
    if max_distance is None:
        scale = float(result.transform.scale.reshape(-1)[0])            # model -> scan units
        max_distance = PREDICTED_MAX_DISTANCE * bounding_box_diagonal(model.mean) * scale
    sp = closest_point_on_mesh(pts.double().cpu(), scan.vertices.double().cpu(), scan.faces.cpu())
    dist = sp.distances.to(pts.dtype)
    on = dist <= max_distance
    if not bool(on.any()):
        raise LandmarkError(f"none of the model's {ids.numel()} landmarks lies within {max_distance:.3g} of the "
                            f"scan's surface after the fit (nearest {float(dist.min()):.3g}): a fit in the wrong "
                            f"place, or a scan of another part")
    names = tuple(model.landmark_names) if model.landmark_names else \
        tuple(f"vertex {int(i)}" for i in model.landmark_ids)
    keep = torch.nonzero(on).reshape(-1)
    dev = scan.vertices.device                          # the surface search ran on the CPU; results go back
    lm = Landmarks(sp.points[keep].to(device=dev, dtype=scan.vertices.dtype), tuple(names[i] for i in keep.tolist()))
    return PredictedLandmarks(lm, names, pts.to(dev), dist.to(dev), on.to(dev), result)
