"""Dense non-rigid refinement: a smoothing TPS on reference nodes, fitted to symmetric
nearest-point pairs under a stiffness schedule (beyond the paper's landmark-only TPS).

The deformation ``g`` maps the reference into the scan's globally aligned frame. Starting from
the landmark TPS ``g0`` (reference landmarks -> scan landmarks), each iteration

1. pairs reference samples ``u_i`` with their nearest scan vertex (forward), and scan samples
   ``s_j`` with their nearest deformed reference vertex, pulled back to that vertex's
   undeformed position (backward); "nearest" in position and normal together (6-D points
   ``(x, w n)``, so that pairs agree in orientation as well as place; with ``normal_weight=0``,
   in position alone, the forward pairs on the scan surface);
2. drops pairs that are too far, hit a boundary, or whose normals disagree;
3. refits ``g`` as a least-squares TPS on ``M`` farthest-point nodes (:func:`fit_tps_smoothing`)
   with the landmark pairs, at the next stiffness of a geometric schedule (by default one
   stiffness throughout).

Symmetric pairs keep the deformation from collapsing onto part of the scan.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Optional

import torch
from torch import Tensor

from .._checks import bounding_box_diagonal
from ..align import ThinPlateSpline, fit_tps_smoothing, smoothing_objective
from ..errors import DegenerateWarning, MeshError
from ..ops import PointIndex, SurfaceIndex, boundary_edges, nearest_neighbors
from ..structures import compute_face_normals, compute_vertex_normals, orientation_sign, winding_conflicts


#: The forward pairing indexes at most this many scan vertices per reference vertex.
PAIRING_DENSITY = 4


@dataclass
class RefineConfig:
    """Parameters of :func:`refine_deformation`.

    Defaults: linear kernel (``U(r) = r``, the 3-D biharmonic), 200 nodes, stiffness 0.1
    throughout, landmark weight 0.5, 6 iterations, 2000 samples, pairs by position and normal
    (normal weight 0.1 of the reference size), within 2% and 45 degrees: the best measured on 10
    simulated SFM scans that are not benchmark scans (seeds 500+; mean ground-truth error mm /
    coverage / false accepts):

    * the earlier default (cubic, 100 nodes, stiffness 3 -> 0.1, landmark weight 1, 8
      iterations): 1.850 / 94.5% / 0.78%; 12 iterations 1.796 / 95.1%, but over the 3 s budget
      on a 580k-vertex scan;
    * linear, 100 nodes: stiffness 0.3 -> 0.01 1.959, 0.3 -> 0.03 1.866, 0.3 -> 0.1 1.806,
      0.3 -> 0.3 1.926, 0.1 -> 0.1 1.772 (coverage 96.4%, false accepts 0.88%);
    * linear, 0.1 -> 0.1, pairs by position alone: 150 nodes 1.758, 300 nodes 1.762; with 150
      nodes, landmark weight 0.3 1.733, 0.5 1.735, 2 1.792; with weight 0.5, 4 / 6 / 8
      iterations 1.743 / 1.738 / 1.735 (96.5% / 0.84%), 4000 samples 1.729 (50% slower);
    * pairs by position and normal, 150 nodes: normal weight 0.0375 / 0.075 / 0.1 / 0.125 /
      0.15 / 0.225 (10 / 20 / 27 / 33 / 40 / 60 mm) 1.674 / 1.657 / 1.651 / 1.669 / 1.691 /
      1.715; then 200 / 250 / 300 nodes 1.637 / 1.628 / 1.631 (200: the default, 96.7% /
      0.79%; on 10 further scans, seeds 700+, 250 nodes gave 1.620 against 1.627, better on 5
      of the 10 scans and worse on 5: within the noise, so the default stays); stiffness 0.05 1.678, 0.2 1.698; landmark weight 0.3 1.660; 8 iterations 1.648;
      normal angle 30 or 60 degrees no change. On 40 other scans (seeds 600+) 1.690 mm against
      1.759 for the position-only default before it. Matching the reference's outer border to
      the scan's (a simulation's scans end where the model does; real crops do not) gained
      less (1.658 at best) and was not kept.

    Away from its nodes the linear kernel's non-affine part falls off (like ``1 / r``) where the
    cubic one's grows (like ``r``). Until the sign of the linear kernel's bending energy was fixed
    (see :mod:`torchmorph.align.tps`), its stiffness pushed the wrong way and the kernel could
    not be compared. Stiffer maps cannot follow the face; softer ones let smooth regions
    (forehead, cheeks toward the ears) slide along the surface.

    Attributes:
        iterations: closest-point / refit rounds.
        num_nodes: TPS nodes on the reference (farthest-point sampled).
        num_samples: reference samples (forward pairs) and scan samples (backward pairs).
        stiffness: ``(first, last)`` regularization, geometric schedule over the iterations.
        landmark_weight: weight of each landmark pair relative to one surface pair, times the
            number of surface pairs / number of landmarks (1.0: landmarks weigh as much as the
            whole surface at the first iteration).
        landmark_decay: factor applied to the landmark weight after each iteration.
        max_distance: pairs farther than this fraction of the reference size are dropped.
        max_normal_angle: pairs whose normals differ by more than this (degrees) are dropped.
        normal_weight: pairs are nearest neighbours among the 6-D points ``(x, w n)`` (position,
            unit normal), ``w`` this fraction of the reference size: a normal that differs by
            ``theta`` costs as much as ``2 w sin(theta / 2)`` of distance. 0: position alone, with
            the forward pairs on the scan surface (the closest point) instead of its vertices.
        symmetric: use backward (scan -> reference) pairs too.
        kernel: TPS kernel of the deformation.
        seed: sampling seed.
    """

    iterations: int = 6
    num_nodes: int = 200
    num_samples: int = 2000
    stiffness: tuple = (0.1, 0.1)
    landmark_weight: float = 0.5
    landmark_decay: float = 1.0
    max_distance: float = 0.02
    max_normal_angle: float = 45.0
    normal_weight: float = 0.1
    symmetric: bool = True
    kernel: str = "linear"
    seed: int = 0


@dataclass
class RefineResult:
    """Result of :func:`refine_deformation`: the deformation ``g`` (reference -> scan frame),
    whether it converged, and per-iteration history (pairs used, their mean distance, and the
    fit's objective on them, :func:`~torchmorph.align.smoothing_objective`)."""

    deformation: ThinPlateSpline
    converged: bool
    history: list = field(default_factory=list)


def farthest_point_sampling(points: Tensor, k: int, start: int = 0) -> Tensor:
    """Indices ``(k,)`` of ``k`` farthest-point samples of ``points`` ``(N, 3)``."""
    N = points.shape[0]
    k = min(k, N)
    idx = torch.empty(k, dtype=torch.int64, device=points.device)
    d = torch.full((N,), float("inf"), dtype=points.dtype, device=points.device)
    cur = start
    for i in range(k):
        idx[i] = cur
        d = torch.minimum(d, (points - points[cur]).square().sum(-1))
        cur = int(d.argmax())
    return idx


@dataclass
class PreparedReference:
    """Reference-side quantities shared by every scan (see :func:`prepare_reference`)."""

    vertices: Tensor
    faces: Tensor
    landmarks: Tensor
    normals: Tensor
    size: float
    nodes: Tensor
    samples: Tensor
    vertex_boundary: Tensor
    orientation: Optional[float] = None     # orientation_sign of the reference (its normals out: +1)


def prepare_reference(vertices: Tensor, faces: Tensor, landmarks: Tensor, config: RefineConfig) -> PreparedReference:
    """Normals, size, TPS nodes, forward samples and boundary vertices of the reference, computed once.

    Warns (:class:`~torchmorph.errors.DegenerateWarning`) when the reference's faces are not
    coherently wound: its normals flip across those edges, and the refinement pairs by normals
    (:func:`~torchmorph.clean.clean_mesh` rewinds them).
    """
    conflicts = winding_conflicts(faces)
    if conflicts:
        warnings.warn(f"the reference's faces are not wound coherently ({conflicts} edges run the same way by both "
                      f"their faces): its normals flip there, and the refinement pairs by normals; clean it first "
                      f"(clean_mesh rewinds them)", DegenerateWarning, stacklevel=2)
    size = bounding_box_diagonal(vertices)
    g = torch.Generator().manual_seed(config.seed)
    nodes = farthest_point_sampling(vertices.detach(), config.num_nodes)
    samples = torch.randperm(vertices.shape[0], generator=g)[: config.num_samples].to(vertices.device)
    return PreparedReference(vertices, faces, landmarks, compute_vertex_normals(vertices, faces), size,
                             vertices[nodes], samples, boundary_edges(faces, vertices.shape[0])[1],
                             orientation_sign(vertices, faces))


def _angle_ok(n1: Tensor, n2: Tensor, max_deg: float) -> Tensor:
    return (n1 * n2).sum(-1) >= math.cos(math.radians(max_deg))


class _ScanPairing:
    """The scan's side of :func:`refine_deformation`'s pairing, in the pairing space ``(x, w n)``
    (``w = normal_weight * ref.size``; positions alone where it is 0): the scan's samples for
    backward pairs, and for forward pairs the index of its surface vertices (or its surface)."""

    def __init__(self, ref: PreparedReference, scan_vertices: Tensor, scan_faces: Tensor,
                 scan_index: SurfaceIndex, scan_face_normals: Optional[Tensor], cfg: RefineConfig):
        g = torch.Generator().manual_seed(cfg.seed + 1)
        samples = torch.randperm(scan_vertices.shape[0], generator=g)[: cfg.num_samples].to(scan_vertices.device)
        self.ref, self.cfg, self.index = ref, cfg, scan_index
        self.vertices, self.faces, self.face_normals = scan_vertices, scan_faces, scan_face_normals
        self.vn = compute_vertex_normals(scan_vertices, scan_faces)
        self.s_pts, self.s_nrm = scan_vertices[samples], self.vn[samples]
        self.max_d = cfg.max_distance * ref.size
        self.wn = cfg.normal_weight * ref.size
        self.feat_index = self.pool = None
        if self.wn > 0:                                            # the scan does not move: index it once
            # the vertices on the surface (a unit normal; a vertex in no face has none), and of those
            # at most PAIRING_DENSITY per reference vertex: forward pairs need the scan at about the
            # reference's density (a 580k-vertex scan's 6-D tree builds in 0.16 s, 160k vertices' in 0.04 s)
            pool = torch.nonzero(self.vn.square().sum(-1) > 0.5).reshape(-1)
            if pool.numel() == 0:
                raise MeshError("refine: the scan has no triangle of non-zero area")
            cap = max(1, int(PAIRING_DENSITY * ref.vertices.shape[0]))
            if pool.numel() > cap:
                pool = pool[torch.randperm(pool.numel(), generator=g)[:cap].to(pool.device)]
            self.pool = pool
            self.feat_index = PointIndex(self.feat(scan_vertices[pool], self.vn[pool]))

    def feat(self, x: Tensor, n: Tensor) -> Tensor:
        return torch.cat([x, self.wn * n], -1) if self.wn > 0 else x

    def forward(self, Ds: Tensor, Dsn: Tensor):
        """Each deformed reference sample ``Ds`` (normals ``Dsn``) paired with the nearest scan
        vertex (or surface point): ``(points, distances, accepted)``."""
        if self.feat_index is not None:
            j = self.pool[self.feat_index.query(self.feat(Ds, Dsn)).indices]
            pts, nrm, bnd = self.vertices[j], self.vn[j], self.index.vertex_boundary[j]
        else:
            fwd = self.index.query(Ds, max_distance=self.max_d, exact=False)    # pairing: approximate is enough
            if self.face_normals is None:
                self.face_normals = compute_face_normals(self.vertices, self.faces)
            pts, nrm, bnd = fwd.points, self.face_normals[fwd.face_index], fwd.on_boundary
        d = (pts - Ds).norm(dim=-1)
        return pts, d, (d < self.max_d) & ~bnd & _angle_ok(Dsn, nrm, self.cfg.max_normal_angle)

    def backward(self, D: Tensor, Dn: Tensor):
        """Each scan sample paired with the nearest deformed reference vertex of ``D`` (normals
        ``Dn``), the accepted ones: ``(reference vertices, scan samples, distances)``. A new mesh
        every iteration and few queries: a k-d tree over the vertices builds in milliseconds (a
        triangle index cost 0.08 s per iteration, with the same accuracy, measured on the
        40-scan benchmark: 1.883 against 1.881 mm mean)."""
        ref = self.ref
        v = nearest_neighbors(self.feat(self.s_pts, self.s_nrm), self.feat(D, Dn)).indices
        d = (D[v] - self.s_pts).norm(dim=-1)
        ok = (d < self.max_d) & ~ref.vertex_boundary[v] & _angle_ok(Dn[v], self.s_nrm, self.cfg.max_normal_angle)
        return ref.vertices[v[ok]], self.s_pts[ok], d[ok]


def refine_deformation(ref: PreparedReference, scan_vertices: Tensor, scan_faces: Tensor, scan_index: SurfaceIndex,
                       scan_face_normals: Optional[Tensor], scan_landmarks: Tensor, initial: ThinPlateSpline,
                       config: Optional[RefineConfig] = None) -> RefineResult:
    """Refine ``initial`` (reference -> scan frame) against the whole scan surface.

    Args:
        ref: the prepared reference.
        scan_vertices: ``(N, 3)`` scan in the reference-aligned (global) frame.
        scan_faces: ``(F, 3)``. scan_index: :class:`SurfaceIndex` over them.
        scan_face_normals: ``(F, 3)`` unit face normals of the scan, or None (computed from
            ``scan_faces`` where the pairing needs them: only with ``normal_weight = 0``).
        scan_landmarks: ``(L, 3)`` scan landmarks in the same frame.
        initial: starting deformation (batch 1).

    Returns:
        :class:`RefineResult`.
    """
    cfg = config or RefineConfig()
    dt = ref.vertices.dtype
    pairing = _ScanPairing(ref, scan_vertices, scan_faces, scan_index, scan_face_normals, cfg)
    u = ref.vertices[ref.samples]
    lo, hi = cfg.stiffness
    n_it = max(cfg.iterations, 1)
    lam_w = cfg.landmark_weight
    deform, history = initial, []
    for it in range(cfg.iterations):
        lam = lo * (hi / lo) ** (it / max(n_it - 1, 1))
        D = deform(ref.vertices[None])[0]                              # deformed reference (N_ref, 3)
        Dn = compute_vertex_normals(D, ref.faces)
        f_pts, f_d, ok = pairing.forward(D[ref.samples], Dn[ref.samples])
        src, dst, dists = [u[ok]], [f_pts[ok]], [f_d[ok]]
        if cfg.symmetric:
            for x, lst in zip(pairing.backward(D, Dn), (src, dst, dists)):
                lst.append(x)
        n_pairs = sum(x.shape[0] for x in src)
        L = ref.landmarks.shape[0]
        w = torch.cat([torch.ones(n_pairs, dtype=dt, device=u.device),
                       torch.full((L,), lam_w * max(n_pairs, 1) / L, dtype=dt, device=u.device)])
        src = torch.cat(src + [ref.landmarks.to(dt)])
        dst = torch.cat(dst + [scan_landmarks.to(dt)])
        deform = fit_tps_smoothing(ref.nodes[None], src[None], dst[None], weights=w[None], kernel=cfg.kernel,
                                   regularization=lam)
        mean_d = float(torch.cat(dists).mean()) if n_pairs else float("nan")
        history.append({"iteration": it, "stiffness": lam, "pairs": n_pairs, "mean_distance": mean_d,
                        "objective": float(smoothing_objective(deform, src[None], dst[None], w[None])[0])})
        lam_w *= cfg.landmark_decay
    converged = len(history) >= 2 and abs(history[-1]["mean_distance"] - history[-2]["mean_distance"]) \
        < 0.05 * max(history[-1]["mean_distance"], 1e-12)
    return RefineResult(deform, bool(converged), history)
