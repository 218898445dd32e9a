"""Scan cleaning (pymeshlab behind one adapter, plus torch steps)."""
from .pipeline import CleanReport, CleanResult, StepReport, clean_mesh, spike_scores

__all__ = ["clean_mesh", "CleanResult", "CleanReport", "StepReport", "spike_scores"]
