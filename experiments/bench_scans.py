"""Benchmark: simulate Cyberware-style scans of a subdivided SFM face, clean a 600k-vertex scan.

    python experiments/bench_scans.py

Needs the shared face data (../shared/data or $TORCHMORPH_DATA).
"""
from __future__ import annotations

import time

from _common import PeakMemory, mb, require_data
from torchmorph import Mesh
from torchmorph.clean import clean_mesh
from torchmorph.data import load_sfm, midpoint_subdivision, simulate_scan

CORRUPT = dict(range_noise=0.1, holes=8, spikes=0.001, floating_pieces=4, rotation_deg=20, translation=30,
               landmark_noise=1.0)


def main():
    d = require_data()
    sfm = load_sfm(d / "sfm" / "sfm_shape_3448.npz")
    sub = midpoint_subdivision(sfm.faces, sfm.mean.shape[0], levels=2)
    x = sub(sfm.sample(1, seed=0))[0]
    src = Mesh(x, sub.faces)
    lm = sfm.control_landmarks(x)
    print(f"source: subdivided SFM sample, {src.num_vertices:,} vertices, {src.num_faces:,} faces")
    for res in (512, 1024):
        simulate_scan(src, lm, n_angles=res, n_heights=res, seed=1, **CORRUPT)   # warm-up
        with PeakMemory() as pm:
            t = time.perf_counter()
            s = simulate_scan(src, lm, n_angles=res, n_heights=res, seed=1, **CORRUPT)
            dt = time.perf_counter() - t
        print(f"simulate {res} x {res}: {dt:.2f} s, peak extra memory {mb(pm.extra)}, "
              f"{s.mesh.num_vertices:,} vertices, {s.mesh.num_faces:,} faces, "
              f"{int(s.outlier.sum())} outlier vertices")
    # about 600,000 vertices: 1,260 x 1,260 rays on this face
    s = simulate_scan(src, lm, n_angles=1260, n_heights=1260, seed=2, **CORRUPT)
    with PeakMemory() as pm:
        t = time.perf_counter()
        r = clean_mesh(s.mesh, s.landmarks)
        dt = time.perf_counter() - t
    print(f"clean a {s.mesh.num_vertices:,}-vertex scan (default steps, 23 landmarks): {dt:.2f} s, "
          f"peak extra memory {mb(pm.extra)}")
    print(r.report)
    outl = int(s.outlier.sum())
    print(f"planted outlier vertices {outl}; vertices removed {s.mesh.num_vertices - r.mesh.num_vertices}; "
          f"max landmark displacement {max(r.report.landmark_displacement):.3f} mm")


if __name__ == "__main__":
    main()
