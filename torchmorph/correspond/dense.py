"""The paper's dense correspondence pipeline (section III), and its refined variant.

For every vertex of a reference mesh, find its corresponding point on a scan:

1. the reference and its landmarks are given;
2. similarity Procrustes of the scan's landmarks onto the reference's (global alignment);
3. the 3-D TPS of the landmarks warps the aligned scan onto the reference (local alignment);
4. each reference vertex takes the nearest warped-scan vertex (``target="vertex"``, the
   paper) or closest warped-surface point (``"surface"``) within ``threshold``, else it is
   missing; matches on the scan's boundary or with incompatible normals can be rejected;
5. found points are mapped back into the scan's own coordinates, by the paper's inverse TPS
   (``localize="inverse_tps"``) or exactly through the barycentric coordinates of the hit.

With ``refine=`` the landmark TPS is only the start: a dense non-rigid deformation of the
reference onto the scan (:mod:`torchmorph.correspond.refine`) replaces step 3-4, and the
correspondence is the closest scan-surface point to each deformed reference vertex, with the
same thresholding, rejections and exact localisation.
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field, replace
from typing import Optional, Sequence, Union

import torch
from torch import Tensor

from .._checks import check_finite, check_landmark_extent, check_spread, prefixed_warnings
from ..align import (SimilarityTransform, ThinPlateSpline, check_landmarks, check_near_mesh, check_not_mirrored,
                     check_on_surface, fit_tps, procrustes)
from ..align.tps import MIN_CONTROL_POINTS
from ..errors import (DegenerateError, DegenerateWarning, LandmarkError, LandmarkWarning, MeshError, NonFiniteError,
                      ShapeError, UnitsWarning)
from ..ops import SurfaceIndex, barycentric_interpolate, boundary_edges, boundary_vertex_flags, nearest_neighbors
from ..structures import Landmarks, Mesh, compute_vertex_normals, orientation_sign
from .refine import PreparedReference, RefineConfig, RefineResult, prepare_reference, refine_deformation

#: Default acceptance threshold, as a fraction of the reference's bounding-box diagonal.
DEFAULT_RELATIVE_THRESHOLD = 0.02
#: A finite ``threshold`` above this share of the reference's size (131 mm on a 262 mm face)
#: accepts about every match: it warns (:class:`~torchmorph.errors.UnitsWarning`), as given in
#: other units than the reference's (mm for a reference in metres); ``inf`` accepts every match
#: without a warning.
THRESHOLD_WARN_SHARE = 0.5


@dataclass
class Correspondence:
    """Dense correspondence of a reference onto one scan.

    Attributes:
        points: ``(N_ref, 3)`` corresponding points in the scan's ORIGINAL coordinates (NaN
            where not valid).
        valid: ``(N_ref,)`` bool, a correspondent was found.
        distances: ``(N_ref,)`` match distance in the reference frame (reference units).
            Beyond the threshold it is not searched for exactly: ``inf`` in the vertex target
            (no scan vertex within it), a distance known only to exceed it otherwise.
        face_index: ``(N_ref,)`` scan triangle of each point (-1 where not valid).
        barycentric: ``(N_ref, 3)`` its barycentric coordinates in that triangle (for vertex
            matches, one-hot on the matched vertex).
        transform: scan -> reference similarity (global alignment).
        tps: the landmark TPS (globally aligned scan -> reference).
        deformation: the refined deformation (reference -> aligned scan), when ``refine`` was used.
        diagnostics: timings, landmark residuals, coverage, rejection counts, refinement history.
    """

    points: Tensor
    valid: Tensor
    distances: Tensor
    face_index: Tensor
    barycentric: Tensor
    transform: SimilarityTransform
    tps: ThinPlateSpline
    deformation: Optional[ThinPlateSpline] = None
    diagnostics: dict = field(default_factory=dict)

    @property
    def coverage(self) -> float:
        return float(self.valid.float().mean())

    def to(self, device) -> "Correspondence":
        """The same correspondence on ``device`` (e.g. ``"cpu"`` to save one found on a GPU)."""
        return Correspondence(self.points.to(device), self.valid.to(device), self.distances.to(device),
                              self.face_index.to(device), self.barycentric.to(device), self.transform.to(device),
                              self.tps.to(device), None if self.deformation is None else self.deformation.to(device),
                              self.diagnostics)


def _landmark_points(lm: Union[Landmarks, Tensor], name: str) -> Tensor:
    pts = lm.points if isinstance(lm, Landmarks) else lm
    if not isinstance(pts, Tensor) or pts.ndim != 2 or pts.shape[-1] != 3:
        raise ShapeError(f"{name} must be (L, 3)", "(L, 3)", getattr(pts, "shape", None))
    check_finite(pts, name)
    return pts


def check_reference(reference: Mesh, reference_landmarks: Union[Landmarks, Tensor], name: str = "reference") -> None:
    """Raise where ``reference_landmarks`` cannot be the control points of a correspondence on
    ``reference``: not ``(L, 3)`` or not finite (:class:`ShapeError`, :class:`NonFiniteError`),
    fewer than 5 (:class:`LandmarkError`), coincident or on a line (:class:`DegenerateError`),
    a mesh without faces (:class:`MeshError`) or landmarks off it (:class:`LandmarkError`). Every
    :func:`correspond` runs these checks on both meshes; a caller with one reference for many
    scans can run them once, before any scan. ``name`` starts the messages."""
    pts = _check_landmark_set(reference, reference_landmarks, name)
    check_on_surface(reference.vertices, reference.faces, pts, f"{name} landmarks")


def _check_landmark_set(reference: Mesh, reference_landmarks: Union[Landmarks, Tensor], name: str) -> Tensor:
    """:func:`check_reference` but for the landmarks' distance from the surface; the points."""
    pts = _landmark_points(reference_landmarks, f"{name} landmarks")
    if pts.shape[0] < MIN_CONTROL_POINTS:
        raise LandmarkError(f"correspondence needs at least {MIN_CONTROL_POINTS} {name} landmarks (the TPS), "
                            f"got {pts.shape[0]}")
    check_spread(pts, f"{name} landmarks")
    if reference.num_faces == 0:
        raise MeshError(f"the {name} has no faces (a point cloud?): correspondence needs a triangle mesh")
    check_near_mesh(reference.vertices, pts, f"{name} landmarks")
    return pts


def _check_inputs(reference: Mesh, ref_lm: Tensor, scan: Mesh, scan_lm: Tensor) -> None:
    if ref_lm.shape[0] != scan_lm.shape[0]:
        raise LandmarkError(f"landmark counts differ: reference has {ref_lm.shape[0]}, scan has {scan_lm.shape[0]}")
    check_reference(reference, ref_lm)
    _check_landmark_set(scan, scan_lm, "scan")
    check_landmark_extent(scan_lm, scan.vertices, "the scan's landmarks", ref_lm, reference.vertices,
                          "the reference's")           # metres against mm say so before the next check
    check_not_mirrored(scan_lm, ref_lm)
    check_on_surface(scan.vertices, scan.faces, scan_lm, "scan landmarks")
    for mesh, name in ((reference, "reference"), (scan, "scan")):
        if mesh.num_vertices > SOUP_VERTICES_PER_FACE * mesh.num_faces:
            warnings.warn(f"the {name} has {mesh.num_vertices / mesh.num_faces:.2g} vertices per face (a connected "
                          f"surface has about 0.5): its triangles barely share vertices (a triangle soup, or "
                          f"duplicated or unreferenced vertices), so every edge looks like a border and the "
                          f"normals are the faces'; clean it first (clean_mesh merges duplicates)",
                          DegenerateWarning, stacklevel=3)


#: More vertices per face than this marks a mesh whose triangles share (almost) no vertices:
#: a connected surface has about 0.5, a triangle soup 3.
SOUP_VERTICES_PER_FACE = 1.5


def _vertex_incident_face(faces: Tensor, num_vertices: int) -> tuple[Tensor, Tensor]:
    """One incident face per vertex, its first, and the vertex's corner in it (face -1 for
    isolated vertices). Deterministic: an indexed write of repeated indices keeps any of them."""
    n = faces.numel()
    slot = torch.full((num_vertices,), n, dtype=torch.int64, device=faces.device)
    slot = slot.scatter_reduce(0, faces.reshape(-1), torch.arange(n, device=faces.device), reduce="amin")
    face = torch.where(slot < n, slot // 3, -1)
    return face, slot % n % 3


def correspond(reference: Mesh, reference_landmarks: Union[Landmarks, Tensor], scan: Mesh,
               scan_landmarks: Union[Landmarks, Tensor], *, threshold: Optional[float] = None,
               relative_threshold: float = DEFAULT_RELATIVE_THRESHOLD, kernel: str = "cubic",
               regularization: float = 0.0, target: str = "vertex", localize: str = "barycentric",
               reject_boundary: bool = True, max_normal_angle: Optional[float] = None,
               refine: Union[None, str, RefineConfig] = None,
               prepared: Optional[PreparedReference] = None) -> Correspondence:
    """Dense correspondence of every reference vertex on ``scan`` (see the module docstring).

    Args:
        reference: ``(N_ref, 3)`` vertices and faces of the reference.
        reference_landmarks: ``(L, 3)`` control points on the reference.
        scan: the scan, in its own coordinates and units.
        scan_landmarks: ``(L, 3)`` the same control points on the scan (row for row; where
            both are named :class:`Landmarks`, matched by name: the scan's may hold more).
        threshold: acceptance distance in reference units; default
            ``relative_threshold`` times the reference's bounding-box diagonal. A finite one
            over :data:`THRESHOLD_WARN_SHARE` of that diagonal warns
            (:class:`~torchmorph.errors.UnitsWarning`: other units than the reference's?).
        kernel, regularization: the landmark TPS (``"cubic"`` is the paper's ``U(r) = r^3``).
        target: ``"vertex"`` (nearest warped-scan vertex, the paper) or ``"surface"``.
        localize: ``"barycentric"`` (exact) or ``"inverse_tps"`` (the paper's; not with ``refine``,
            which localises exactly).
        reject_boundary: reject matches on the scan's boundary (holes, borders), except for
            reference vertices on the reference's own boundary.
        max_normal_angle: reject matches whose normals differ by more (degrees); None: off.
            The reference's vertex normal against the scan's normal at the hit (its vertex
            normals, interpolated at a surface hit; see :func:`hit_normals`). Normals (here and
            in the refinement's pairing) are compared once the two meshes' orientations agree:
            a scan wound the other way round than the reference (normals inward, as some
            scanners export) is read with its normals reversed (``diagnostics["scan_orientation"]``).
        refine: None (the paper), ``"tps"`` (dense refinement with defaults) or a
            :class:`RefineConfig`; refinement implies ``target="surface"``.
        prepared: reference precomputation from :func:`prepare_reference` (reused across scans).

    Returns:
        :class:`Correspondence`.

    Raises:
        LandmarkError: landmark counts differ, or fewer than 5. NonFiniteError: NaN/inf
        landmarks. MeshError: empty scan or reference. ValueError: unknown option.
    """
    t0 = time.perf_counter()
    _check_options(target, localize, threshold, relative_threshold, max_normal_angle)
    if refine is not None and localize == "inverse_tps":
        raise ValueError("localize='inverse_tps' is the paper's path (refine=None); the refinement localises its "
                         "matches exactly, through the hit triangle")
    ref_lm, scan_lm = _checked_landmarks(reference, reference_landmarks, scan, scan_landmarks)
    dt = reference.vertices.dtype
    R = reference.vertices
    thr = acceptance_threshold(reference, threshold, relative_threshold)
    diag: dict = {"threshold": thr, "timings": {}}

    # (2) global and (3) local alignment of the landmarks
    T, lm_g, tps, rms, res = _align_landmarks(scan_lm.to(dt)[None], ref_lm.to(dt)[None], kernel, regularization)
    lm_g = lm_g[0]
    S = T.apply(scan.vertices.to(dt)[None])[0]
    diag["landmark_rms_procrustes"], diag["landmark_rms_tps"] = float(rms[0][0]), float(rms[1][0])
    diag.update(check_landmarks(res[0], ref_lm.to(dt), _names(reference_landmarks), landmarks=scan_lm))
    diag["timings"]["align"] = time.perf_counter() - t0

    if refine is not None:
        cfg = RefineConfig() if refine == "tps" else refine
        if not isinstance(cfg, RefineConfig):
            raise ValueError(f"refine must be None, 'tps' or a RefineConfig, got {refine!r}")
        return _correspond_refined(reference, ref_lm.to(dt), scan, S, lm_g, T, tps, thr, reject_boundary,
                                   max_normal_angle, cfg, prepared, diag, t0)

    # (4) matching: each reference vertex against the warped scan, within the threshold
    t1 = time.perf_counter()
    W = tps(S[None])[0]                                              # warped scan (N_scan, 3)
    match = _match_warped(R, W, scan, target, thr, reject_boundary, max_normal_angle is not None)
    diag["timings"]["match"] = time.perf_counter() - t1
    return _accept_and_localize(reference, scan, match, T, tps, reject_boundary, max_normal_angle, localize, diag, t0)


def _check_options(target: str, localize: str, threshold: Optional[float], relative_threshold: float,
                   max_normal_angle: Optional[float]) -> None:
    if target not in ("vertex", "surface"):
        raise ValueError(f"target must be 'vertex' or 'surface', got {target!r}")
    if localize not in ("barycentric", "inverse_tps"):
        raise ValueError(f"localize must be 'barycentric' or 'inverse_tps', got {localize!r}")
    if threshold is not None and not threshold > 0:          # a threshold of 0 or below accepts nothing
        raise ValueError(f"threshold must be positive (inf: accept every match), got {threshold}")
    if threshold is None and not 0 < relative_threshold < math.inf:
        raise ValueError(f"relative_threshold must be a positive number, got {relative_threshold}")
    if max_normal_angle is not None and not 0 < max_normal_angle <= 180:
        raise ValueError(f"max_normal_angle must be in (0, 180] degrees (None: off), got {max_normal_angle}")


def _align_landmarks(scan_lm: Tensor, ref_lm: Tensor, kernel: str, regularization: float):
    """Steps (2) and (3) for ``(B, L, 3)`` landmark sets: the similarity Procrustes (scan ->
    reference), the aligned landmarks, the landmark TPS (aligned scan -> reference), the RMS
    landmark residuals ``(B,)`` after each, and each landmark's residual ``(B, L)`` after the
    Procrustes."""
    T = procrustes(scan_lm, ref_lm)
    lm_g = T.apply(scan_lm)
    tps = fit_tps(lm_g, ref_lm, kernel=kernel, regularization=regularization)
    res = (lm_g - ref_lm).norm(dim=-1)
    rms = [res.square().mean(1).sqrt(), (tps(lm_g) - ref_lm).norm(dim=-1).square().mean(1).sqrt()]
    return T, lm_g, tps, rms, res


def _names(landmarks) -> Optional[tuple]:
    return landmarks.names if isinstance(landmarks, Landmarks) and landmarks.names else None


def _checked_landmarks(reference: Mesh, reference_landmarks, scan: Mesh, scan_landmarks) -> tuple[Tensor, Tensor]:
    """The two landmark sets as ``(L, 3)`` tensors, row for row (named ones matched by name),
    checked with the meshes (:func:`_check_inputs`)."""
    if isinstance(reference_landmarks, Landmarks) and isinstance(scan_landmarks, Landmarks):
        scan_landmarks = scan_landmarks.matched_to(reference_landmarks.names, "the scan's landmarks lack the reference's: ")
    ref_lm = _landmark_points(reference_landmarks, "reference landmarks")
    scan_lm = _landmark_points(scan_landmarks, "scan landmarks")
    _check_inputs(reference, ref_lm, scan, scan_lm)
    return ref_lm, scan_lm


def acceptance_threshold(reference: Mesh, threshold: Optional[float], relative_threshold: float) -> float:
    """The acceptance distance: ``threshold``, else ``relative_threshold`` times the reference's
    bounding-box diagonal (a finite ``threshold`` above :data:`THRESHOLD_WARN_SHARE` of it warns)."""
    size = reference.bounding_box_diagonal()
    if threshold is None:
        return relative_threshold * size
    if math.isfinite(threshold) and threshold > THRESHOLD_WARN_SHARE * size:
        warnings.warn(f"threshold {threshold:g} is {threshold / size:.2g} times the reference's size ({size:.4g}, the "
                      f"diagonal of its bounding box): about every match is accepted, false ones too; given in other "
                      f"units than the reference's? (the default: {DEFAULT_RELATIVE_THRESHOLD:g} of the size, "
                      f"{DEFAULT_RELATIVE_THRESHOLD * size:.3g}; inf accepts every match)", UnitsWarning, stacklevel=3)
    return threshold


def _accept_and_localize(reference: Mesh, scan: Mesh, match: tuple, T, tps, reject_boundary: bool,
                         max_normal_angle: Optional[float], localize: str, diag: dict, t0: float,
                         shared: Optional[dict] = None) -> Correspondence:
    """The paper's path after the matching (``match`` from :func:`_match_warped`): the
    boundary and normal rejections of step (4), then step (5), the localisation. ``shared``
    keeps the reference's boundary, normals and orientation for the next scan."""
    face, bary, dist, hit, on_b, hit_normal, valid = match
    shared = {} if shared is None else shared
    diag["accepted_by_threshold"] = int(valid.sum())
    if reject_boundary:
        if "boundary" not in shared:
            shared["boundary"] = boundary_edges(reference.faces, reference.num_vertices)[1]
        valid = reject_boundary_hits(valid, on_b, shared["boundary"], diag)
    if max_normal_angle is not None:
        if "normals" not in shared:
            shared["normals"] = compute_vertex_normals(reference.vertices, reference.faces)
            shared["sign"] = orientation_sign(reference.vertices, reference.faces)
        rn = shared["normals"]
        hit_normal = hit_normal * _relative_orientation(reference, scan.vertices, scan.faces, diag, shared["sign"])
        bad = (rn * hit_normal).sum(-1) < math.cos(math.radians(max_normal_angle))
        diag["rejected_normal"] = int((valid & bad).sum())
        valid = valid & ~bad

    # (5) localisation in the scan's own coordinates
    t2 = time.perf_counter()
    pts = _localize(scan, face, bary, hit, valid, T, tps, localize, diag)
    diag["timings"]["localize"] = time.perf_counter() - t2
    return _finish(pts, valid, dist, face, bary, T, tps, None, diag, t0)


def _localize(scan: Mesh, face: Tensor, bary: Tensor, hit: Tensor, valid: Tensor, T, tps, localize: str,
              diag: dict) -> Tensor:
    """Step (5): the matches in the scan's own coordinates, through the hits' barycentric
    coordinates (exact) or the paper's inverse TPS of the warped hit points ``hit``."""
    exact = barycentric_interpolate(scan.vertices.to(hit.dtype), scan.faces, face, bary)
    if localize == "barycentric":
        return exact
    pts = T.inverse().apply(tps.inverse()(hit[None]))[0]
    diag["inverse_tps_localization_error_mean"] = float((pts - exact)[valid].norm(dim=-1).mean()) \
        if bool(valid.any()) else 0.0
    return pts


def _match_warped(R: Tensor, W: Tensor, scan: Mesh, target: str, thr: float, with_boundary: bool,
                  with_normals: bool, nearest=None):
    """The paper's step (4): each reference vertex ``R`` against the warped scan ``W``, its nearest
    vertex (``target="vertex"``; ``nearest``: those already found, as ``(indices, distances)``)
    or closest surface point. Returns ``(face, bary, distance, hit, hit_on_boundary, hit_normal,
    within_threshold)`` (the flags and normals None where not asked for, in the vertex target)."""
    if target == "vertex":
        if nearest is None:                                   # none within the threshold: -1 (and inf)
            nn = nearest_neighbors(R, W, max_distance=thr)
            nearest = nn.indices, nn.distances
        vidx, dist = nearest
        found, vidx = vidx >= 0, vidx.clamp_min(0)
        faces = scan.faces.to(R.device)
        face_of, corner_of = _vertex_incident_face(faces, scan.num_vertices)
        face = face_of[vidx]
        bary = torch.nn.functional.one_hot(corner_of[vidx], 3).to(R.dtype)
        valid = found & (face >= 0)                                  # isolated vertices never match
        on_b = boundary_vertex_flags(faces, scan.num_vertices, vidx) if with_boundary else None
        hit_normal = compute_vertex_normals(W, scan.faces)[vidx] if with_normals else None
        return face.clamp_min(0), bary, dist, W[vidx], on_b, hit_normal, valid
    sp = SurfaceIndex(W, scan.faces).query(R, max_distance=thr)
    hit_normal = hit_normals(W, scan.faces, sp.face_index, sp.barycentric) if with_normals else None
    return sp.face_index, sp.barycentric, sp.distances, sp.points, sp.on_boundary, hit_normal, sp.distances <= thr


def hit_normals(vertices: Tensor, faces: Tensor, face_index: Tensor, barycentric: Tensor) -> Tensor:
    """Unit surface normals ``(M, 3)`` at points given by ``face_index`` and ``barycentric``: the
    vertex normals interpolated there. Continuous across edges, so a hit on an edge gets the
    same normal whichever of its two triangles the search names (a face normal would not)."""
    n = barycentric_interpolate(compute_vertex_normals(vertices, faces), faces, face_index, barycentric)
    return torch.nn.functional.normalize(n, dim=-1)


def _relative_orientation(reference: Mesh, scan_vertices: Tensor, scan_faces: Tensor, diag: dict,
                          reference_sign: Optional[float] = None) -> float:
    """``-1.0`` when the scan's faces wind the other way round than the reference's (their
    normals point inward where the reference's point outward, or the reverse), else ``1.0``
    (:func:`~torchmorph.structures.orientation_sign` of each; the reference's may be given);
    recorded in ``diag``."""
    if reference_sign is None:
        reference_sign = orientation_sign(reference.vertices, reference.faces)
    sign = orientation_sign(scan_vertices, scan_faces) * reference_sign
    diag["scan_orientation"] = "reversed" if sign < 0 else "same"
    return sign


def reject_boundary_hits(valid: Tensor, hit_on_boundary: Tensor, reference_boundary: Tensor,
                         diag: Optional[dict] = None) -> Tensor:
    """``valid`` without the matches on the scan's boundary (the true point is in a hole or
    beyond the border), except for reference vertices on the reference's own boundary (border to
    border); ``diag["rejected_boundary"]`` counts them. The rule of :func:`correspond`, for
    scoring other registrations the same way."""
    bad = valid & hit_on_boundary & ~reference_boundary
    if diag is not None:
        diag["rejected_boundary"] = int(bad.sum())
    return valid & ~bad


def _finish(pts, valid, dist, face, bary, T, tps, deformation, diag, t0) -> Correspondence:
    pts = torch.where(valid[:, None], pts, torch.full_like(pts, float("nan")))
    face = torch.where(valid, face, torch.full_like(face, -1))
    diag["coverage"] = float(valid.float().mean())
    diag["timings"]["total"] = time.perf_counter() - t0
    return Correspondence(pts, valid, dist, face, bary, T, tps, deformation, diag)


def _correspond_refined(reference, ref_lm, scan, S, lm_g, T, tps, thr, reject_boundary, max_normal_angle, cfg,
                        prepared, diag, t0) -> Correspondence:
    t1 = time.perf_counter()
    # (a prepared reference is reused across scans; its landmarks are this call's: a scan may use some)
    ref = replace(prepared, landmarks=ref_lm) if prepared is not None else \
        prepare_reference(reference.vertices, reference.faces, ref_lm, cfg)
    index = SurfaceIndex(S, scan.faces)
    # the pairing compares normals: a scan wound the other way round than the reference has them
    # all reversed, and would pair nothing (its faces are read with their corners swapped)
    normal_faces = scan.faces
    if _relative_orientation(reference, S, scan.faces, diag, ref.orientation) < 0:
        normal_faces = scan.faces[:, [0, 2, 1]]
    initial = fit_tps(ref_lm[None], lm_g[None], kernel=cfg.kernel)      # reference -> aligned scan
    diag["timings"]["prepare"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    res: RefineResult = refine_deformation(ref, S, normal_faces, index, None, lm_g, initial, cfg)
    diag["timings"]["refine"] = time.perf_counter() - t2
    diag["refine_history"] = res.history
    diag["refine_converged"] = res.converged
    t3 = time.perf_counter()
    D = res.deformation(reference.vertices[None])[0]
    sp = index.query(D, max_distance=thr)
    valid = sp.distances <= thr
    diag["accepted_by_threshold"] = int(valid.sum())
    if reject_boundary:
        valid = reject_boundary_hits(valid, sp.on_boundary, ref.vertex_boundary, diag)
    if max_normal_angle is not None:
        dn = compute_vertex_normals(D, reference.faces)
        bad = (dn * hit_normals(S, normal_faces, sp.face_index, sp.barycentric)).sum(-1) \
            < math.cos(math.radians(max_normal_angle))
        diag["rejected_normal"] = int((valid & bad).sum())
        valid = valid & ~bad
    pts = barycentric_interpolate(scan.vertices.to(S.dtype), scan.faces, sp.face_index, sp.barycentric)
    diag["timings"]["match"] = time.perf_counter() - t3
    return _finish(pts, valid, sp.distances, sp.face_index, sp.barycentric, T, tps, res.deformation, diag, t0)


def select_reference(meshes: Sequence[Mesh], rule: Union[str, int] = "fewest_vertices",
                     landmarks: Optional[Sequence[Union[Landmarks, Tensor]]] = None,
                     among: Optional[Sequence[int]] = None) -> int:
    """Index of the reference scan.

    Args:
        meshes: the scans.
        rule: ``"fewest_vertices"`` (the paper), ``"medoid"`` (the scan whose landmarks have
            the smallest mean Procrustes distance to the others; needs ``landmarks``), or an
            index.
        landmarks: per-scan ``(L, 3)`` landmarks (for ``"medoid"``), or :class:`Landmarks`:
            named sets that differ are compared pair by pair on the names both have (the mean
            squared distance over those rows; a pair with fewer than 3 is not compared).
        among: the indices a rule picks from (the medoid still measured against all scans);
            None: all.

    Raises:
        ValueError: unknown rule, empty list, an index out of range (``among`` too), or
            (medoid) no two scans with 3 landmarks in common.
    """
    if not meshes:
        raise ValueError("select_reference needs at least one mesh")
    if isinstance(rule, int):
        if not 0 <= rule < len(meshes):
            raise ValueError(f"reference index {rule} out of range for {len(meshes)} meshes")
        return rule
    pick = list(range(len(meshes)) if among is None else among)
    if not pick or not all(0 <= i < len(meshes) for i in pick):
        raise ValueError(f"among {pick}: no indices, or one out of range for {len(meshes)} meshes")
    if rule == "fewest_vertices":
        return min(pick, key=lambda i: meshes[i].num_vertices)
    if rule == "medoid":
        if landmarks is None or len(landmarks) != len(meshes):
            raise ValueError("rule 'medoid' needs one landmark set per mesh")
        d = _pairwise_landmark_distances(*_landmark_table(landmarks))
        if not bool(torch.isfinite(d).any()):
            raise ValueError("rule 'medoid': no two scans have 3 landmarks in common (not all at one point)")
        score = torch.nan_to_num(torch.nanmean(d, 1), nan=float("inf"))   # comparable with none: never
        return min(pick, key=lambda i: float(score[i]))
    raise ValueError(f"unknown reference rule {rule!r}")


def _pairwise_landmark_distances(P: Tensor, M: Tensor, block_bytes: int = 1 << 26) -> Tensor:
    """``(S, S)`` mean squared distance between each pair of landmark sets ``P (S, L, 3)``, each
    centred and scaled to unit size on the rows both have (``M (S, L)``, 0 or 1) and one rotated
    onto the other; NaN for a scan with itself and for a pair sharing fewer than 3 rows or with
    those at one point.

    In closed form (Kabsch): for unit-size centred ``a, b`` with ``H = a^T b = U D V^T``, the least
    ``|R a - b|^2`` over rotations is ``2 - 2 (d1 + d2 + sign(det H) d3)``; ``H`` and the sizes of
    every pair come from sums over the shared rows, which are matrix products of the masked
    points. Row blocks of about ``block_bytes`` each: memory grows as S x S, not S x S x L."""
    S, L = M.shape
    d = torch.full((S, S), float("nan"), dtype=P.dtype)
    A = _centred(P, M)          # (S, L, 3), each on its own rows first (the sums below cancel little), missing 0
    Q = A.square().sum(-1)                                                # (S, L): |p|^2 where present
    Aj = A.permute(1, 0, 2).reshape(L, S * 3)
    rows = max(1, block_bytes // max(1, S * 12 * A.element_size()))
    for i0 in range(0, S, rows):
        i = torch.arange(i0, min(S, i0 + rows))
        b = len(i)
        n = M[i] @ M.T                                                    # (b, S): rows both have
        si = torch.einsum("ila,jl->ija", A[i], M)                         # sums of i's points on them
        sj = (M[i] @ Aj).reshape(b, S, 3)                                 # and of j's
        H = (A[i].permute(0, 2, 1).reshape(b * 3, L) @ Aj).reshape(b, 3, S, 3).permute(0, 2, 1, 3)
        m = n.clamp_min(1.0)[..., None]
        H = H - si[..., :, None] * sj[..., None, :] / m[..., None]       # centred: sum (p_i - c_i)(p_j - c_j)^T
        qi, qj = Q[i] @ M.T, M[i] @ Q.T                                  # sums of |p|^2 on the shared rows
        va = (qi - si.square().sum(-1) / m[..., 0]).clamp_min(0.0)       # centred sizes^2
        vb = (qj - sj.square().sum(-1) / m[..., 0]).clamp_min(0.0)
        ok = (n >= 3) & (va > 1e-12 * qi) & (vb > 1e-12 * qj) & (va > 0) & (vb > 0)
        ok &= i[:, None] != torch.arange(S)
        sv = torch.linalg.svdvals(H)                                      # (b, S, 3)
        sv[..., 2] *= torch.where(torch.linalg.det(H) < 0, -1.0, 1.0).to(sv.dtype)   # a rotation, not a reflection
        fit = sv.sum(-1) / (va * vb).sqrt().clamp_min(1e-300)
        d[i] = ((2.0 - 2.0 * fit).clamp_min(0.0) / n.clamp_min(1.0)).masked_fill(~ok, float("nan"))
    return d


def _landmark_table(landmarks: Sequence[Union[Landmarks, Tensor]]) -> tuple:
    """``(points (S, L, 3) float64, has (S, L) float64)`` of per-scan landmarks: named sets that
    differ in rows the union of their names (missing rows zero, ``has`` 0 there), else stacked."""
    sets = [l for l in landmarks if isinstance(l, Landmarks) and l.names]
    if len(sets) == len(landmarks) and len({tuple(l.names) for l in sets}) > 1:
        order = list(dict.fromkeys(n for l in sets for n in l.names))
        P = torch.zeros(len(sets), len(order), 3, dtype=torch.float64)
        M = torch.zeros(len(sets), len(order), dtype=torch.float64)
        for i, l in enumerate(sets):
            rows = torch.tensor([order.index(n) for n in l.names])
            P[i, rows] = _landmark_points(l, "landmarks").detach().cpu().double()
            M[i, rows] = 1.0
        return P, M
    P = torch.stack([_landmark_points(l, "landmarks").detach().cpu().double() for l in landmarks])
    return P, torch.ones(P.shape[:2], dtype=torch.float64)


def _centred(x: Tensor, w: Tensor) -> Tensor:
    """``x (B, L, 3)`` centred on the rows of weight ``w (B, L)``, 0 elsewhere (0 where all weigh 0)."""
    c = (w[..., None] * x).sum(1, keepdim=True) / w.sum(1).clamp_min(1e-300)[:, None, None]
    return (x - c) * w[..., None]


def correspond_batch(reference: Mesh, reference_landmarks, scans: Sequence[Mesh], scan_landmarks: Sequence,
                     progress: bool = False, batched: Optional[bool] = None, **kwargs) -> list:
    """:func:`correspond` for many scans against one reference, sharing the reference-side
    precomputation (normals, TPS nodes, samples). Returns a list of :class:`Correspondence`,
    each what :func:`correspond` gives for that scan alone (batched: up to float rounding; the
    tests find the same matches, and points within 1e-3 mm in float32).

    Args:
        batched: run the paper's method (no ``refine``, ``target="vertex"``) for all scans at
            once: one batched Procrustes and TPS fit, one padded warp, and one nearest-neighbour
            search over a single grid of all the warped scans (on CUDA; see
            :func:`~torchmorph.ops.nearest_neighbors`); then each scan's rejections and
            localisation. None: batched where the reference is on CUDA and the options allow it.
            In a batch, each scan's ``diagnostics["timings"]`` are the batch's (``"batch_size"``
            says how many shared them).
        kwargs: the options of :func:`correspond`.

    Raises:
        as :func:`correspond`, the message naming the failing scan's index in a batch;
        ValueError: ``batched=True`` with ``refine`` or ``target="surface"``.
    """
    if len(scans) != len(scan_landmarks):
        raise LandmarkError(f"{len(scans)} scans but {len(scan_landmarks)} landmark sets")
    if not scans:
        return []
    refine = kwargs.get("refine")
    can_batch = refine is None and kwargs.get("target", "vertex") == "vertex"
    if batched and not can_batch:
        raise ValueError("batched=True runs the paper's method only: no refine, target='vertex'")
    if batched is None:
        batched = can_batch and reference.vertices.is_cuda and len(scans) > 1
    if batched:                                  # (no refine: nothing for ``prepared`` to do)
        kwargs.pop("refine", None), kwargs.pop("prepared", None)
        return _correspond_batched(reference, reference_landmarks, scans, scan_landmarks, **kwargs)
    if refine is not None and kwargs.get("prepared") is None:
        cfg = RefineConfig() if refine == "tps" else refine
        ref_lm = _landmark_points(reference_landmarks, "reference landmarks").to(reference.vertices.dtype)
        kwargs["prepared"] = prepare_reference(reference.vertices, reference.faces, ref_lm, cfg)
    from tqdm import tqdm

    return [correspond(reference, reference_landmarks, s, l, **kwargs)
            for s, l in tqdm(list(zip(scans, scan_landmarks)), desc="correspond", disable=not progress)]


def _correspond_batched(reference: Mesh, reference_landmarks, scans: Sequence[Mesh], scan_landmarks: Sequence, *,
                        threshold: Optional[float] = None, relative_threshold: float = DEFAULT_RELATIVE_THRESHOLD,
                        kernel: str = "cubic", regularization: float = 0.0, target: str = "vertex",
                        localize: str = "barycentric", reject_boundary: bool = True,
                        max_normal_angle: Optional[float] = None) -> list:
    """:func:`correspond_batch`'s batched paper method (steps 2-4 for all scans at once)."""
    t0 = time.perf_counter()
    _check_options(target, localize, threshold, relative_threshold, max_normal_angle)
    pairs = []
    for i, (scan, lm) in enumerate(zip(scans, scan_landmarks)):
        try:
            pairs.append(_checked_landmarks(reference, reference_landmarks, scan, lm))
        except (LandmarkError, MeshError, ShapeError, NonFiniteError, DegenerateError) as e:
            raise type(e)(f"scan {i}: {e}") from e
    R, dt, B = reference.vertices, reference.vertices.dtype, len(scans)
    thr = acceptance_threshold(reference, threshold, relative_threshold)
    ref_lm = pairs[0][0].to(dt)[None].expand(B, -1, -1)
    scan_lm = torch.stack([lm.to(dt) for _, lm in pairs])
    # (2), (3): every scan's Procrustes and landmark TPS in one batched solve each
    T, _, tps, lm_rms, res = _align_landmarks(scan_lm, ref_lm, kernel, regularization)
    t_align = time.perf_counter() - t0
    # (4) all scans warped at once (padded), one nearest-neighbour search over all of them
    t1 = time.perf_counter()
    n = torch.tensor([s.num_vertices for s in scans], device=R.device)
    padded = torch.zeros(B, int(n.max()), 3, dtype=dt, device=R.device)
    for b, s in enumerate(scans):
        padded[b, :s.num_vertices] = s.vertices.to(dt)
    W = tps(T.apply(padded))
    nn = nearest_neighbors(R[None].expand(B, -1, -1), W, point_lengths=n, max_distance=thr)
    t_match = time.perf_counter() - t1
    out, shared = [], {}
    for b, scan in enumerate(scans):
        Wb = W[b, :scan.num_vertices]
        match = _match_warped(R, Wb, scan, "vertex", thr, reject_boundary, max_normal_angle is not None,
                              nearest=(nn.indices[b], nn.distances[b]))
        diag = {"threshold": thr, "batch_size": B, "landmark_rms_procrustes": float(lm_rms[0][b]),
                "landmark_rms_tps": float(lm_rms[1][b]), "timings": {"align": t_align, "match": t_match}}
        with prefixed_warnings(f"scan {b}: ", LandmarkWarning):             # say which scan of the batch
            diag.update(check_landmarks(res[b], ref_lm[b], _names(reference_landmarks), landmarks=scan_lm[b]))
        out.append(_accept_and_localize(reference, scan, match, T[b], tps[b], reject_boundary, max_normal_angle,
                                        localize, diag, t0, shared))
    return out
