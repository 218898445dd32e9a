"""Where the remaining error of dense correspondence and of model fitting comes from.

    python experiments/tangential_limits.py [--scans 5] [--reference-scans 10] [--faces 4] [--parts 123]

Part 1, correspondence (the SFM benchmark's setup, 512 x 512 scans, 1 mm landmark noise):

* the refined correspondence's error split into its component along the true surface normal
  and its tangential component (sliding along the surface);
* the floor of the deformation class: the refinement's smoothing TPS (its kernel and final
  stiffness) fitted to the TRUE correspondences (its node count, 300, 1000 nodes), then
  localised on the scan as the refinement is;
* whether the truth is a fixed point of the refinement: the default refinement started at that
  fit on its own node count, with the noisy landmarks and without landmarks. Closest
  points see only the normal offset, so each refit lets the smoothing slide the surface: the
  error grows back toward the refined figure (the smoothest map onto the scan is not the true one);
  and the refinement's objective at both ends (its last fit's, on that map's own pairs; with
  the bending energy and mean pair distance): where it is lower for the refined map, the
  objective itself prefers that map to the one near the truth, and no better optimiser helps;
* how much the true deformation between two SFM faces stretches the surface (log area ratio
  of each reference triangle, its standard deviation) against the refined deformation.

Part 2, the reference: the same scans corresponded to references between the SFM mean and
the benchmark's reference face (``mean + t (face - mean)``, t = 0, 0.5, 1, 1.5); for each, the
error and its systematic part, the error vector averaged over the scans per reference vertex
(a share of the mean squared error; with n scans, independent errors alone give about 1/n), and
the scan-specific part: each scan's error vector minus the other scans' mean at that vertex (the
common part is one reparameterisation of the reference, shared by every scan).

Part 3, fitting a model built from ground-truth correspondences (100 SFM faces, 60 components)
to complete 512 x 512 scans of held-out faces: fit_scan, the oracle posterior (known
correspondences) and the surface oracle (the true surface's normal offsets alone: a noise-free,
hole-free scan with exact closest points, started at the true pose, no landmarks: what a fit
that sees only the surface gets), each with its distance to the scan surface and its normal /
tangential error; observation noise as in the partial-scan experiment
(``PartialConfig.noise_std``); and the share of the model's variance that moves the surface
along its normals.
"""
from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import torch

from _common import require_data, truth_model
from torchmorph import Mesh
from torchmorph.align import fit_tps_smoothing
from torchmorph.config import PartialConfig
from torchmorph.correspond import RefineConfig, correspond, prepare_reference
from torchmorph.correspond.refine import farthest_point_sampling, refine_deformation
from torchmorph.data import load_sfm
from torchmorph.evaluate.correspondence import make_case, sfm_reference
from torchmorph.evaluate.reconstruction import observed_vertices, oracle_posterior, surface_oracle_posterior
from torchmorph.fit import fit_scan
from torchmorph.ops import SurfaceIndex, barycentric_interpolate
from torchmorph.structures import compute_face_normals, compute_vertex_normals


def split_normal_tangential(x: torch.Tensor, truth: torch.Tensor, faces: torch.Tensor) -> tuple:
    """Per-vertex ``(|normal component|, |tangential component|)`` of ``x - truth``, the normal
    being the true surface's."""
    n = compute_vertex_normals(truth, faces)
    d = x - truth
    dn = (d * n).sum(-1, keepdim=True)
    return dn.abs()[:, 0], (d - dn * n).norm(dim=-1)


def log_area_std(v: torch.Tensor, v0: torch.Tensor, faces: torch.Tensor) -> float:
    def area(x):
        return torch.linalg.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]], dim=-1).norm(dim=-1)
    return float(torch.log(area(v) / area(v0)).std())


def _objective(deformation, history) -> tuple:
    """(objective, bending energy, mean pair distance) of a refinement's last iteration."""
    return history[-1]["objective"], float(deformation.bending_energy()[0]), history[-1]["mean_distance"]


def correspondence_part(sfm, n_scans: int) -> None:
    sub, reference, ref_lm = sfm_reference(sfm, levels=2)
    R = reference.vertices.double()
    default = RefineConfig()
    prep = prepare_reference(reference.vertices, reference.faces, ref_lm, default)
    node_counts = (default.num_nodes, 300, 1000)
    nodes = {k: R[farthest_point_sampling(R, k)] for k in node_counts}
    rows = []
    for i in range(n_scans):
        face = sub(sfm.sample(1, seed=i)[0])
        c = make_case(face, sub.faces, sfm.control_landmarks(face), 512, seed=10_000 + i)
        rows.append(_scan_limits(c, reference, ref_lm, prep, default, nodes, seed=i))
    cat = {k: np.concatenate([r[k] for r in rows]) for k in rows[0] if isinstance(rows[0][k], np.ndarray)}
    print(f"correspondence, {n_scans} scans (refined, default settings), errors in mm:")
    print(f"  error mean {cat['error'].mean():.3f}: normal component {cat['normal'].mean():.3f}, "
          f"tangential component {cat['tangential'].mean():.3f}")
    for k in node_counts:
        f = cat[f"floor {k}"]
        print(f"  the refinement's smoothing TPS on {k:>4} nodes fitted to the TRUE pairs: mean {f.mean():.3f}, "
              f"p90 {np.percentile(f, 90):.3f}")
    for name in ("noisy landmarks", "no landmarks"):
        f = cat[f"drift {name}"]
        print(f"  the refinement started at that {default.num_nodes}-node fit, {name}: mean {f.mean():.3f}, "
              f"p90 {np.percentile(f, 90):.3f}")
    (o_r, be_r, d_r), (o_t, be_t, d_t) = (np.mean([r[k] for r in rows], 0) for k in ("refined", "from truth"))
    lower = sum(r["refined"][0] < r["from truth"][0] for r in rows)
    print(f"  the refinement's objective (last iteration, its own pairs): refined {o_r:.0f} against {o_t:.0f} for "
          f"the map started at the truth (noisy landmarks), lower on {lower} of {n_scans} scans; bending energy "
          f"{be_r:.0f} against {be_t:.0f}, mean pair distance {d_r:.3f} against {d_t:.3f}")
    print(f"  surface stretch, std of the log area ratio per triangle: true deformation "
          f"{np.mean([r['stretch true'] for r in rows]):.3f}, refined deformation "
          f"{np.mean([r['stretch refined'] for r in rows]):.3f}")


def _scan_limits(c, reference, ref_lm, prep, default, nodes: dict, seed: int) -> dict:
    """One scan's part 1 figures: per-vertex errors (arrays, mm) of the refined map, its normal
    and tangential components, the truth fits (``floor k``) and the drift from the truth; the
    objectives ``(objective, bending, mean pair distance)`` of the refined map and of the one
    started at the truth; the surface stretch of the true and refined deformations."""
    N, F, R = reference.num_vertices, reference.faces, reference.vertices.double()
    corr = correspond(reference, ref_lm, c.scan, c.landmarks, refine="tps", prepared=prep)
    s = float(c.transform.scale[0])
    truth, covered = c.truth(N)                                           # scan coordinates
    m = corr.valid & covered
    dn, dt = split_normal_tangential(corr.points.double().nan_to_num(), truth, F)
    out = {"error": ((corr.points.double() - truth).norm(dim=-1)[m] / s).numpy(),
           "normal": (dn[m] / s).numpy(), "tangential": (dt[m] / s).numpy()}
    # deformation-class floor: the smoothing TPS fitted to the true pairs (reference -> aligned scan)
    A = corr.transform.to(torch.float64)
    truth_aligned = A.apply(truth[None])[0]
    S = A.apply(c.scan.vertices.double()[None])[0]
    index = SurfaceIndex(S, c.scan.faces)
    pairs = torch.nonzero(covered).reshape(-1)
    pairs = pairs[torch.randperm(pairs.numel(), generator=torch.Generator().manual_seed(seed))[:4000]]

    def localised_error(g):                     # closest scan point of each deformed vertex, as refined
        sp = index.query(g(R[None].to(g.weights.dtype))[0].double())
        pts = barycentric_interpolate(c.scan.vertices.double(), c.scan.faces, sp.face_index, sp.barycentric)
        ok = covered & (sp.distances < default.max_distance * prep.size)
        return ((pts - truth).norm(dim=-1)[ok] / s).numpy()

    for k, X in nodes.items():                  # fitted in the refinement's dtype (float32), its last fit
        g = fit_tps_smoothing(X[None].float(), R[pairs][None].float(), truth_aligned[pairs][None].float(),
                              kernel=default.kernel, regularization=default.stiffness[-1])
        out[f"floor {k}"] = localised_error(g)
        if k == default.num_nodes:              # is the truth a fixed point of the refinement?
            Sf = S.float()
            index_f, normals_f = SurfaceIndex(Sf, c.scan.faces), compute_face_normals(Sf, c.scan.faces)
            lm_g = A.apply(c.landmarks.points.double()[None])[0].float()
            for name, lw in (("noisy landmarks", default.landmark_weight), ("no landmarks", 0.0)):
                r = refine_deformation(prep, Sf, c.scan.faces, index_f, normals_f, lm_g, g,
                                       replace(default, landmark_weight=lw))
                out[f"drift {name}"] = localised_error(r.deformation)
                if lw > 0:
                    out["from truth"] = _objective(r.deformation, r.history)
    out["refined"] = _objective(corr.deformation, corr.diagnostics["refine_history"])
    out["stretch true"] = log_area_std(truth_aligned, R, F)
    D = corr.deformation(R[None].to(corr.deformation.weights.dtype))[0].double()
    out["stretch refined"] = log_area_std(D, R, F)
    return out


def reference_part(sfm, n_scans: int) -> None:
    sub, reference, _ = sfm_reference(sfm, levels=2)
    N, mean_face, face = reference.num_vertices, sub(sfm.mean), reference.vertices
    faces = [sub(sfm.sample(1, seed=i)[0]) for i in range(n_scans)]
    cases = [make_case(f, sub.faces, sfm.control_landmarks(f), 512, seed=10_000 + i) for i, f in enumerate(faces)]
    print(f"reference choice, {n_scans} scans (refined), errors in mm; systematic share: |mean error vector per "
          f"vertex|^2 / mean |error|^2 (about {1 / n_scans:.2f} if the scans' errors were independent):")
    for t in (0.0, 0.5, 1.0, 1.5):
        ref = Mesh(mean_face + t * (face - mean_face), sub.faces)
        lm = sfm.control_landmarks(ref.vertices).points
        prep = prepare_reference(ref.vertices, ref.faces, lm, RefineConfig())
        E = torch.full((n_scans, N, 3), float("nan"), dtype=torch.float64)      # error vectors, SFM frame
        for i, c in enumerate(cases):
            corr = correspond(ref, lm, c.scan, c.landmarks, refine="tps", prepared=prep)
            m = corr.valid & c.truth(N)[1]
            back = c.transform.to(torch.float64).inverse().apply(corr.points.double()[None])[0]   # SFM frame
            E[i][m] = (back - c.face[:N].double())[m]
        found = ~E[..., 0].isnan()
        seen = found.sum(0) >= max(2, n_scans // 2)
        bias = E.nanmean(0)[seen].square().sum(-1).mean()
        mse = E.square().sum(-1).nanmean(0)[seen].mean()
        # the scan-specific part: each scan's error minus the other scans' mean error at that vertex
        total, count = torch.nan_to_num(E).sum(0), found.sum(0)
        own = [(E[i] - (total - torch.nan_to_num(E[i])) / (count - 1).clamp_min(1)[:, None])[found[i] & (count >= 2)]
               for i in range(n_scans)]
        print(f"  t = {t:3.1f} ({float((ref.vertices - mean_face).norm(dim=-1).mean()):4.2f} mm from the mean): "
              f"error mean {float(E.norm(dim=-1).nanmean()):.3f}, systematic share {float(bias / mse):.2f}, "
              f"scan-specific part {float(torch.cat(own).norm(dim=-1).mean()):.3f}")


def fitting_part(sfm, n_faces: int) -> None:
    sub, model = truth_model(sfm)
    ids = sfm.control_vertex_ids()
    print(f"fitting: model from 100 faces' true correspondences, {model.num_vertices:,} vertices, "
          f"{model.num_components} components; complete 512 x 512 scans of {n_faces} held-out faces (mm):")
    Q = (model.components * model.stddev[:, None, None]).double()
    normal_var = torch.einsum("knd,nd->kn", Q, compute_vertex_normals(model.mean.double(), model.faces)).square().sum()
    print(f"  share of the model's variance along the mean's normals: {float(normal_var / Q.square().sum()):.3f} "
          f"(the rest moves vertices along the surface: a scan sees it only through the same modes' normal part)")
    print(f"  {'':<14} {'error':>7} {'normal':>7} {'tangential':>10} {'scan -> surface':>16}")
    noise = PartialConfig().noise_std
    rows = {"fit": [], "oracle": [], "surface oracle": [], "truth": []}
    for i in range(n_faces):
        face = sub(sfm.sample(1, seed=5000 + i)[0])
        c = make_case(face, sub.faces, sfm.control_landmarks(face), 512, seed=30_000 + i)
        T = c.transform.to(torch.float64)
        s = float(T.scale[0])
        truth = T.apply(face.double()[None])[0]
        observed = observed_vertices(truth, Mesh(torch.nan_to_num(c.true_points), c.scan.faces), c.spacing)
        obs = torch.nonzero(observed).reshape(-1)
        fit = fit_scan(model, c.scan, c.landmarks.points, ids, noise_std=noise)
        orc = oracle_posterior(model, obs, truth[obs], noise)
        surf = surface_oracle_posterior(model, obs, truth, noise)
        sel = torch.randperm(c.scan.num_vertices, generator=torch.Generator().manual_seed(i))[:20000]
        for name, x in (("fit", fit.reconstruction.double()), ("oracle", orc.double()),
                        ("surface oracle", surf.double()), ("truth", truth)):
            dn, dt = split_normal_tangential(x, truth, model.faces)
            d = SurfaceIndex(x, model.faces).query(c.scan.vertices.double()[sel]).distances
            rows[name].append([float((x - truth).norm(dim=-1)[observed].mean()) / s, float(dn[observed].mean()) / s,
                               float(dt[observed].mean()) / s, float(d[d < 5].mean()) / s])
    for name, r in rows.items():
        m = np.mean(r, 0)
        print(f"  {name:<14} {m[0]:7.3f} {m[1]:7.3f} {m[2]:10.3f} {m[3]:16.3f}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scans", type=int, default=5)
    ap.add_argument("--reference-scans", type=int, default=10)
    ap.add_argument("--faces", type=int, default=4)
    ap.add_argument("--parts", default="123", help="which parts to run, e.g. 3")
    a = ap.parse_args()
    sfm = load_sfm(require_data() / "sfm" / "sfm_shape_3448.npz")
    torch.manual_seed(0)
    if "1" in a.parts:
        correspondence_part(sfm, a.scans)
    if "2" in a.parts:
        reference_part(sfm, a.reference_scans)
    if "3" in a.parts:
        fitting_part(sfm, a.faces)


if __name__ == "__main__":
    main()
