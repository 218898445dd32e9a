"""The landmark check: false alarms on real and simulated faces, and misplaced landmarks found.

    python experiments/landmark_check.py [--faces 200] [--moved 100]

Two checks (``torchmorph.align``): the similarity residual (``suspect_landmarks``: a row far from
the reference's once the sets are aligned) and the other rows' prediction
(``mispredicted_landmarks``: a row far from where a thin-plate spline through the other rows puts
it). Printed: how many landmark sets each flags among faces whose landmarks are right (SFM faces
with 1 mm picking noise, procedural faces, and james / the template / the SFM mean against each
other), on the 23 control points and on the 11 and 12 of either half face; then, on other SFM
faces with one control point moved by 25, 30 or 40 mm across the face (in the x-y plane), how
often each names the moved row, and how often the full check names another row too. Last, the
mirror check (``mirror_ratio``: a reflection's RMS over a rotation's; below ``MIRROR_RMS_SHARE``
is refused as mirrored): its range on the right sets above, on the same sets mirrored (x -> -x),
and with their left and right rows exchanged.
"""
from __future__ import annotations

import argparse
import itertools

import numpy as np
import torch

from _common import require_data
from torchmorph.align import aligned_residuals, landmark_size, landmark_suspects, mirror_ratio, \
    mispredicted_landmarks, suspect_landmarks
from torchmorph.align.outliers import MIRROR_RMS_SHARE
from torchmorph.data import load_sfm, procedural_faces
from torchmorph.data.sfm import IBUG_CONTROL_23


def similarity_rows(x, ref) -> list:
    return suspect_landmarks(aligned_residuals(x, ref), landmark_size(ref)).tolist()


def spline_rows(x, ref) -> list:
    return mispredicted_landmarks(x, ref).tolist()


#: iBUG-68 rows and their mirror images (the subject's left for right): jaw, brows, nostrils,
#: eyes, outer and inner lips; the rows on the midline map to themselves.
IBUG_MIRROR_PAIRS = ([(i, 16 - i) for i in range(8)] + [(17 + i, 26 - i) for i in range(5)] + [(31, 35), (32, 34)]
                     + [(36, 45), (37, 44), (38, 43), (39, 42), (40, 47), (41, 46)]
                     + [(48, 54), (49, 53), (50, 52), (55, 59), (56, 58), (60, 64), (61, 63), (65, 67)])


def exchanged(rows: list) -> list:
    """Positions in ``rows`` (iBUG-68 rows, a set closed under mirroring) of each row's mirror."""
    mirror = dict(IBUG_MIRROR_PAIRS + [(b, a) for a, b in IBUG_MIRROR_PAIRS])
    return [rows.index(mirror.get(r, r)) for r in rows]


def mirror_lines(sets: dict, ref_of: dict, swap: dict) -> list:
    """One line per group of landmark sets ``{group: [(L, 3), ...]}`` against ``ref_of[group]``:
    the mirror ratio's range as they are, mirrored, and with left and right exchanged (by the
    positions ``swap[group]``, where given)."""
    flip = torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    lines = []
    for group, xs in sets.items():
        ref = ref_of[group]
        right = [mirror_ratio(x, ref) for x in xs]
        mirrored = [mirror_ratio(x * flip, ref) for x in xs]
        line = (f"  {group}: right {min(right):.2f}-{max(right):.2f} ({sum(r < MIRROR_RMS_SHARE for r in right)} "
                f"refused of {len(xs)}); mirrored {min(mirrored):.2f}-{max(mirrored):.2f} "
                f"({sum(r < MIRROR_RMS_SHARE for r in mirrored)} refused)")
        if swap.get(group) is not None:
            ex = [mirror_ratio(x[swap[group]], ref) for x in xs]
            refused = sum(r < MIRROR_RMS_SHARE for r in ex)
            line += f"; left / right exchanged {min(ex):.2f}-{max(ex):.2f} ({refused} refused)"
        lines.append(line)
    return lines


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--faces", type=int, default=200, help="SFM faces with right landmarks")
    ap.add_argument("--moved", type=int, default=100, help="SFM faces with one landmark moved, per distance")
    a = ap.parse_args()
    d = require_data()
    sfm = load_sfm(d / "sfm" / "sfm_shape_3448.npz")
    ref = sfm.control_landmarks().points.double()
    L = ref.shape[0]
    g = torch.Generator().manual_seed(0)
    noise = lambda: torch.randn(L, 3, generator=g, dtype=torch.float64)          # noqa: E731  1 mm picking noise
    faces = sfm.sample(a.faces + a.moved, seed=1)
    sfm_sets = [sfm.control_landmarks(f).points.double() + noise() for f in faces[:a.faces]]
    pop = procedural_faces(120, seed=3)
    pref = pop.landmarks(0).points.double()
    rows23 = list(IBUG_CONTROL_23)
    real = {n: torch.from_numpy(np.load(d / "menpo3d" / f"{n}_landmarks_ibug68.npy")).double()[rows23]
            for n in ("james", "template")}
    real["SFM mean"] = ref
    parts = {"all 23": torch.ones(L, dtype=torch.bool), "half x<0": ref[:, 0] < 0, "half x>0": ref[:, 0] > 0}
    pairs = list(itertools.permutations(real, 2))
    print("sets flagged among faces whose landmarks are right (similarity residual | other rows' spline):")
    for part, m in parts.items():
        cells = [f"{sum(bool(c(x[m], ref[m])) for x in sfm_sets)}" for c in (similarity_rows, spline_rows)]
        line = f"  {part:9s} ({int(m.sum())} rows): {a.faces} SFM faces {cells[0]} | {cells[1]}"
        if part == "all 23":
            p = [pop.landmarks(i).points.double() for i in range(1, 120)]
            line += (f"; 119 procedural faces {sum(bool(similarity_rows(x, pref)) for x in p)} | "
                     f"{sum(bool(spline_rows(x, pref)) for x in p)}")
        flagged = [f"{u}->{v}" for u, v in pairs if similarity_rows(real[u][m], real[v][m])
                   or spline_rows(real[u][m], real[v][m])]
        line += f"; james / template / SFM mean, {len(pairs)} directed pairs: flagged {flagged or 'none'}"
        print(line)
    model = sfm.model()                       # the SFM's own iBUG rows (50 of the 68)
    rows = [int(n.split("_")[1]) for n in model.landmark_names]
    ref_rows = model.mean[model.landmark_ids].double()
    flagged = []
    for n in ("james", "template"):
        x = torch.from_numpy(np.load(d / "menpo3d" / f"{n}_landmarks_ibug68.npy")).double()[rows]
        for part, m in (("whole", slice(None)), ("x<0", ref_rows[:, 0] < 0), ("x>0", ref_rows[:, 0] > 0)):
            if landmark_suspects(x[m], ref_rows[m]).numel():
                flagged.append(f"{n} {part}")
    print(f"  the SFM's {len(rows)} iBUG rows (whole face and either half): james, template against the SFM mean: "
          f"flagged {flagged or 'none'}")
    print(f"one control point moved across the face, {a.moved} other SFM faces per distance "
          f"(moved row named: similarity residual | other rows' spline | both; another row named too):")
    for dist in (25.0, 30.0, 40.0):
        sim = spl = both = other = 0
        for k, f in enumerate(faces[a.faces:]):
            x = sfm.control_landmarks(f).points.double() + noise()
            i = k % L
            u = torch.randn(3, generator=g, dtype=torch.float64)
            u[2] = 0
            x[i] += dist * u / u.norm()
            s, p, full = similarity_rows(x, ref), spline_rows(x, ref), landmark_suspects(x, ref).tolist()
            sim, spl, both = sim + (i in s), spl + (i in p), both + (i in full)
            other += any(j != i for j in full)
        print(f"  {dist:.0f} mm: {sim} | {spl} | {both} of {a.moved}; another row {other}")
    print(f"the mirror check (reflection's RMS / rotation's; refused below {MIRROR_RMS_SHARE}):")
    sets = {f"{a.faces} SFM faces, {part} ({int(m.sum())} rows)": [x[m] for x in sfm_sets] for part, m in parts.items()}
    ref_of = {g: ref[m] for g, m in zip(sets, parts.values())}
    swap = {g: (exchanged(rows23) if part == "all 23" else None) for g, part in zip(sets, parts)}
    sets["119 procedural faces"], ref_of["119 procedural faces"] = [pop.landmarks(i).points.double()
                                                                    for i in range(1, 120)], pref
    for u, v in pairs:
        sets[f"{u} -> {v} (23)"], ref_of[f"{u} -> {v} (23)"] = [real[u]], real[v]
        swap[f"{u} -> {v} (23)"] = exchanged(rows23)
    for line in mirror_lines(sets, ref_of, swap):
        print(line)


if __name__ == "__main__":
    main()
