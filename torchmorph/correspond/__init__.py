"""Dense correspondence: nearest neighbours, closest points on surfaces, the paper's pipeline
and its dense refinement."""
from ..ops import NearestNeighbors, SurfaceIndex, SurfacePoints, closest_point_on_mesh, nearest_neighbors
from ..align import suspect_landmarks
from .dense import Correspondence, check_reference, correspond, correspond_batch, select_reference
from .refine import RefineConfig, RefineResult, farthest_point_sampling, prepare_reference, refine_deformation

__all__ = ["correspond", "correspond_batch", "check_reference", "select_reference", "suspect_landmarks",
           "Correspondence", "RefineConfig", "RefineResult", "refine_deformation", "prepare_reference",
           "farthest_point_sampling", "nearest_neighbors", "NearestNeighbors", "closest_point_on_mesh",
           "SurfaceIndex", "SurfacePoints"]
