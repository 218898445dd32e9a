"""A Cyberware-3030-style cylindrical range scanner with exact ground truth.

The scanner turns about a vertical (+y) axis: ``n_angles`` ray columns per 360 degrees and
``n_heights`` rows, every ray horizontal and pointing at the axis. The first surface hit of
each ray (largest radius) becomes a scan vertex, the range grid is triangulated, and no
triangle spans a depth jump. Hits are found by rasterising the source triangles in
(angle, height) space with a z-buffer on the radius, then intersecting each ray exactly with
its winning triangle, so every scan vertex is known as (source face, barycentric coordinates).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from ..align import SimilarityTransform
from ..errors import MeshError
from ..io.meshes import grid_faces
from ..structures import Landmarks, Mesh


@dataclass
class SimulatedScan:
    """A simulated raw scan and its ground truth.

    Attributes:
        mesh: the scan, in scan coordinates (after ``transform``).
        source_face: ``(N,)`` int64 source-mesh triangle each scan vertex sampled (-1 for
            vertices of floating pieces, which sample nothing).
        barycentric: ``(N, 3)`` barycentric coordinates in that triangle.
        transform: source -> scan similarity (``mesh ~= transform(source surface points)``).
        landmarks: landmarks with picking noise, in scan coordinates (None if none were given).
        true_landmarks: the noise-free landmarks, in scan coordinates.
        outlier: ``(N,)`` bool, the vertex is a spike or on a floating piece.
        grid_index: ``(N, 2)`` int64 (row, column) of each vertex in the range grid.
    """

    mesh: Mesh
    source_face: Tensor
    barycentric: Tensor
    transform: SimilarityTransform
    landmarks: Optional[Landmarks]
    true_landmarks: Optional[Landmarks]
    outlier: Tensor
    grid_index: Tensor

    def true_points(self, source: Mesh) -> Tensor:
        """The source surface point ``(N, 3)`` each scan vertex sampled, mapped into scan
        coordinates (NaN for floating-piece vertices)."""
        return sampled_points(source, self.source_face, self.barycentric, self.transform)


def sampled_points(source: Mesh, face: Tensor, bary: Tensor, transform: Optional[SimilarityTransform] = None):
    """``sum_k bary_k V[F[face, k]]`` ``(N, 3)``, optionally transformed; NaN where ``face < 0``."""
    V = source.vertices.double()
    f = face.clamp_min(0)
    p = (bary.double()[:, :, None] * V[source.faces[f]]).sum(1)
    p[face < 0] = float("nan")
    if transform is not None:
        p = transform.to(torch.float64).apply(p)
    return p


def _random_rotation(max_deg: float, rng: np.random.Generator) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = math.radians(max_deg) * rng.uniform(-1, 1)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K


def _candidates(V: np.ndarray, F: np.ndarray, axis, n_angles: int, n_heights: int, y0: float, y1: float,
                max_incidence_deg: float):
    """(triangle, row, column) pairs whose (angle, height) footprint covers the pixel centre,
    with a margin; front-facing triangles only."""
    ax, az = axis
    th = np.arctan2(V[:, 0] - ax, V[:, 2] - az)
    u = (th + np.pi) / (2 * np.pi) * n_angles - 0.5                # column coordinate
    w = (V[:, 1] - y0) / (y1 - y0) * (n_heights - 1)               # row coordinate
    tu, tw = u[F], w[F]                                            # (F, 3)
    wrap = tu.max(1) - tu.min(1) > n_angles / 2
    tu[wrap] = np.where(tu[wrap] < n_angles / 2, tu[wrap] + n_angles, tu[wrap])
    # front-facing only: triangle normal against the ray (ray direction -radial)
    tri = V[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-300
    c = tri.mean(1)
    radial = np.stack([c[:, 0] - ax, np.zeros(len(c)), c[:, 2] - az], 1)
    radial /= np.linalg.norm(radial, axis=1, keepdims=True) + 1e-300
    facing = (n * radial).sum(1) > math.cos(math.radians(max_incidence_deg))
    j0, j1 = np.ceil(tu.min(1)).astype(np.int64), np.floor(tu.max(1)).astype(np.int64)
    i0, i1 = np.ceil(tw.min(1)).astype(np.int64), np.floor(tw.max(1)).astype(np.int64)
    i0, i1 = np.maximum(i0, 0), np.minimum(i1, n_heights - 1)
    nj, ni = j1 - j0 + 1, i1 - i0 + 1
    ok = facing & (nj > 0) & (ni > 0)
    t_idx = np.nonzero(ok)[0]
    cnt = (nj * ni)[t_idx]
    pair_t = np.repeat(t_idx, cnt)
    local = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    pj = j0[pair_t] + local % nj[pair_t]
    pi = i0[pair_t] + local // nj[pair_t]
    # 2-D barycentrics of the pixel centre in the triangle
    a_u, a_w = tu[pair_t, 0], tw[pair_t, 0]
    e1u, e1w = tu[pair_t, 1] - a_u, tw[pair_t, 1] - a_w
    e2u, e2w = tu[pair_t, 2] - a_u, tw[pair_t, 2] - a_w
    du, dw = pj - a_u, pi - a_w
    det = e1u * e2w - e2u * e1w
    det = np.where(np.abs(det) < 1e-12, np.nan, det)
    b1 = (du * e2w - e2u * dw) / det
    b2 = (e1u * dw - du * e1w) / det
    b0 = 1 - b1 - b2
    margin = -0.05                      # generous: the exact test below decides
    inside = (b0 >= margin) & (b1 >= margin) & (b2 >= margin)
    return pair_t[inside], pi[inside], pj[inside] % n_angles


def _intersect(V, F, tri_idx, origin, direction):
    """Exact ray/triangle intersection (Moller-Trumbore): ``(t, barycentric (M, 3))``."""
    t = V[F[tri_idx]]
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    pvec = np.cross(direction, e2)
    det = (e1 * pvec).sum(1)
    inv = 1.0 / np.where(np.abs(det) < 1e-300, 1e-300, det)
    tvec = origin - t[:, 0]
    b1 = (tvec * pvec).sum(1) * inv
    qvec = np.cross(tvec, e1)
    b2 = (direction * qvec).sum(1) * inv
    tt = (e2 * qvec).sum(1) * inv
    return tt, np.stack([1 - b1 - b2, b1, b2], 1)


def _blob_mask(valid: np.ndarray, n: int, radius: Sequence[float], rng) -> np.ndarray:
    """True where a random disc (radius in pixels) removes the sample."""
    H, W = valid.shape
    out = np.zeros_like(valid)
    cand = np.argwhere(valid)
    if n == 0 or len(cand) == 0:
        return out
    ii, jj = np.mgrid[0:H, 0:W]
    for c in cand[rng.choice(len(cand), size=n)]:
        r = rng.uniform(*radius)
        # elongated, rotated blobs look like real drop-outs (eyes, hair, specularities)
        ang, ratio = rng.uniform(0, np.pi), rng.uniform(0.5, 1.0)
        du, dv = jj - c[1], ii - c[0]
        x = du * np.cos(ang) + dv * np.sin(ang)
        y = (-du * np.sin(ang) + dv * np.cos(ang)) / ratio
        out |= x ** 2 + y ** 2 <= r ** 2
    return out


def frontal_view(vertices: Tensor, resolution: int, distance: float = 1000.0) -> dict:
    """:func:`simulate_scan` settings of a single frontal depth view (a structured-light or
    time-of-flight camera in front of the face) instead of an ear-to-ear turntable scan.

    The scanner's vertical axis is put ``distance`` (source units) behind the face, so its rays
    cross the face nearly parallel (within ``atan(width / 2 distance)``, 4 degrees for a 150 mm
    face at 1 m): one viewpoint, the nose occludes what is behind it, the sides of the head are
    seen at grazing angles and dropped by ``max_incidence_deg``. ``resolution`` columns span
    the face's width.

    Returns:
        ``{"axis": (x, z), "n_angles": int}`` to pass to :func:`simulate_scan`.
    """
    V = vertices.detach().double()
    lo, hi = V.min(0).values, V.max(0).values
    width = float(hi[0] - lo[0])
    axis = (float(0.5 * (lo[0] + hi[0])), float(lo[2]) - distance)
    return {"axis": axis, "n_angles": int(math.ceil(resolution * 2 * math.pi * distance / width))}


def simulate_scan(source: Mesh, landmarks: Optional[Landmarks] = None, *, n_angles: int = 512,
                  n_heights: int = 512, axis: Optional[Sequence[float]] = None,
                  height_range: Optional[Sequence[float]] = None, max_incidence_deg: float = 80.0,
                  depth_jump: float = 4.0, range_noise: float = 0.0, holes: int = 0,
                  hole_radius: Sequence[float] = (3.0, 12.0), spikes: float = 0.0,
                  spike_length: Sequence[float] = (8.0, 25.0), floating_pieces: int = 0,
                  rotation_deg: float = 0.0, scale: Sequence[float] = (1.0, 1.0),
                  translation: float = 0.0, landmark_noise: float = 0.0,
                  seed: Optional[int] = None) -> SimulatedScan:
    """Scan ``source`` as a cylindrical (Cyberware 3030 style) range scanner would.

    Args:
        source: the face/head mesh, +y up, outward normals, in its units (e.g. mm).
        landmarks: optional landmarks on the source (in source coordinates).
        n_angles: ray columns per 360 degrees. n_heights: rows over ``height_range``.
        axis: ``(x, z)`` of the vertical turntable axis; default: the bounding-box centre in x
            and its back (min z) plane, i.e. behind a face mask, inside a head.
        height_range: ``(y_min, y_max)``; default the source's extent in y.
        max_incidence_deg: surfaces seen at a steeper angle than this are not captured.
        depth_jump: no triangle spans a radius difference above ``depth_jump`` times the local
            sample spacing.
        range_noise: std of Gaussian noise along each ray (source units).
        holes: number of random elliptic drop-outs; ``hole_radius``: their radius range in pixels.
        spikes: fraction of vertices shot along their ray by ``spike_length`` (range, in units
            of the median sample spacing), in either direction.
        floating_pieces: small disconnected patches of scan floating 20-60 spacings off the face.
        rotation_deg, scale, translation: random similarity applied to the result (rotation
            about a random axis by up to ``rotation_deg``, scale uniform in ``scale``,
            translation up to ``translation`` per axis, in source units times scale).
        landmark_noise: picking noise std (source units) added to the landmarks.
        seed: RNG seed.

    Returns:
        :class:`SimulatedScan`.

    Raises:
        MeshError: the source has no faces, or no ray hits it.
    """
    rng = np.random.default_rng(seed)
    V = source.vertices.detach().cpu().double().numpy()
    F = source.faces.cpu().numpy()
    if len(F) == 0:
        raise MeshError("cannot scan a mesh without faces")
    lo, hi = V.min(0), V.max(0)
    ax, az = (0.5 * (lo[0] + hi[0]), lo[2]) if axis is None else axis
    y0, y1 = (lo[1], hi[1]) if height_range is None else height_range
    ii, jj, tri, bary, dirs = _first_hits(V, F, (ax, az), n_angles, n_heights, y0, y1, max_incidence_deg)
    pts = (bary[:, :, None] * V[F[tri]]).sum(1)
    valid = np.zeros((n_heights, n_angles), dtype=bool)
    valid[ii, jj] = True
    rho = np.full(valid.shape, np.nan)
    rho[ii, jj] = np.hypot(pts[:, 0] - ax, pts[:, 2] - az)
    spacing = np.maximum(rho * 2 * np.pi / n_angles, (y1 - y0) / (n_heights - 1))
    if holes:
        drop = _blob_mask(valid, holes, hole_radius, rng)
        valid &= ~drop
    keep = valid[ii, jj]
    ii, jj, tri, bary, pts, dirs = ii[keep], jj[keep], tri[keep], bary[keep], pts[keep], dirs[keep]
    rho[~valid] = np.nan
    faces = grid_faces(valid, np.nan_to_num(rho, nan=0.0), depth_jump * spacing, wrap=True)
    h = float(np.nanmedian(spacing[valid]))
    pts, outlier = _range_errors(pts, dirs, range_noise, spikes, spike_length, h, rng)
    pts, faces, tri, bary, outlier, grid = _add_floating(pts, faces, tri, bary, outlier,
                                                         np.stack([ii, jj], 1), dirs, floating_pieces, h, rng)
    T = _random_similarity(rotation_deg, scale, translation, rng)     # into the scan's frame
    dtype = source.vertices.dtype
    mesh = Mesh(T.apply(torch.from_numpy(pts)).to(dtype), torch.from_numpy(faces))
    lm = true_lm = None
    if landmarks is not None:
        P = landmarks.points.detach().cpu().double()
        noisy = P + landmark_noise * torch.from_numpy(rng.normal(size=tuple(P.shape)))
        lm = Landmarks(T.apply(noisy).to(dtype), landmarks.names)
        true_lm = Landmarks(T.apply(P).to(dtype), landmarks.names)
    return SimulatedScan(mesh, torch.from_numpy(tri), torch.from_numpy(bary).to(dtype), T.to(dtype), lm, true_lm,
                         torch.from_numpy(outlier), torch.from_numpy(grid))


def _first_hits(V: np.ndarray, F: np.ndarray, axis, n_angles: int, n_heights: int, y0: float, y1: float,
                max_incidence_deg: float) -> tuple:
    """Every ray's first hit (z-buffer: the smallest ``t`` wins), in row-major grid order:
    ``(row, column, triangle, barycentric (K, 3), ray direction (K, 3))``.

    Raises:
        MeshError: no ray hits the mesh.
    """
    ax, az = axis
    cand_t, cand_i, cand_j = _candidates(V, F, (ax, az), n_angles, n_heights, y0, y1, max_incidence_deg)
    theta_c = -np.pi + (cand_j + 0.5) * 2 * np.pi / n_angles
    big = 10 * np.abs(V - [ax, 0, az]).max()
    d_c = np.stack([-np.sin(theta_c), np.zeros_like(theta_c), -np.cos(theta_c)], 1)
    o_c = np.stack([ax + big * np.sin(theta_c), y0 + cand_i * (y1 - y0) / (n_heights - 1),
                    az + big * np.cos(theta_c)], 1)
    t_hit, b_hit = _intersect(V, F, cand_t, o_c, d_c)
    hit = (b_hit >= -1e-12).all(1) & (t_hit > 0)
    key = (cand_i * n_angles + cand_j)[hit]
    order = np.lexsort((t_hit[hit], key))
    first = np.ones(len(order), dtype=bool)
    first[1:] = key[order][1:] != key[order][:-1]
    win = np.nonzero(hit)[0][order[first]]
    if len(win) == 0:
        raise MeshError("no scanner ray hits the source mesh")
    ii, jj = cand_i[win], cand_j[win]
    order = np.lexsort((jj, ii))                                     # row-major vertex order
    win, ii, jj = win[order], ii[order], jj[order]
    bary = b_hit[win].clip(0, None)
    bary /= bary.sum(1, keepdims=True)
    return ii, jj, cand_t[win], bary, d_c[win]


def _range_errors(pts: np.ndarray, dirs: np.ndarray, range_noise: float, spikes: float, spike_length, h: float,
                  rng) -> tuple:
    """Gaussian range noise along each ray, then spikes (a ``spikes`` fraction of the points
    shot along their ray by ``spike_length`` times the spacing ``h``, either way):
    ``(points, spike mask)``."""
    if range_noise:
        pts = pts + dirs * rng.normal(0, range_noise, size=(len(pts), 1))
    outlier = np.zeros(len(pts), dtype=bool)
    if spikes:
        k = rng.random(len(pts)) < spikes
        length = rng.uniform(*spike_length, size=k.sum()) * h * rng.choice([-1, 1], size=k.sum())
        pts[k] += dirs[k] * length[:, None]
        outlier |= k
    return pts, outlier


def _random_similarity(rotation_deg: float, scale, translation: float, rng) -> SimilarityTransform:
    """Rotation about a random axis by up to ``rotation_deg``, scale uniform in ``scale``,
    translation up to ``translation`` per axis (times the scale)."""
    R = _random_rotation(rotation_deg, rng) if rotation_deg else np.eye(3)
    s = rng.uniform(*scale)
    t = rng.uniform(-1, 1, size=3) * translation * s
    return SimilarityTransform(torch.tensor([s], dtype=torch.float64), torch.from_numpy(R)[None],
                               torch.from_numpy(t)[None])


def _add_floating(pts, faces, tri, bary, outlier, grid, dirs, n, h, rng):
    """Copy ``n`` small patches of the scan and float them 20-60 spacings off the surface."""
    if n == 0:
        return pts, faces, tri, bary, outlier, grid
    n0 = len(dirs)                                                  # pick seeds among real samples
    for _ in range(n):
        seed_v = rng.integers(n0)
        d = np.linalg.norm(pts[:n0] - pts[seed_v], axis=1)
        sel = np.nonzero(d < rng.uniform(2, 5) * h)[0]
        remap = np.full(len(pts), -1)
        remap[sel] = np.arange(len(sel)) + len(pts)
        fsel = faces[(remap[faces] >= 0).all(1)]
        offset = -dirs[seed_v] * rng.uniform(20, 60) * h           # toward the scanner
        pts = np.concatenate([pts, pts[sel] + offset])
        faces = np.concatenate([faces, remap[fsel]])
        tri = np.concatenate([tri, np.full(len(sel), -1)])
        bary = np.concatenate([bary, np.full((len(sel), 3), 1 / 3)])
        outlier = np.concatenate([outlier, np.ones(len(sel), dtype=bool)])
        grid = np.concatenate([grid, np.full((len(sel), 2), -1)])
    return pts, faces, tri, bary, outlier, grid
