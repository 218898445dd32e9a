"""torchmorph: 3D dense correspondence and morphable face shape models in PyTorch."""
from . import errors
from .align import SimilarityTransform, fit_tps, generalized_procrustes, procrustes
from .errors import (ConfigError, DegenerateError, DegenerateWarning, FileFormatError, LandmarkError,
                     LandmarkWarning, MeshError, MeshTooLargeError, MirroredLandmarksError, MissingFileError,
                     NonFiniteError, ShapeError, TorchmorphError, UnitsWarning)
from .structures import Landmarks, Mesh

__version__ = "0.1.0"

__all__ = ["Mesh", "Landmarks", "SimilarityTransform", "procrustes", "generalized_procrustes", "fit_tps",
           "TorchmorphError", "ShapeError", "MeshError", "LandmarkError", "MirroredLandmarksError", "DegenerateError",
           "FileFormatError", "MeshTooLargeError", "MissingFileError", "NonFiniteError", "ConfigError",
           "DegenerateWarning", "LandmarkWarning", "UnitsWarning",
           "errors", "__version__"]
