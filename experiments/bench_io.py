"""Benchmark: reading a scan in every mesh format torchmorph reads, time and peak memory.

    python experiments/bench_io.py [--width 640] [--height 480]

One frontal range scan of a procedural face (no data needed), ``width x height`` rays, written as
each format: the range image itself as an FRGC ``.abs`` and a Bosphorus ``.bnt``, its mesh as
PLY (binary), OBJ, STL, OFF and VRML; the ``.abs``, OBJ and PLY also gzip-compressed (``.abs.gz``
as FRGC ships its scans; their memory per file byte is per uncompressed byte, which the guard
reads from the gzip trailer). Each file is read in a fresh process (so that memory freed
by an earlier read cannot hide the peak): printed per format, the file's size, ``load_mesh``'s
time (the second of two reads), the peak resident memory of the first read above the level
before it (the readers imported), that memory per file byte and per vertex + face, and the
factor the memory guard (``torchmorph.io.meshes``) assumes for the format (per vertex + face
from the header for PLY / OFF, per file byte for the others), which must not be below it.
"""
from __future__ import annotations

import argparse
import gzip
import json
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from _common import mb
from torchmorph.data import frontal_view, procedural_faces, simulate_scan
from torchmorph.io import save_mesh
from torchmorph.io import meshes


def write_abs(path: Path, xyz: np.ndarray, valid: np.ndarray) -> None:
    """An FRGC .abs: the header lines, then the flags and the X, Y, Z rows."""
    R, C = valid.shape
    rows = [" ".join(map(str, valid.astype(int).ravel()))]
    rows += [" ".join(f"{v:.6f}" for v in np.where(valid, a, -999999.0).ravel()) for a in xyz]
    path.write_text(f"{R} rows\n{C} columns\npixels (flag X Y Z):\n" + "\n".join(rows) + "\n")


def write_bnt(path: Path, xyz: np.ndarray, valid: np.ndarray, zmin: float = -1e9) -> None:
    """A Bosphorus .bnt (its authors' layout), points row by row with their image coordinates."""
    R, C = valid.shape
    u, v = np.meshgrid(np.arange(C) / (C - 1), np.arange(R) / (R - 1))
    cols = [np.where(valid, a, zmin).ravel() for a in (*xyz, u, v)]
    name = b"scan.png"
    head = struct.pack("<HHdH", R, C, zmin, len(name)) + name + struct.pack("<I", 5 * R * C)
    path.write_bytes(head + np.concatenate(cols).astype("<f8").tobytes())


def write_wrl(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """A VRML 2.0 file of one IndexedFaceSet."""
    pts = ",\n".join(f"{a:.6f} {b:.6f} {c:.6f}" for a, b, c in vertices)
    idx = ",\n".join(f"{a} {b} {c} -1" for a, b, c in faces)
    path.write_text(f"#VRML V2.0 utf8\nShape {{ geometry IndexedFaceSet {{\n coord Coordinate {{ point [\n{pts} ] }}\n"
                    f" coordIndex [\n{idx} ] }} }}\n")


#: Run in a fresh process: the first read's peak resident memory above the level before it, and
#: the time of a second read.
READ_ONCE = """
import json, sys, time
sys.path.insert(0, sys.argv[2])
import pymeshlab, trimesh
from _common import PeakMemory
from torchmorph.io import load_mesh
with PeakMemory() as pm:            # sampled: ru_maxrss would keep the forking parent's peak
    m = load_mesh(sys.argv[1])
n = m.num_vertices + m.num_faces
del m
t = time.perf_counter(); load_mesh(sys.argv[1]); dt = time.perf_counter() - t
print(json.dumps({"peak": pm.extra, "elements": n, "seconds": dt}))
"""


def guard(path: Path) -> str:
    """The factor the memory guard assumes for ``path``."""
    ext = meshes.mesh_suffix(path)
    if ext in meshes.LOAD_BYTES_PER_ELEMENT:
        return f"{meshes.LOAD_BYTES_PER_ELEMENT[ext]} per vertex + face"
    return f"{meshes.LOAD_BYTES_PER_FILE_BYTE[ext]} per file byte"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    a = ap.parse_args()
    pop = procedural_faces(1, seed=0, resolution=300)
    view = frontal_view(pop.vertices[0], a.width)
    sim = simulate_scan(pop.mesh(0), pop.landmarks(0), axis=view["axis"], n_angles=view["n_angles"],
                        n_heights=a.height, seed=0, range_noise=0.1)
    g = (sim.grid_index - sim.grid_index.min(0).values).numpy()
    R, C = g.max(0) + 1
    xyz, valid = np.zeros((3, R, C)), np.zeros((R, C), dtype=bool)
    xyz[:, g[:, 0], g[:, 1]] = sim.mesh.vertices.double().numpy().T
    valid[g[:, 0], g[:, 1]] = True
    xyz[2] -= 1000.0                                    # FRGC's frame: the sensor at the origin, looking along -z
    V, F = sim.mesh.vertices.double().numpy(), sim.mesh.faces.numpy()
    print(f"scan: a {R} x {C} range image, {sim.mesh.num_vertices:,} vertices, {sim.mesh.num_faces:,} faces")
    print(f"{'format':8s} {'file':>10s} {'load':>8s} {'peak extra':>12s} {'per file byte':>14s} "
          f"{'per element':>12s}   guard")
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        files = {".abs": lambda p: write_abs(p, xyz, valid), ".bnt": lambda p: write_bnt(p, xyz, valid),
                 ".wrl": lambda p: write_wrl(p, V, F)}
        for ext in (".ply", ".obj", ".stl", ".off"):
            files[ext] = lambda p: save_mesh(p, sim.mesh)
        for ext, write in files.items():
            write(d / f"scan{ext}")
        for ext in (".abs", ".obj", ".ply"):                 # gzip-compressed (FRGC ships .abs.gz)
            (d / f"scan{ext}.gz").write_bytes(gzip.compress((d / f"scan{ext}").read_bytes(), compresslevel=6))
        for name in [*files, ".abs.gz", ".obj.gz", ".ply.gz"]:
            path = d / f"scan{name}"
            size = (d / f"scan{name.removesuffix('.gz')}").stat().st_size      # the uncompressed size
            out = subprocess.run([sys.executable, "-c", READ_ONCE, str(path), str(Path(__file__).parent)],
                                 capture_output=True, text=True, check=True).stdout
            r = json.loads(out.strip().splitlines()[-1])
            print(f"{name:8s} {mb(path.stat().st_size):>10s} {r['seconds']:7.2f}s {mb(r['peak']):>12s} "
                  f"{r['peak'] / size:14.1f} {r['peak'] / r['elements']:12.0f}   {guard(path)}")


if __name__ == "__main__":
    main()
