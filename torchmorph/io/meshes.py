"""Mesh files: OBJ, PLY (ascii/binary), STL, OFF, through trimesh.

Vertex order is always the file's: nothing is merged, no seams are split.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..errors import FileFormatError, MissingFileError, TorchmorphError
from ..structures import Mesh
from ._atomic import atomic_path

MESH_EXTENSIONS = (".obj", ".ply", ".stl", ".off")


def _extension(path: Path, allowed) -> str:
    ext = path.suffix.lower()
    if ext not in allowed:
        raise FileFormatError(path, f"unknown extension {ext!r}; expected one of {', '.join(allowed)}")
    return ext


def load_mesh(path, dtype: torch.dtype = torch.float32) -> Mesh:
    """Read a triangle mesh, keeping the file's vertex order.

    Args:
        path: ``.obj``, ``.ply``, ``.stl`` or ``.off`` file.
        dtype: floating dtype of the vertices.

    Returns:
        :class:`Mesh` with ``(N, 3)`` vertices and ``(F, 3)`` faces.

    Raises:
        MissingFileError: the file does not exist.
        FileFormatError: unknown extension, unreadable/corrupt or empty file, NaN/inf
            coordinates or face indices out of range (the message names the file).
    """
    import trimesh

    path = Path(path)
    ext = _extension(path, MESH_EXTENSIONS)
    if not path.is_file():
        raise MissingFileError(path, "mesh file")
    if path.stat().st_size == 0:
        raise FileFormatError(path, "file is empty")
    try:
        loaded = trimesh.load(str(path), file_type=ext[1:], process=False, maintain_order=True,
                              force="mesh", skip_materials=True)
    except Exception as e:  # trimesh raises many types on corrupt input
        raise FileFormatError(path, f"cannot parse as {ext[1:].upper()} ({type(e).__name__}: {e})") from e
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64)
    if vertices.size == 0:
        raise FileFormatError(path, "mesh has no vertices")
    try:
        return Mesh(torch.from_numpy(vertices).to(dtype), torch.from_numpy(faces.reshape(-1, 3)))
    except TorchmorphError as e:
        raise FileFormatError(path, str(e)) from e


def save_mesh(path, mesh: Mesh, *, binary: bool = True, vertex_colors=None) -> None:
    """Write ``mesh`` atomically; the format follows the extension.

    Args:
        path: ``.obj``, ``.ply``, ``.stl`` or ``.off``.
        mesh: the mesh.
        binary: PLY/STL encoding (ascii when False).
        vertex_colors: optional ``(N, 3|4)`` uint8 colours (PLY/OFF/OBJ).

    Raises:
        FileFormatError: unknown extension or a writer failure.
    """
    import trimesh

    path = Path(path)
    ext = _extension(path, MESH_EXTENSIONS)
    tm = trimesh.Trimesh(mesh.vertices.detach().cpu().double().numpy(),
                         mesh.faces.detach().cpu().numpy(), process=False)
    if vertex_colors is not None:
        tm.visual.vertex_colors = np.asarray(vertex_colors)
    kwargs = {}
    if ext == ".ply":
        kwargs["encoding"] = "binary" if binary else "ascii"
    elif ext == ".obj":
        kwargs.update(include_normals=False, include_texture=False)
    try:
        data = tm.export(file_type=ext[1:], **kwargs)
    except Exception as e:
        raise FileFormatError(path, f"cannot write ({type(e).__name__}: {e})") from e
    with atomic_path(path) as tmp:
        mode = "wb" if isinstance(data, (bytes, bytearray)) else "w"
        with open(tmp, mode) as f:
            f.write(data)
