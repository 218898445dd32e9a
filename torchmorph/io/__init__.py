"""File input/output: the only place that reads or writes mesh, landmark and model files."""
from ._atomic import atomic_path, atomic_write_bytes, atomic_write_text
from .landmarks import LANDMARK_EXTENSIONS, load_landmarks, save_landmarks
from .meshes import MESH_EXTENSIONS, heat_colors, load_mesh, save_mesh

__all__ = ["load_mesh", "save_mesh", "heat_colors", "load_landmarks", "save_landmarks", "MESH_EXTENSIONS",
           "LANDMARK_EXTENSIONS", "atomic_path", "atomic_write_text", "atomic_write_bytes"]
from .models import export_meshes, load_any_model, load_model, load_sfm_model, save_model

from .statismo import load_statismo, save_statismo

__all__ += ["save_model", "load_model", "load_any_model", "load_sfm_model", "export_meshes", "load_statismo",
            "save_statismo"]
from .correspondences import load_correspondence, load_fit, result_kind, save_correspondence, save_fit

__all__ += ["save_correspondence", "save_fit", "load_correspondence", "load_fit", "result_kind"]
