"""Ground-truth scoring of dense correspondence on simulated scans (used by the benchmark
script and by ``torchmorph run`` configs).

Error: distance from each found point to the true correspondent, in source units (mm), over
reference vertices whose true correspondent lies on the scan. Coverage: accepted among those.
False accepts: accepted where the true point is not on the scan (a hole or beyond the border),
as a share of all accepted matches (``fa_accepted``) and of the uncovered vertices (``fa_uncovered``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
from torch import Tensor

from ..clean import clean_mesh
from ..ops import SurfaceIndex, barycentric_interpolate, nearest_neighbors
from ..structures import Mesh

#: Scanner corruptions of the benchmark (range noise 0.1 mm, holes, spikes, floating pieces,
#: a random similarity, 1 mm landmark picking noise).
BENCHMARK_SCAN = dict(range_noise=0.1, holes=6, spikes=0.001, floating_pieces=3, rotation_deg=30, scale=(0.9, 1.1),
                      translation=50, landmark_noise=1.0)


@dataclass
class ScanCase:
    """A cleaned simulated scan with what scoring needs: the true source vertices ``face``
    (model topology, source units), ``transform`` (source -> scan) and ``true_points`` ``(N, 3)``
    float64, the source surface point each scan vertex sampled, in scan coordinates (NaN for
    floating pieces)."""

    scan: Mesh
    landmarks: object
    face: Tensor
    transform: object
    true_surface: SurfaceIndex
    spacing: float
    true_points: Tensor

    def truth(self, num_reference: int) -> tuple[Tensor, Tensor]:
        """The true correspondents of the first ``num_reference`` source vertices in scan
        coordinates ``(N, 3)`` float64, and ``(N,)`` whether each lies on the scan (within half
        the sampling spacing of the surface the scan sampled)."""
        truth = self.transform.to(torch.float64).apply(self.face[:num_reference].double()[None])[0]
        return truth, self.true_surface.query(truth.float()).distances.double() <= 0.5 * self.spacing


#: Seed of the reference face of the SFM benchmarks (a face no benchmark scan is drawn from).
REFERENCE_SEED = 999_999


def sfm_reference(sfm, levels: int, seed: int = 0):
    """The SFM topology subdivided ``levels`` times and, on it, the face of ``REFERENCE_SEED +
    seed`` as the reference of a benchmark.

    Returns:
        ``(subdivision, reference Mesh, its 23 control landmarks (23, 3))``.
    """
    from ..data import midpoint_subdivision

    sub = midpoint_subdivision(sfm.faces, sfm.mean.shape[0], levels=levels)
    ref_v = sub(sfm.sample(1, seed=seed + REFERENCE_SEED)[0])
    return sub, Mesh(ref_v, sub.faces), sfm.control_landmarks(ref_v).points      # original vertices come first


def make_case(source_vertices: Tensor, faces: Tensor, landmarks, resolution: int, seed: int, view: str = "cylindrical",
              **scan_kw) -> ScanCase:
    """Simulate (``BENCHMARK_SCAN`` unless given), clean, and keep the ground truth.

    ``view``: ``"cylindrical"`` (ear to ear, ``resolution`` columns per 360 degrees) or
    ``"frontal"`` (one depth view from the front, ``resolution`` columns across the face; see
    :func:`~torchmorph.data.frontal_view`).
    """
    from ..data import frontal_view, simulate_scan

    src = Mesh(source_vertices, faces)
    kw = dict(BENCHMARK_SCAN, **scan_kw)
    if view == "frontal":
        kw.update(frontal_view(source_vertices, resolution))
    elif view != "cylindrical":
        raise ValueError(f"unknown view {view!r}; expected 'cylindrical' or 'frontal'")
    else:
        kw["n_angles"] = resolution
        # holes keep their physical size (radius in pixels, defined at 512 columns)
        kw.setdefault("hole_radius", (3.0 * resolution / 512, 12.0 * resolution / 512))
    s = simulate_scan(src, landmarks, n_heights=resolution, seed=seed, **kw)
    cleaned = clean_mesh(s.mesh, s.landmarks)
    nn = nearest_neighbors(cleaned.mesh.vertices.double(), s.mesh.vertices.double())   # cleaning only removes
    true_pts = s.true_points(src)[nn.indices]
    f, v = s.mesh.faces, s.mesh.vertices.double()
    spacing = float((v[f[:, 0]] - v[f[:, 1]]).norm(dim=-1).median())
    return ScanCase(cleaned.mesh, cleaned.landmarks, source_vertices, s.transform,
                    SurfaceIndex(torch.nan_to_num(true_pts).float(), cleaned.mesh.faces), spacing, true_pts)


def score(case: ScanCase, corr, num_reference: int) -> dict:
    """Per-scan tallies of one correspondence (see the module docstring)."""
    truth, covered = case.truth(num_reference)
    err = (corr.points.double() - truth).norm(dim=-1) / float(case.transform.scale[0])
    acc = corr.valid
    scored = acc & covered
    return dict(err=err[scored].numpy(), ids=torch.nonzero(scored).reshape(-1).numpy(), covered=int(covered.sum()),
                accepted_cov=int(scored.sum()),
                false=int((acc & ~covered).sum()), uncovered=int((~covered).sum()), accepted=int(acc.sum()))


def summarize(rows: list, times: list) -> dict:
    """Aggregate :func:`score` rows: error statistics (mm), coverage, false accepts, seconds per scan."""
    e = np.concatenate([r["err"] for r in rows]) if rows else np.zeros(0)
    n = lambda key: sum(r[key] for r in rows)  # noqa: E731
    return {"mean": float(e.mean()) if e.size else float("nan"), "median": float(np.median(e)) if e.size else float("nan"),
            "p90": float(np.percentile(e, 90)) if e.size else float("nan"),
            "p99": float(np.percentile(e, 99)) if e.size else float("nan"),
            "coverage": n("accepted_cov") / max(1, n("covered")), "fa_accepted": n("false") / max(1, n("accepted")),
            "fa_uncovered": n("false") / max(1, n("uncovered")), "seconds_per_scan": float(np.mean(times)) if times else 0.0}


def region_means(rows: list, regions: dict) -> dict:
    """Mean error (mm) and share of the scored matches in each region: ``regions`` maps a name
    to an ``(N_ref,)`` bool mask of reference vertices; ``rows`` are :func:`score` rows."""
    e = np.concatenate([r["err"] for r in rows]) if rows else np.zeros(0)
    ids = np.concatenate([r["ids"] for r in rows]) if rows else np.zeros(0, dtype=np.int64)
    out = {}
    for name, mask in regions.items():
        m = np.asarray(mask)[ids]
        out[name] = {"mean": float(e[m].mean()) if m.any() else float("nan"),
                     "share": float(m.mean()) if m.size else float("nan")}
    return out


def format_row(name: str, s: dict) -> str:
    return (f"{name:<32} {s['mean']:7.3f} {s['median']:7.3f} {s['p90']:7.3f} {s['p99']:7.3f} "
            f"{100 * s['coverage']:8.2f}% {100 * s['fa_accepted']:7.2f}% {100 * s['fa_uncovered']:7.2f}% "
            f"{s['seconds_per_scan']:8.2f}")


HEADER = (f"{'method':<32} {'mean':>7} {'median':>7} {'p90':>7} {'p99':>7} {'coverage':>9} {'FA/acc':>8} "
          f"{'FA/unc':>8} {'s/scan':>8}   (errors in mm)")


def held_out_landmark_error(reference: Mesh, reference_landmarks: Tensor, scan: Mesh, scan_landmarks: Tensor,
                            control, device="cpu", **correspond_kw) -> dict:
    """Correspond (on ``device``) with the ``control`` rows of the landmarks, score the other rows
    (:func:`score_held_out`, on the CPU); ``seconds`` is the time
    :func:`~torchmorph.correspond.correspond` took (with moving the meshes there)."""
    import time

    from ..correspond import correspond

    ctrl = torch.as_tensor(list(control))
    t = time.perf_counter()
    corr = correspond(reference.to(device), reference_landmarks[ctrl].float().to(device), scan.to(device),
                      scan_landmarks[ctrl].float().to(device), **correspond_kw).to("cpu")
    dt = time.perf_counter() - t
    out = score_held_out(reference, reference_landmarks, scan_landmarks, control, corr.points, corr.valid)
    out.update(coverage=corr.coverage, seconds=dt)
    return out


def score_held_out(reference: Mesh, reference_landmarks: Tensor, scan_landmarks: Tensor, control,
                   points: Tensor, valid: Optional[Tensor] = None) -> dict:
    """Held-out landmark error of a registration of ``reference`` onto a scan.

    ``points`` ``(N_ref, 3)``: where each reference vertex lands on the scan (scan coordinates;
    a :class:`~torchmorph.correspond.Correspondence`'s points, or the deformed vertices of any
    other registration), ``valid`` ``(N_ref,)`` which were found (default all). A held-out
    reference landmark (a row not in ``control``) is carried through its reference triangle: the
    barycentric combination of its three vertices' points; its error is the distance to the
    scan's own landmark (scan units), scored where all three were found. ``jaw_contour_mean`` and
    ``other_mean`` split the rows into iBUG's jaw contour (rows 0-16 of 68: the face outline of
    the 2-D scheme) and the others. ``control_mean`` and ``all_mean``: the same error at the
    control rows and over every row (controls included).
    """
    L = reference_landmarks.shape[0]
    is_ctrl = torch.zeros(L, dtype=torch.bool)
    is_ctrl[torch.as_tensor([int(i) for i in control], dtype=torch.int64)] = True
    sp = SurfaceIndex(reference.vertices, reference.faces).query(reference_landmarks.to(reference.vertices.dtype))
    fv = reference.faces[sp.face_index]
    ok = torch.ones(L, dtype=torch.bool) if valid is None else valid[fv].all(1).cpu()
    pred = barycentric_interpolate(points.double(), reference.faces, sp.face_index, sp.barycentric)
    every = (pred - scan_landmarks.double()).norm(dim=-1).cpu()
    held = ~is_ctrl
    err = every[held & ok]
    # iBUG-68 rows 0-16 are the jaw contour (a 2-D silhouette convention), the others anatomical
    contour = ((torch.arange(L) < 17) if L == 68 else torch.zeros(L, dtype=torch.bool))[held & ok]
    part = lambda x: float(x.mean()) if x.numel() else float("nan")  # noqa: E731
    return {"mean": part(err), "median": float(err.median()) if err.numel() else float("nan"),
            "max": float(err.max()) if err.numel() else float("nan"), "found": int(err.numel()),
            "held_out": int(held.sum()), "jaw_contour_mean": part(err[contour]), "jaw_contour_found": int(contour.sum()),
            "other_mean": part(err[~contour]), "errors": err.tolist(),
            "rows": torch.nonzero(held & ok).reshape(-1).tolist(), "control_mean": part(every[is_ctrl & ok]),
            "all_mean": part(every[ok])}
