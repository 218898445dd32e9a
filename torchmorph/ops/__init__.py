"""Geometry kernels shared by every stage: nearest neighbours and closest points on surfaces."""
from .closest_point import (SurfaceIndex, SurfacePoints, barycentric_interpolate, boundary_edges,
                            boundary_vertex_flags, closest_point_on_mesh, closest_point_on_triangles)
from .knn import NearestNeighbors, PointIndex, nearest_neighbors

__all__ = ["nearest_neighbors", "NearestNeighbors", "PointIndex", "SurfaceIndex", "closest_point_on_mesh",
           "closest_point_on_triangles", "SurfacePoints", "barycentric_interpolate", "boundary_edges",
           "boundary_vertex_flags"]
