"""Fitting a shape model to new and partial scans."""
from .scan import FitResult, coefficient_posterior, fit_scan

__all__ = ["fit_scan", "FitResult", "coefficient_posterior"]
