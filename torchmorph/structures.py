"""Core data holders: :class:`Mesh` and :class:`Landmarks`.

Both are thin dataclasses over tensors. They validate on construction, never move data
between devices on their own, and convert to and from ``trimesh``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor

from ._checks import bounding_box_diagonal, check_faces, check_finite, check_points
from .errors import LandmarkError, MeshError, ShapeError


def _as_tensor(x, dtype=None) -> Tensor:
    if isinstance(x, Tensor):
        return x if dtype is None else x.to(dtype)
    arr = np.asarray(x)
    t = torch.from_numpy(np.ascontiguousarray(arr))
    return t if dtype is None else t.to(dtype)


@dataclass
class Mesh:
    """A triangle mesh.

    Attributes:
        vertices: ``(N, 3)`` float tensor.
        faces: ``(F, 3)`` int64 tensor of 0-based vertex ids (``F`` may be 0: a point cloud).
        normals: optional ``(N, 3)`` per-vertex normals.
    """

    vertices: Tensor
    faces: Tensor
    normals: Optional[Tensor] = None

    def __post_init__(self):
        self.vertices = _as_tensor(self.vertices)
        if not self.vertices.is_floating_point():
            self.vertices = self.vertices.to(torch.get_default_dtype())
        faces = _as_tensor(self.faces)
        if faces.numel() == 0:
            faces = faces.reshape(0, 3)
        self.faces = faces.to(torch.int64)
        check_points(self.vertices, "mesh vertices", batched=False)
        if self.vertices.shape[0] == 0:
            raise MeshError("mesh has no vertices")
        check_finite(self.vertices, "mesh vertices")
        check_faces(self.faces, self.vertices.shape[0])
        if self.normals is not None:
            self.normals = _as_tensor(self.normals, self.vertices.dtype)
            if self.normals.shape != self.vertices.shape:
                raise ShapeError("normals must match vertices", tuple(self.vertices.shape),
                                 self.normals.shape)

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def device(self) -> torch.device:
        return self.vertices.device

    def to(self, *args, **kwargs) -> "Mesh":
        """Return a copy moved/cast like ``Tensor.to`` (faces keep int64)."""
        v = self.vertices.to(*args, **kwargs)
        return Mesh(v, self.faces.to(v.device),
                    None if self.normals is None else self.normals.to(*args, **kwargs))

    def with_vertices(self, vertices: Tensor) -> "Mesh":
        """The same topology with new vertex positions ``(N, 3)`` (normals dropped)."""
        return Mesh(vertices, self.faces)

    def submesh(self, keep: Tensor, drop_unreferenced: bool = False) -> tuple["Mesh", Tensor]:
        """The mesh of the vertices where ``keep`` ``(N,)`` is True and the faces whose three
        corners are all kept (normals dropped).

        Args:
            drop_unreferenced: also drop kept vertices that no kept face uses.

        Returns:
            ``(mesh, ids)``: ``ids`` the old index of each new vertex, in the old order.
        """
        keep = torch.as_tensor(keep, dtype=torch.bool, device=self.faces.device)
        faces = self.faces[keep[self.faces].all(1)] if self.num_faces else self.faces
        if drop_unreferenced:
            keep = torch.zeros_like(keep)
            keep[faces.reshape(-1)] = True
        ids = torch.nonzero(keep).reshape(-1)
        remap = torch.full((self.num_vertices,), -1, dtype=torch.int64, device=self.faces.device)
        remap[ids] = torch.arange(ids.numel(), device=self.faces.device)
        return Mesh(self.vertices[ids], remap[faces]), ids

    def vertex_normals(self) -> Tensor:
        """Area-weighted unit vertex normals ``(N, 3)`` (the stored ones if present)."""
        if self.normals is not None:
            return self.normals
        return compute_vertex_normals(self.vertices, self.faces)

    def bounding_box_diagonal(self) -> float:
        """Length of the axis-aligned bounding box diagonal, in the mesh's units."""
        return bounding_box_diagonal(self.vertices)

    @classmethod
    def from_trimesh(cls, mesh, dtype: torch.dtype = torch.float32) -> "Mesh":
        """Build from a ``trimesh.Trimesh`` without touching its vertex order."""
        v = torch.as_tensor(np.asarray(mesh.vertices), dtype=dtype)
        f = torch.as_tensor(np.asarray(mesh.faces, dtype=np.int64))
        return cls(v, f)

    def to_trimesh(self):
        """Convert to ``trimesh.Trimesh`` (``process=False``: nothing is merged)."""
        import trimesh

        return trimesh.Trimesh(self.vertices.detach().cpu().double().numpy(),
                               self.faces.detach().cpu().numpy(), process=False)


def compute_face_normals(vertices: Tensor, faces: Tensor, normalize: bool = True) -> Tensor:
    """Face normals ``(F, 3)``: unit (default) or scaled by twice the triangle area."""
    tri = vertices[faces]                                        # (F, 3, 3)
    n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1)
    return torch.nn.functional.normalize(n, dim=-1) if normalize else n


def compute_vertex_normals(vertices: Tensor, faces: Tensor) -> Tensor:
    """Area-weighted unit vertex normals.

    Args:
        vertices: ``(N, 3)``.
        faces: ``(F, 3)``.

    Returns:
        ``(N, 3)`` unit normals (zero for vertices in no face).
    """
    fn = compute_face_normals(vertices, faces, normalize=False)  # 2 * area * n
    vn = torch.zeros_like(vertices).index_add_(0, faces.reshape(-1), fn.repeat_interleave(3, 0))
    return torch.nn.functional.normalize(vn, dim=-1)


def orientation_sign(vertices: Tensor, faces: Tensor) -> float:
    """``+1.0`` when the faces' normals point away from the mesh's centroid on the whole (the
    outward orientation of a face or a head scan), ``-1.0`` when they point inward: the sign of
    ``sum_f area_f n_f . (centroid_f - centroid)``. Scanners and exporters differ in winding; two
    meshes whose signs differ have opposite normals, and a normal test between them must flip one.
    On a large mesh every ``F // 100,000``-th face is enough."""
    faces = faces[:: max(1, faces.shape[0] // 100_000)]
    fn = compute_face_normals(vertices, faces, normalize=False)              # 2 * area * n
    fc = vertices[faces].mean(1)
    c = (fc * fn.norm(dim=-1, keepdim=True)).sum(0) / fn.norm(dim=-1).sum().clamp_min(1e-30)
    return 1.0 if float((fn * (fc - c)).sum()) >= 0 else -1.0


def winding_conflicts(faces) -> int:
    """Directed edges ``(a, b)`` that two faces of ``faces (F, 3)`` (array or tensor) share:
    there the two faces wind opposite ways round (on a coherently wound mesh a shared edge runs
    ``a -> b`` in one face and ``b -> a`` in the other), so their normals disagree. A face that
    appears twice (in the same cyclic order) is counted once. 0.3 s on 1.2M faces."""
    f = faces.detach().cpu().numpy() if isinstance(faces, Tensor) else np.asarray(faces)
    if f.size == 0:
        return 0
    f = f.astype(np.int64)
    n = _directed_edge_repeats(f)
    if n:                                   # only then pay for dropping repeated faces
        n = _directed_edge_repeats(_unique_faces(f))
    return n


def _directed_edge_repeats(f: np.ndarray) -> int:
    key = f.reshape(-1) * (int(f.max()) + 1) + np.roll(f, -1, axis=1).reshape(-1)
    key.sort()
    return int((key[1:] == key[:-1]).sum())


def _unique_faces(f: np.ndarray) -> np.ndarray:
    """``f`` without repeats of a face in the same cyclic order (``(a, b, c)``, ``(b, c, a)``)."""
    shift = f.argmin(axis=1)
    rot = np.take_along_axis(f, (shift[:, None] + np.arange(3)) % 3, axis=1)
    return np.unique(np.ascontiguousarray(rot), axis=0)


@dataclass
class Landmarks:
    """A set of named 3-D landmarks.

    Attributes:
        points: ``(L, 3)`` float tensor.
        names: optional tuple of ``L`` unique names.
        vertex_ids: optional ``(L,)`` int64 vertex ids when the landmarks are mesh vertices.
    """

    points: Tensor
    names: Optional[tuple] = None
    vertex_ids: Optional[Tensor] = None

    def __post_init__(self):
        self.points = _as_tensor(self.points)
        if not self.points.is_floating_point():
            self.points = self.points.to(torch.get_default_dtype())
        check_points(self.points, "landmark points", batched=False)
        check_finite(self.points, "landmark points")
        if self.names is not None:
            self.names = tuple(str(n) for n in self.names)
            if len(self.names) != len(self):
                raise LandmarkError(f"{len(self.names)} names given for {len(self)} landmarks")
            if len(set(self.names)) != len(self.names):
                dup = sorted({n for n in self.names if self.names.count(n) > 1})
                raise LandmarkError(f"landmark names must be unique, repeated: {dup}")
        if self.vertex_ids is not None:
            self.vertex_ids = _as_tensor(self.vertex_ids).to(torch.int64).reshape(-1)
            if self.vertex_ids.shape[0] != len(self):
                raise LandmarkError(f"{self.vertex_ids.shape[0]} vertex ids for {len(self)} landmarks")

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @classmethod
    def from_vertex_ids(cls, mesh: Mesh, vertex_ids, names: Optional[Sequence[str]] = None) -> "Landmarks":
        """Landmarks at vertices ``vertex_ids`` ``(L,)`` of ``mesh``.

        Raises:
            LandmarkError: an id is outside ``[0, N)``.
        """
        ids = _as_tensor(vertex_ids).to(torch.int64).reshape(-1)
        if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= mesh.num_vertices):
            raise LandmarkError(f"landmark vertex ids must lie in [0, {mesh.num_vertices - 1}], "
                                f"found range [{int(ids.min())}, {int(ids.max())}]")
        return cls(mesh.vertices[ids.to(mesh.device)], names, ids)

    def select(self, keys: Sequence[Union[int, str]]) -> "Landmarks":
        """A subset, by names or by integer indices, in the order given.

        Raises:
            LandmarkError: an unknown name, or an index out of range.
        """
        idx = []
        for k in keys:
            if isinstance(k, str):
                if self.names is None or k not in self.names:
                    raise LandmarkError(f"no landmark named {k!r}; known: "
                                        f"{list(self.names) if self.names else 'none (unnamed)'}")
                idx.append(self.names.index(k))
            else:
                i = int(k)
                if not -len(self) <= i < len(self):
                    raise LandmarkError(f"landmark index {i} out of range for {len(self)} landmarks")
                idx.append(i % len(self))
        it = torch.as_tensor(idx, dtype=torch.int64)
        return Landmarks(self.points[it.to(self.points.device)],
                         None if self.names is None else tuple(self.names[i] for i in idx),
                         None if self.vertex_ids is None else self.vertex_ids[it])

    def matched_to(self, names: Optional[Sequence[str]], context: str = "") -> "Landmarks":
        """These landmarks in the order of ``names`` (another set's) when both sets are named:
        matched by name, extra ones dropped. Unnamed on either side: unchanged (matched by order).

        Raises:
            LandmarkError: a name of ``names`` missing here; its message starts with ``context``.
        """
        if not names or not self.names or tuple(self.names) == tuple(names):
            return self
        try:
            return self.select(names)
        except LandmarkError as e:
            raise LandmarkError(f"{context}{e}") from e

    def with_points(self, points: Tensor) -> "Landmarks":
        """Same names, new positions ``(L, 3)`` (vertex ids dropped)."""
        return Landmarks(points, self.names)

    def to(self, *args, **kwargs) -> "Landmarks":
        return replace(self, points=self.points.to(*args, **kwargs))
