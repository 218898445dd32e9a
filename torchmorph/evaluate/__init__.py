"""Evaluation: model-quality metrics and figures."""
from .metrics import compactness, generalization, mean_vertex_distance, per_vertex_error, specificity

__all__ = ["compactness", "generalization", "specificity", "per_vertex_error", "mean_vertex_distance"]
