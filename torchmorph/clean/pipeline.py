"""Scan cleaning: pymeshlab repairs plus torch steps (cropping, spikes, small pieces).

Steps run in a fixed order; each is a keyword argument of :func:`clean_mesh` with a documented
default, and each records vertex/face counts before and after and its time in the report.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor

from ..align.outliers import check_surface_distances
from ..errors import LandmarkError, MeshError
from ..ops import closest_point_on_mesh, nearest_neighbors
from ..structures import Landmarks, Mesh
from .. import _meshlab as ml

Plane = tuple  # (point (3,), normal (3,)): keep where (x - point) . normal >= 0


@dataclass
class StepReport:
    """One cleaning step: name, counts before/after, seconds."""

    name: str
    vertices_before: int
    faces_before: int
    vertices_after: int
    faces_after: int
    seconds: float


@dataclass
class CleanReport:
    """What :func:`clean_mesh` did.

    Attributes:
        steps: one :class:`StepReport` per step run.
        landmark_displacement: per-landmark distance it moved when re-snapped (mesh units).
        seconds: total time.
    """

    steps: list = field(default_factory=list)
    landmark_displacement: Optional[list] = None
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)

    def __str__(self) -> str:
        lines = [f"{'step':<28}{'vertices':>20}{'faces':>20}{'s':>8}"]
        for s in self.steps:
            lines.append(f"{s.name:<28}{s.vertices_before:>9} -> {s.vertices_after:<8}"
                         f"{s.faces_before:>9} -> {s.faces_after:<8}{s.seconds:>8.3f}")
        return "\n".join(lines)


@dataclass
class CleanResult:
    """Result of :func:`clean_mesh`: the cleaned mesh, moved landmarks (or None), the report."""

    mesh: Mesh
    landmarks: Optional[Landmarks]
    report: CleanReport


class _State:
    """Vertices/faces as numpy arrays, with per-step bookkeeping."""

    def __init__(self, v: np.ndarray, f: np.ndarray):
        self.v, self.f = v, f
        self.report = CleanReport()

    def run(self, name: str, fn) -> None:
        nv, nf = len(self.v), len(self.f)
        t = time.perf_counter()
        fn()
        self.report.steps.append(StepReport(name, nv, nf, len(self.v), len(self.f), time.perf_counter() - t))
        if len(self.v) == 0 or len(self.f) == 0:
            raise MeshError(f"cleaning step {name!r} removed all of the mesh ({nv} vertices, {nf} faces before)")

    def meshlab(self, *ops) -> None:
        ms = ml.to_meshset(self.v, self.f)
        for op in ops:
            op(ms)
        self.v, self.f = ml.from_meshset(ms)

    def keep_vertices(self, keep: np.ndarray) -> None:
        """Drop vertices where ``keep`` is False, faces that use them, and unreferenced vertices."""
        fk = keep[self.f].all(1)
        self.keep_faces(fk)

    def keep_faces(self, fk: np.ndarray) -> None:
        f = self.f[fk]
        used = np.zeros(len(self.v), dtype=bool)
        used[f.ravel()] = True
        remap = np.cumsum(used) - 1
        self.v, self.f = self.v[used], remap[f]


def _median_edge(v: np.ndarray, f: np.ndarray) -> float:
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return float(np.median(np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)))


def spike_scores(vertices: Tensor, faces: Tensor) -> Tensor:
    """Distance ``(N,)`` of every vertex from the component-wise median of its 1-ring.

    A spike (a vertex shot out of the surface) is far from the median of its neighbours, while
    the neighbours of a spike are not (a median ignores one outlier among ~6), so the score
    singles out the spike itself. Isolated vertices score 0.
    """
    N = vertices.shape[0]
    a = faces.reshape(-1)
    b = faces.roll(-1, dims=1).reshape(-1)
    key = torch.unique(torch.cat([a * N + b, b * N + a]))       # directed edges, sorted by source
    src, dst = key // N, key % N
    deg = torch.bincount(src, minlength=N)
    start = torch.cumsum(deg, 0) - deg
    slot = torch.arange(key.shape[0]) - start[src]
    maxdeg = int(deg.max()) if N else 0
    ring = torch.full((N, max(maxdeg, 1), 3), float("nan"), dtype=vertices.dtype)
    ring[src, slot] = vertices[dst]
    med = torch.nanmedian(ring, dim=1).values                    # (N, 3)
    score = (vertices - med).norm(dim=-1)
    return torch.nan_to_num(score, nan=0.0)


def _components(f: np.ndarray, n: int) -> np.ndarray:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    g = coo_matrix((np.ones(len(e), dtype=np.int8), (e[:, 0], e[:, 1])), shape=(n, n))
    return connected_components(g, directed=False)[1]


def _resolve_point(spec, landmarks: Optional[Landmarks]) -> np.ndarray:
    if isinstance(spec, (str, int)) and not isinstance(spec, bool):
        if landmarks is None:
            raise LandmarkError(f"crop centre {spec!r} names a landmark, but no landmarks were given")
        return landmarks.select([spec]).points[0].detach().cpu().double().numpy()
    return np.asarray(torch.as_tensor(spec).detach().cpu().double(), dtype=np.float64).reshape(3)


def _landmark_label(landmarks: Landmarks, i: int) -> str:
    return f"landmark {landmarks.names[i]!r} (index {i})" if landmarks.names else f"landmark {i}"


def _remove_spikes(st: "_State", threshold: float, iterations: int) -> None:
    """Step 4: up to ``iterations`` rounds removing the vertices whose spike score exceeds
    ``threshold`` median edges."""
    for _ in range(iterations):
        h = _median_edge(st.v, st.f)
        bad = spike_scores(torch.from_numpy(st.v), torch.from_numpy(st.f)).numpy() > threshold * h
        if not bad.any():
            break
        st.keep_vertices(~bad)


def _remove_small_components(st: "_State", min_faces: Optional[int], min_diameter: Optional[float]) -> None:
    """Step 5: the connected pieces with fewer than ``min_faces`` faces, or a bounding-box
    diagonal below ``min_diameter`` times the largest piece's, removed."""
    lab = _components(st.f, len(st.v))
    flab = lab[st.f[:, 0]]
    nfaces = np.bincount(flab, minlength=lab.max() + 1)
    keep = np.ones(lab.max() + 1, dtype=bool)
    if min_faces:
        keep &= nfaces >= min_faces
    if min_diameter:
        lo = np.full((lab.max() + 1, 3), np.inf)
        hi = np.full((lab.max() + 1, 3), -np.inf)
        np.minimum.at(lo, lab, st.v)
        np.maximum.at(hi, lab, st.v)
        dia = np.linalg.norm(hi - lo, axis=1)
        dia[nfaces == 0] = 0
        keep &= dia >= min_diameter * dia.max()
    st.keep_faces(keep[flab])


def clean_mesh(mesh: Mesh, landmarks: Optional[Landmarks] = None, *,
               merge_tolerance: Optional[float] = 1e-6,
               remove_duplicate_faces: bool = True,
               remove_zero_area_faces: bool = True,
               repair_non_manifold: bool = True,
               reorient: bool = True,
               crop_center: Union[None, str, int, Sequence[float], Tensor] = None,
               crop_radius: Optional[float] = None,
               crop_planes: Sequence[Plane] = (),
               spike_threshold: Optional[float] = 6.0,
               spike_iterations: int = 3,
               min_component_faces: Optional[int] = 25,
               min_component_diameter: Optional[float] = 0.2,
               fill_holes: Optional[int] = None,
               target_vertices: Optional[int] = None,
               remesh: str = "decimate",
               smooth_steps: int = 0,
               landmark_tolerance: float = 0.02,
               landmark_max_offset: float = 0.1) -> CleanResult:
    """Clean a raw scan and carry its landmarks along.

    Steps, in order (``None``/``False``/0 switches a step off):

    1. ``merge_tolerance``: merge vertices closer than this fraction of the bounding-box
       diagonal (default 1e-6: exact duplicates).
    2. ``remove_duplicate_faces``, ``remove_zero_area_faces``, ``repair_non_manifold`` (faces on
       non-manifold edges removed, non-manifold vertices split), ``reorient`` (every face of a
       connected piece wound the same way round: a patch wound the other way, as merged views
       can leave, would turn its normals inward), then unreferenced vertices.
    3. Cropping (ears, hair, neck): keep vertices within ``crop_radius`` (mesh units) of
       ``crop_center`` (a point, or a landmark name/index, e.g. the nose tip), and on the kept
       side of every plane ``(point, normal)`` in ``crop_planes`` (``(x - point) . normal >= 0``).
    4. Spikes: ``spike_iterations`` rounds removing vertices whose distance from the median of
       their 1-ring exceeds ``spike_threshold`` times the median edge length (default 6).
    5. Small pieces: remove connected components with fewer than ``min_component_faces``
       faces (default 25) or whose bounding-box diagonal is below ``min_component_diameter``
       times the largest component's (default 0.2).
    6. ``fill_holes``: close holes of at most this many boundary edges (default off).
    7. ``target_vertices``: reduce to about this many vertices, by ``remesh="decimate"``
       (quadric edge collapse) or ``"isotropic"`` remeshing (default off).
    8. ``smooth_steps``: Taubin smoothing iterations (default 0).

    Landmarks: a 3-D landmark within ``landmark_tolerance`` times the cleaned mesh's
    bounding-box diagonal of the raw surface (default 0.02, about 5 mm on a face: picked
    landmarks sit up to a few mm off the surface) is snapped onto the cleaned surface (closest
    point); one farther off (in a hole of the scan, e.g. an eye or the nose tip) keeps its place.
    Vertex-id landmarks are remapped to the nearest surviving vertex. The displacements are
    reported. A landmark outside the crop region, or that cleaning left farther from the surface
    by more than the tolerance, lies in a removed part; one farther than ``landmark_max_offset``
    times the diagonal (default 0.1) from the raw surface is not on this scan. Either raises an
    error naming it. So do 3-D landmarks whose median lies farther off the raw surface than
    :data:`~torchmorph.align.outliers.LANDMARK_MEDIAN_OFFSET` of their own size, checked before
    snapping (landmarks in cm on a scan in mm, shrunk about a point of its surface, would
    otherwise all be snapped onto it).

    Args:
        mesh: the raw scan.
        landmarks: optional landmarks on it.

    Returns:
        :class:`CleanResult`.

    Raises:
        MeshError: a step removed the whole mesh. LandmarkError: a landmark was removed.
        ValueError: an option no scan can use (before any work), e.g. a crop radius without a centre.
    """
    t0 = time.perf_counter()
    if target_vertices and remesh not in ("decimate", "isotropic"):     # before any work
        raise ValueError(f"remesh must be 'decimate' or 'isotropic', got {remesh!r}")
    _check_options(dict(merge_tolerance=merge_tolerance, spike_threshold=spike_threshold,
                        spike_iterations=spike_iterations, min_component_faces=min_component_faces,
                        min_component_diameter=min_component_diameter, fill_holes=fill_holes,
                        target_vertices=target_vertices, smooth_steps=smooth_steps,
                        landmark_tolerance=landmark_tolerance),
                   dict(crop_radius=crop_radius, landmark_max_offset=landmark_max_offset))
    if min_component_diameter is not None and min_component_diameter > 1:
        raise ValueError(f"min_component_diameter is a share of the largest piece's diameter, at most 1 (above, the "
                         f"largest piece goes too), got {min_component_diameter}")
    if crop_radius is not None and crop_center is None:
        raise ValueError("crop_radius needs crop_center: a landmark name or index (e.g. the nose tip), or a point")
    v = mesh.vertices.detach().cpu().double().numpy()
    f = mesh.faces.detach().cpu().numpy().astype(np.int64)
    if len(f) == 0:
        raise MeshError("cannot clean a mesh without faces")
    st = _State(v, f)
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))

    # pymeshlab repairs, in one MeshSet (building one costs ~1 s at 600,000 vertices)
    ops = _repair_ops(merge_tolerance and merge_tolerance * diag, remove_duplicate_faces, remove_zero_area_faces,
                      repair_non_manifold, reorient)
    st.run("merge_and_repair", lambda: st.meshlab(*ops))
    if crop_radius is not None or crop_planes:
        keep_pt = _crop_mask_fn(crop_center, crop_radius, crop_planes, landmarks, v)
        if landmarks is not None:
            pts = landmarks.points.detach().cpu().double().numpy()
            inside = keep_pt(pts)
            if not inside.all():
                out = np.nonzero(~inside)[0]
                i = int(out[0])
                more = f" (and {len(out) - 1} more)" if len(out) > 1 else ""
                hint = ""
                if crop_radius is not None:
                    r = np.linalg.norm(pts - _resolve_point(crop_center, landmarks), axis=1)
                    hint = (f"; it lies {r[i]:.4g} from the crop centre, beyond crop_radius {crop_radius:.4g}" if
                            r[i] > crop_radius else "") + (f"; a radius of {r.max():.4g} keeps every landmark"
                                                           if not crop_planes else "")
                raise LandmarkError(f"{_landmark_label(landmarks, i)}{more} lies outside the crop region "
                                    f"and would be cropped away{hint}")
        st.run("crop", lambda: st.keep_vertices(keep_pt(st.v)))
    if spike_threshold:
        st.run("remove_spikes", lambda: _remove_spikes(st, spike_threshold, spike_iterations))
    if min_component_faces or min_component_diameter:
        st.run("remove_small_components",
               lambda: _remove_small_components(st, min_component_faces, min_component_diameter))
    if fill_holes:
        st.run("fill_holes", lambda: st.meshlab(lambda ms: ml.close_holes(ms, fill_holes)))
    if target_vertices:
        _reduce(st, target_vertices, remesh)
    if smooth_steps:
        st.run("taubin_smooth", lambda: st.meshlab(lambda ms: ml.taubin_smooth(ms, smooth_steps)))

    out = Mesh(torch.from_numpy(st.v).to(mesh.vertices.dtype), torch.from_numpy(st.f))
    new_lm = None
    if landmarks is not None:
        d = out.bounding_box_diagonal()
        new_lm, disp = _carry_landmarks(landmarks, v, f, out, landmark_tolerance * d, landmark_max_offset * d)
        st.report.landmark_displacement = disp
    st.report.seconds = time.perf_counter() - t0
    return CleanResult(out, new_lm, st.report)


def _check_options(non_negative: dict, positive: dict) -> None:
    """``ValueError`` naming each option (None: off) that is NaN, negative, or 0 among ``positive``:
    a negative spike threshold would remove every vertex, a negative crop radius every landmark."""
    bad = [f"{k} must be at least 0 (0 or None: off), got {v}" for k, v in non_negative.items()
           if v is not None and not v >= 0]
    bad += [f"{k} must be positive, got {v}" for k, v in positive.items() if v is not None and not v > 0]
    if bad:
        raise ValueError("; ".join(bad))


def _repair_ops(merge_distance: Optional[float], duplicate_faces: bool, zero_area_faces: bool, non_manifold: bool,
                reorient: bool) -> list:
    """The pymeshlab repairs that are switched on, in order, ending with removing unreferenced
    vertices (``merge_distance``: in mesh units; None or 0 off)."""
    ops = []
    if merge_distance:
        ops.append(lambda ms: ml.merge_close_vertices(ms, merge_distance))
    for on, op in ((duplicate_faces, ml.remove_duplicate_faces), (zero_area_faces, ml.remove_zero_area_faces),
                   (non_manifold, ml.repair_non_manifold), (reorient, ml.reorient_coherently)):
        if on:
            ops.append(op)
    return ops + [ml.remove_unreferenced_vertices]


def _reduce(st: "_State", target_vertices: int, remesh: str) -> None:
    """Reduce ``st`` to about ``target_vertices``: quadric decimation to twice as many faces, or
    isotropic remeshing at the edge length of equilateral triangles that many vertices would have."""
    if remesh == "decimate":
        st.run("decimate", lambda: st.meshlab(lambda ms: ml.decimate(ms, 2 * target_vertices)))
    else:
        edge = float(np.sqrt(4 * _area(st.v, st.f) / (np.sqrt(3) * 2 * target_vertices)))
        st.run("isotropic_remesh", lambda: st.meshlab(lambda ms: ml.isotropic_remesh(ms, edge)))


def _area(v, f) -> float:
    t = v[f]
    return float(0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum())


def _crop_mask_fn(center, radius, planes, landmarks, v):
    c = _resolve_point(center, landmarks) if radius is not None else None
    if radius is not None and center is None:
        raise ValueError("crop_radius needs crop_center")
    pl = [(_resolve_point(p, landmarks), np.asarray(torch.as_tensor(n).double(), dtype=np.float64).reshape(3))
          for p, n in planes]

    def keep(x: np.ndarray) -> np.ndarray:
        m = np.ones(len(x), dtype=bool)
        if c is not None:
            m &= np.linalg.norm(x - c, axis=1) <= radius
        for p, n in pl:
            m &= (x - p) @ n >= 0
        return m
    return keep


def _carry_landmarks(landmarks: Landmarks, raw_v: np.ndarray, raw_f: np.ndarray, mesh: Mesh, tol: float,
                     max_offset: float):
    """The landmarks on the cleaned ``mesh``, and how far each moved (see :func:`clean_mesh`)."""
    pts = landmarks.points.detach().cpu().to(mesh.vertices.dtype)          # cleaning runs on the CPU
    if landmarks.vertex_ids is not None:                       # raw vertices: the nearest surviving one
        nn = nearest_neighbors(pts, mesh.vertices)
        disp = nn.distances
        new = Landmarks(mesh.vertices[nn.indices], landmarks.names, nn.indices)
        removed = disp
    else:
        raw_d = closest_point_on_mesh(pts.double(), torch.from_numpy(raw_v), torch.from_numpy(raw_f)).distances
        off = torch.nonzero(raw_d > max_offset).reshape(-1)
        if off.numel():
            i = int(off[0])
            raise LandmarkError(f"{_landmark_label(landmarks, i)} lies {float(raw_d[i]):.4g} units off the scan's "
                                f"surface (at most {max_offset:.4g}: wrong file, units or frame?)")
        if pts.shape[0] >= 3:               # before snapping, which would put cm landmarks on a mm scan's surface
            check_surface_distances(raw_d, pts, "the landmarks")
        sp = closest_point_on_mesh(pts.double(), mesh.vertices.double(), mesh.faces)
        removed = sp.distances.double() - raw_d                # how much farther cleaning put the surface
        # on the raw surface (within the picking tolerance): onto the cleaned surface; off it (in
        # a hole of the scan, e.g. an eye or the nose tip): kept where it was picked
        near = (raw_d <= tol)[:, None]
        new_pts = torch.where(near, sp.points.double(), pts.double())
        new = Landmarks(new_pts.to(pts.dtype), landmarks.names)
        disp = (new_pts - pts.double()).norm(dim=-1)
    far = torch.nonzero(removed > tol).reshape(-1)
    if far.numel():
        i = int(far[0])
        raise LandmarkError(f"{_landmark_label(landmarks, i)} lies in a removed part of the mesh "
                            f"(cleaning put the surface {float(removed[i]):.4g} units farther from it, "
                            f"tolerance {tol:.4g})")
    return new, [float(d) for d in disp]
