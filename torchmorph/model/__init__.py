"""Statistical shape models: the PCA decoder module and its estimators."""
from .morphable import PCAModel
from .pca import align_shapes, fit_pca

__all__ = ["PCAModel", "fit_pca", "align_shapes"]
