"""Fitting a shape model to new and partial scans."""
from .landmarks import PredictedLandmarks, model_with_landmarks, predict_landmarks
from .scan import FitResult, coefficient_posterior, fit_distances, fit_points, fit_scan, fit_scans

__all__ = ["fit_scan", "fit_scans", "fit_points", "fit_distances", "FitResult", "coefficient_posterior",
           "predict_landmarks", "PredictedLandmarks", "model_with_landmarks"]
