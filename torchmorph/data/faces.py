"""Procedural face-like surfaces on one shared topology (no external data needed).

Every face is a smooth height field over the same ``(u, v)`` grid (an oval in ``[-1, 1]^2``),
``x = half_width(v) * u``, ``y = half_height * v``, ``z = depth(u, v)``: an ellipsoidal base
plus anatomical features (nose, eye sockets, brows, cheeks, lips, chin) placed at fixed grid
positions. Vertex ``i`` is therefore the same anatomical point on every face: their dense
correspondence is known exactly, and so are the 23 control points (fixed vertex ids).
Units: millimetres. +y up, the face looks along +z, +x is the subject's left.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Optional

import numpy as np
import torch
from torch import Tensor

from ..structures import Landmarks, Mesh


@dataclass
class FaceParameters:
    """The anatomical parameters of a procedural face (mm unless noted)."""

    head_width: float = 150.0        # ear to ear
    head_height: float = 190.0       # chin to hairline
    face_depth: float = 75.0         # side of the head to the cheek front
    nose_length: float = 1.0         # relative vertical extent of the nose
    nose_width: float = 1.0          # relative
    nose_projection: float = 22.0    # tip above the cheek surface
    eye_socket_depth: float = 9.0
    brow_ridge: float = 5.0
    cheek_fullness: float = 6.0
    lip_fullness: float = 5.0
    chin_projection: float = 7.0
    jaw_width: float = 0.25          # relative narrowing of the lower face

    @classmethod
    def names(cls) -> tuple:
        return tuple(f.name for f in fields(cls))

    def to_array(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in self.names()])


#: Relative standard deviation of each parameter across the population.
PARAMETER_SPREAD = dict(head_width=0.06, head_height=0.06, face_depth=0.08, nose_length=0.10, nose_width=0.12,
                        nose_projection=0.15, eye_socket_depth=0.2, brow_ridge=0.25, cheek_fullness=0.25,
                        lip_fullness=0.2, chin_projection=0.25, jaw_width=0.25)

#: The 23 control points as (name, u, v) positions on the grid (subject's right at u < 0).
CONTROL_POINTS = (
    ("right_ear", -0.93, 0.05), ("chin", 0.0, -0.80), ("left_ear", 0.93, 0.05),
    ("right_brow_outer", -0.50, 0.36), ("right_brow_inner", -0.14, 0.34),
    ("left_brow_inner", 0.14, 0.34), ("left_brow_outer", 0.50, 0.36),
    ("nasion", 0.0, 0.24), ("nose_tip", 0.0, -0.08), ("right_alar", -0.11, -0.13), ("left_alar", 0.11, -0.13),
    ("right_eye_outer", -0.46, 0.20), ("right_eye_top", -0.31, 0.245), ("right_eye_inner", -0.16, 0.20),
    ("right_eye_bottom", -0.31, 0.155), ("left_eye_inner", 0.16, 0.20), ("left_eye_top", 0.31, 0.245),
    ("left_eye_outer", 0.46, 0.20), ("left_eye_bottom", 0.31, 0.155),
    ("mouth_right", -0.19, -0.38), ("upper_lip", 0.0, -0.33), ("mouth_left", 0.19, -0.38),
    ("lower_lip", 0.0, -0.44),
)
NOSE_TIP = "nose_tip"


def _g(u, v, cu, cv, su, sv):
    return np.exp(-0.5 * (((u - cu) / su) ** 2 + ((v - cv) / sv) ** 2))


@dataclass
class FaceTopology:
    """The shared grid: ``uv (N, 2)``, ``faces (F, 3)``, control ``landmark_ids (23,)``."""

    uv: np.ndarray
    faces: Tensor
    landmark_ids: Tensor
    landmark_names: tuple

    @property
    def num_vertices(self) -> int:
        return len(self.uv)

    @property
    def nose_tip_id(self) -> int:
        return int(self.landmark_ids[self.landmark_names.index(NOSE_TIP)])


def face_topology(resolution: int = 96) -> FaceTopology:
    """The shared oval grid with ``resolution`` columns (rows scale with the aspect ratio)."""
    nu, nv = resolution, int(round(resolution * 1.15))
    u, v = np.meshgrid(np.linspace(-1, 1, nu), np.linspace(-1, 1, nv))
    inside = (u / 0.97) ** 2 + (v / 0.97) ** 2 * np.where(v > 0, 0.9, 1.0) <= 1.0
    idx = np.full(u.shape, -1)
    idx[inside] = np.arange(inside.sum())
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    f1 = np.stack([a, b, d], -1).reshape(-1, 3)      # counter-clockwise seen from +z
    f2 = np.stack([a, d, c], -1).reshape(-1, 3)
    faces = np.concatenate([f1, f2])
    faces = faces[(faces >= 0).all(1)]
    uv = np.stack([u[inside], v[inside]], 1)
    ids, names = [], []
    for name, cu, cv in CONTROL_POINTS:
        ids.append(int(np.argmin((uv[:, 0] - cu) ** 2 + (uv[:, 1] - cv) ** 2)))
        names.append(name)
    shared = [(names[ids.index(i)], n) for i, n in zip(ids, names) if ids.index(i) != names.index(n)]
    if shared:                          # every grid of 19 columns or more keeps them apart (checked to 400)
        raise ValueError(f"a face grid of {resolution} columns is too coarse: control points {shared[0][0]!r} and "
                         f"{shared[0][1]!r} fall on one vertex ({len(shared)} such); use at least 19 columns")
    return FaceTopology(uv, torch.from_numpy(faces), torch.tensor(ids), tuple(names))


def face_vertices(topology: FaceTopology, params: FaceParameters) -> np.ndarray:
    """Vertex positions ``(N, 3)`` (mm) of the face with ``params`` on ``topology``."""
    p = params
    u, v = topology.uv[:, 0], topology.uv[:, 1]
    taper = 1.0 - p.jaw_width * np.clip(-v, 0, None) ** 2
    x = 0.5 * p.head_width * u * taper
    y = 0.5 * p.head_height * v
    r2 = np.clip(1 - u ** 2, 0, None)
    z = p.face_depth * np.sqrt(r2) * (1 - 0.25 * v ** 2) - 0.35 * p.face_depth * np.clip(v - 0.4, 0, None) ** 2
    # nose: a ridge from the nasion to the tip, then back to the lip
    nl = p.nose_length
    top, tip, base = 0.24, 0.24 - 0.32 * nl, 0.24 - 0.40 * nl
    prof = np.where(v > tip, np.clip((top + 0.04 - v) / (top + 0.04 - tip), 0, 1) ** 1.3,
                    np.clip((v - base) / (tip - base), 0, 1) ** 0.6)
    width = (0.06 + 0.08 * np.clip((top - v) / (top - tip), 0, 1.3)) * p.nose_width
    z += p.nose_projection * prof * np.exp(-0.5 * (u / width) ** 2)
    z += 0.25 * p.nose_projection * _g(u, v, -0.11, tip - 0.04, 0.05 * p.nose_width, 0.04)  # alae
    z += 0.25 * p.nose_projection * _g(u, v, 0.11, tip - 0.04, 0.05 * p.nose_width, 0.04)
    for s in (-1, 1):
        z -= p.eye_socket_depth * _g(u, v, s * 0.31, 0.2, 0.13, 0.075)
        z += 0.35 * p.eye_socket_depth * _g(u, v, s * 0.31, 0.2, 0.07, 0.035)      # eyeball
        z += p.brow_ridge * _g(u, v, s * 0.3, 0.34, 0.2, 0.05)
        z += p.cheek_fullness * _g(u, v, s * 0.42, -0.06, 0.14, 0.14)
    z += p.lip_fullness * _g(u, v, 0, -0.33, 0.17, 0.035)
    z += 0.9 * p.lip_fullness * _g(u, v, 0, -0.44, 0.15, 0.04)
    z -= 0.5 * p.lip_fullness * _g(u, v, 0, -0.385, 0.16, 0.012)                   # mouth line
    z += p.chin_projection * _g(u, v, 0, -0.72, 0.16, 0.1)
    return np.stack([x, y, z], 1)


def random_parameters(n: int, seed: Optional[int] = None, spread: float = 1.0) -> list:
    """``n`` parameter sets drawn around the defaults (relative Gaussian spread, clipped at 3 sd)."""
    rng = np.random.default_rng(seed)
    base = FaceParameters()
    out = []
    for _ in range(n):
        vals = {}
        for name in FaceParameters.names():
            z = np.clip(rng.normal(), -3, 3)
            vals[name] = getattr(base, name) * (1 + spread * PARAMETER_SPREAD[name] * z)
        out.append(FaceParameters(**vals))
    return out


@dataclass
class FacePopulation:
    """Faces in dense correspondence: ``vertices (S, N, 3)`` on one ``topology``."""

    vertices: Tensor
    topology: FaceTopology
    parameters: list

    def mesh(self, i: int) -> Mesh:
        return Mesh(self.vertices[i], self.topology.faces)

    def landmarks(self, i: int) -> Landmarks:
        ids = self.topology.landmark_ids
        return Landmarks(self.vertices[i][ids], self.topology.landmark_names, ids)


def procedural_faces(n: int, seed: Optional[int] = None, resolution: int = 96, spread: float = 1.0,
                     dtype: torch.dtype = torch.float32) -> FacePopulation:
    """A population of ``n`` procedural faces in dense correspondence (see the module doc)."""
    topo = face_topology(resolution)
    params = random_parameters(n, seed, spread)
    verts = np.stack([face_vertices(topo, p) for p in params])
    return FacePopulation(torch.from_numpy(verts).to(dtype), topo, params)
