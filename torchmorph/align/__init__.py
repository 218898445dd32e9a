"""Alignment: similarity Procrustes (+ GPA) and 3-D thin-plate splines."""
from .coarse import coarse_align, cube_rotations
from .outliers import (aligned_residuals, check_landmarks, check_near_mesh, check_not_mirrored, check_on_surface,
                       landmark_size, landmark_suspects, mirror_ratio, mispredicted_landmarks, prediction_residuals,
                       row_labels, suspect_landmarks, swapped_pairs)
from .procrustes import GPAResult, generalized_procrustes, procrustes, procrustes_rms
from .tps import (KERNELS, ThinPlateSpline, TPSInversion, fit_tps, fit_tps_smoothing, smoothing_objective, tps_invert,
                  tps_jacobian, tps_transform)
from .transforms import SimilarityTransform

__all__ = ["SimilarityTransform", "aligned_residuals", "coarse_align", "cube_rotations", "check_landmarks",
           "check_near_mesh", "check_not_mirrored", "mirror_ratio", "check_on_surface", "landmark_size",
           "landmark_suspects", "mispredicted_landmarks", "prediction_residuals", "row_labels", "suspect_landmarks",
           "swapped_pairs", "procrustes", "procrustes_rms", "generalized_procrustes", "GPAResult", "ThinPlateSpline",
           "TPSInversion", "fit_tps", "fit_tps_smoothing", "smoothing_objective", "tps_transform", "tps_jacobian",
           "tps_invert", "KERNELS"]
