"""The one adapter to pymeshlab: every call into its API is in this module (the cleaning
filters for :mod:`torchmorph.clean`, and reading VRML mesh files for :mod:`torchmorph.io`).

pymeshlab renames filters and value types between releases (``AbsoluteValue`` became
``PureValue``, ``Percentage`` became ``PercentageValue``); the lookups below keep the rest of
the library independent of that.
"""
from __future__ import annotations

import numpy as np


def _pm():
    try:
        import pymeshlab
    except ImportError as e:  # pragma: no cover - it is a hard dependency
        raise ImportError("torchmorph needs pymeshlab (cleaning, VRML files): pip install pymeshlab") from e
    return pymeshlab


def _absolute(value: float):
    pm = _pm()
    cls = getattr(pm, "PureValue", None) or getattr(pm, "AbsoluteValue")
    return cls(float(value))


def _filter(ms, *names):
    for n in names:
        fn = getattr(ms, n, None)
        if fn is not None:
            return fn
    raise RuntimeError(f"pymeshlab has none of the filters {names}; unsupported pymeshlab version")


def to_meshset(vertices: np.ndarray, faces: np.ndarray):
    """A MeshSet holding one mesh with ``vertices (N, 3)`` float64 and ``faces (F, 3)``."""
    pm = _pm()
    ms = pm.MeshSet()
    ms.add_mesh(pm.Mesh(vertex_matrix=np.ascontiguousarray(vertices, dtype=np.float64),
                        face_matrix=np.ascontiguousarray(faces, dtype=np.int32)))
    return ms


def from_meshset(ms) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (N, 3) float64, faces (F, 3) int64)`` of the current mesh."""
    m = ms.current_mesh()
    return np.asarray(m.vertex_matrix(), dtype=np.float64), np.asarray(m.face_matrix(), dtype=np.int64)


def read_mesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (N, 3) float64, faces (F, 3) int64)`` of a mesh file MeshLab reads (VRML
    ``.wrl``): every shape in it, in the file's order, each shape's vertices in its own order,
    with the file's transforms applied and polygons cut into triangles.

    Raises:
        ValueError: MeshLab cannot read it (its message, which names the line).
    """
    pm = _pm()
    ms = pm.MeshSet()
    try:
        ms.load_new_mesh(path)
    except pm.PyMeshLabException as e:
        text = " ".join(str(e).split())
        raise ValueError(text.split("Error details:", 1)[-1].strip(" -")) from e   # the line it stopped at
    return from_meshset(ms)


def merge_close_vertices(ms, threshold: float) -> None:
    _filter(ms, "meshing_merge_close_vertices", "merge_close_vertices")(threshold=_absolute(threshold))


def remove_duplicate_vertices(ms) -> None:
    _filter(ms, "meshing_remove_duplicate_vertices", "remove_duplicate_vertices")()


def remove_duplicate_faces(ms) -> None:
    _filter(ms, "meshing_remove_duplicate_faces", "remove_duplicate_faces")()


def remove_zero_area_faces(ms) -> None:
    _filter(ms, "meshing_remove_null_faces", "remove_zero_area_faces")()


def remove_unreferenced_vertices(ms) -> None:
    _filter(ms, "meshing_remove_unreferenced_vertices", "remove_unreferenced_vertices")()


def repair_non_manifold(ms) -> None:
    """Remove faces on non-manifold edges, then split non-manifold vertices."""
    _filter(ms, "meshing_repair_non_manifold_edges", "repair_non_manifold_edges_by_removing_faces")(method=0)
    _filter(ms, "meshing_repair_non_manifold_vertices", "repair_non_manifold_vertices_by_splitting")(
        vertdispratio=0)


def reorient_coherently(ms) -> None:
    """Wind every face of each connected piece the same way round (needs a manifold mesh),
    where some edge is traversed the same way by both its faces (the filter costs 1.5 s on a
    1.2M-face scan; the check, 0.3 s)."""
    from .structures import winding_conflicts

    if winding_conflicts(np.asarray(ms.current_mesh().face_matrix(), dtype=np.int64)):
        _filter(ms, "meshing_re_orient_faces_coherently", "re_orient_all_faces_coherentely")()


def close_holes(ms, max_hole_edges: int) -> None:
    _filter(ms, "meshing_close_holes", "close_holes")(maxholesize=int(max_hole_edges), selfintersection=False)


def decimate(ms, target_faces: int) -> None:
    _filter(ms, "meshing_decimation_quadric_edge_collapse", "simplification_quadric_edge_collapse_decimation")(
        targetfacenum=int(target_faces), preserveboundary=True, preservenormal=True, optimalplacement=True,
        autoclean=True)


def isotropic_remesh(ms, target_edge_length: float, iterations: int = 5) -> None:
    _filter(ms, "meshing_isotropic_explicit_remeshing", "remeshing_isotropic_explicit_remeshing")(
        iterations=int(iterations), targetlen=_absolute(target_edge_length))


def taubin_smooth(ms, steps: int, lambda_: float = 0.5, mu: float = -0.53) -> None:
    _filter(ms, "apply_coord_taubin_smoothing", "taubin_smoothing")(lambda_=float(lambda_), mu=float(mu),
                                                                     stepsmoothnum=int(steps))
