"""Mesh files: OBJ, PLY (ascii/binary), STL, OFF, through trimesh; VRML (.wrl, as 3dMD and the
BU-3DFE / BU-4DFE databases ship scans), read through MeshLab; range images of the FRGC (.abs)
and Bosphorus (.bnt) databases, read as the grid's triangles. Any of them may come
gzip-compressed (``face.abs.gz``, as FRGC distributes its scans; ``face.ply.gz``): read as what it
holds, its stem (``face``: the name of its outputs and of its landmark file) without the ``.gz``.

Vertex order is always the file's: nothing is merged, no seams are split.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from ..errors import FileFormatError, MeshTooLargeError, MissingFileError, TorchmorphError
from ..structures import Mesh
from ._atomic import atomic_path

MESH_EXTENSIONS = (".obj", ".ply", ".stl", ".off", ".wrl", ".abs", ".bnt")
#: What :func:`save_mesh` writes (``.wrl``, ``.abs`` and ``.bnt`` are read only).
MESH_WRITE_EXTENSIONS = (".obj", ".ply", ".stl", ".off")
#: An ``.abs`` range image's grid is triangulated where no triangle spans a depth (z) difference
#: above this many times the median spacing of neighbouring pixels, as the scanner simulator
#: does: a step at the face's outline (the nose's side seen edge-on) is not bridged.
ABS_DEPTH_JUMP = 4.0
#: ``.abs`` pixels with this X (and flag 0) hold no point.
ABS_INVALID = -999999.0


#: A mesh file's name may end in this after its extension: a gzip-compressed mesh, read as the
#: format its extension names (:func:`mesh_suffix`).
GZIP_SUFFIX = ".gz"


def _gzipped_name(path: Path) -> bool:
    """Whether the name is a mesh extension followed by ``.gz`` (``face.abs.gz``)."""
    return path.suffix.lower() == GZIP_SUFFIX and Path(path.stem).suffix.lower() in MESH_EXTENSIONS


def _compressed(path: Path, ext: str) -> bool:
    """Whether the file is read through gzip: named ``.gz``, or a VRML file that is
    gzip-compressed under its own name (VRML allows it; MeshLab does not read it so)."""
    return _gzipped_name(path) or (ext == ".wrl" and _is_gzip(path))


def mesh_suffix(path) -> str:
    """The format extension of a mesh file's name, lower case, looking through a ``.gz``:
    ``".abs"`` for ``face.abs.gz``, ``".ply"`` for ``face.PLY``; otherwise its last suffix."""
    path = Path(path)
    return Path(path.stem).suffix.lower() if _gzipped_name(path) else path.suffix.lower()


def is_mesh_name(path) -> bool:
    """Whether ``path``'s name is a mesh file's (:data:`MESH_EXTENSIONS`, or one of them ``.gz``)."""
    return mesh_suffix(path) in MESH_EXTENSIONS


def scan_stem(path) -> str:
    """The name a scan goes by (its outputs, its landmark file, its record in a summary): the
    file name less its extension, and less ``.gz`` first where it is compressed (``face`` for
    ``face.abs.gz`` and for ``face.ply``)."""
    path = Path(path)
    return Path(path.stem).stem if _gzipped_name(path) else path.stem


def _extension(path: Path, allowed) -> str:
    ext = path.suffix.lower()
    if ext not in allowed:
        raise FileFormatError(path, f"unknown extension {ext!r}; expected one of {', '.join(allowed)}")
    return ext


#: Peak bytes per byte of an ``.abs`` file while it is read: 12.2 for a 480 x 639 image of which
#: 75% holds points (11.0 MB, 232k vertices; ``experiments/bench_io.py``, in a fresh process).
#: The triangles grow with the share of valid pixels: a full 480 x 640 image 15.6. With a quarter
#: more as margin.
ABS_LOAD_BYTES_PER_FILE_BYTE = 20.0
#: Peak bytes per byte of a VRML file while MeshLab reads it: 19.2 for the same scan's mesh
#: (17.4 MB, 232k vertices, 462k faces; 1.9 s), with a quarter more as margin.
WRL_LOAD_BYTES_PER_FILE_BYTE = 25.0
#: Peak bytes per byte of a ``.bnt`` while it is read: 11.9 for the same image (11.7 MB; most of it
#: the triangulation's index grids), a full one 15.1; with a quarter more as margin.
BNT_LOAD_BYTES_PER_FILE_BYTE = 20.0
#: Peak bytes of loading, per vertex + face of a header's counts (PLY, OFF) or per byte of the
#: file (OBJ, STL): the peak resident memory above the level before loading a 580k-vertex,
#: 1.15M-face mesh (re-measured, maximum resident set: PLY 138, OFF 510 per element; OBJ 6.9,
#: STL 13.0 per byte, its corners merged), with about a quarter more as margin.
LOAD_BYTES_PER_ELEMENT = {".ply": 180, ".off": 640}
LOAD_BYTES_PER_FILE_BYTE = {".obj": 8.5, ".stl": 16.5, ".abs": ABS_LOAD_BYTES_PER_FILE_BYTE,
                            ".wrl": WRL_LOAD_BYTES_PER_FILE_BYTE, ".bnt": BNT_LOAD_BYTES_PER_FILE_BYTE}


def _bytes_per_file_byte(ext: str) -> float:
    """Peak loading bytes per byte of a file of ``ext`` (:data:`LOAD_BYTES_PER_FILE_BYTE`; the
    largest of them for PLY and OFF, whose headers usually give the counts instead)."""
    return LOAD_BYTES_PER_FILE_BYTE.get(ext, max(LOAD_BYTES_PER_FILE_BYTE.values()))


def available_memory() -> int:
    """Bytes of memory available to this process (``MemAvailable``; the physical size where
    that is unknown)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        import os

        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):      # pragma: no cover - non-POSIX
        return 2 ** 62


def _header_counts(path: Path, ext: str):
    """``(vertices, faces)`` from a PLY or OFF header, or None where the format has none."""
    import gzip
    import zlib

    try:
        with (gzip.open if _gzipped_name(path) else open)(path, "rb") as f:
            head = f.read(4096)
    except (OSError, EOFError, zlib.error):       # (a corrupt gzip stream: its read says so)
        return None
    if ext == ".ply":
        text = head.split(b"end_header")[0].decode("latin-1")
        counts = {}
        for line in text.splitlines():
            parts = line.split()
            if len(parts) == 3 and parts[0] == "element" and parts[2].isdigit():
                counts[parts[1]] = int(parts[2])
        return (counts["vertex"], counts.get("face", 0)) if "vertex" in counts else None
    if ext == ".off":
        lines = [ln.strip() for ln in head.decode("latin-1").splitlines()]
        lines = [ln for ln in lines if ln and not ln.startswith("#")]
        if lines and lines[0].upper().startswith("OFF"):
            rest = lines[0][3:].split() or (lines[1].split() if len(lines) > 1 else [])
            if len(rest) >= 2 and rest[0].isdigit() and rest[1].isdigit():
                return int(rest[0]), int(rest[1])
    return None


def mesh_file_counts(path):
    """``(vertices, faces)`` as a PLY or OFF file's header states them (nothing else is read),
    or None for another format or a header without them."""
    path = Path(path)
    return _header_counts(path, mesh_suffix(path))


#: No deflate stream expands more than about 1032 times (its longest match per bit pair).
GZIP_MAX_RATIO = 1032


def _gzip_size(path: Path) -> int:
    """The uncompressed size a gzip file's trailer states (modulo 4 GiB, so at least that), or 0
    for a file that is not gzip-compressed."""
    try:
        with open(path, "rb") as f:
            if f.read(2) != b"\x1f\x8b":
                return 0
            f.seek(-4, 2)
            size = int.from_bytes(f.read(4), "little")
            # deflate packs at most about 1032:1; more is a cut file's stray bytes (its read says so)
            return size if size <= GZIP_MAX_RATIO * f.tell() else 0
    except OSError:
        return 0


def check_mesh_fits_in_memory(path, available: int | None = None) -> None:
    """Raise :class:`MeshTooLargeError` (naming the file) when loading ``path`` would need more
    memory than is available: from the header's counts (PLY, OFF) or the file's size (the others;
    a gzip-compressed file's uncompressed size, as its trailer states)."""
    path = Path(path)
    ext = mesh_suffix(path)
    counts = _header_counts(path, ext)
    if counts is not None:
        needed = int((counts[0] + counts[1]) * LOAD_BYTES_PER_ELEMENT[ext])
        what = f"{counts[0]:,} vertices and {counts[1]:,} faces"
    else:
        # (only where the file is read so: another OBJ or STL may begin with gzip's two bytes)
        size = (_gzip_size(path) if _compressed(path, ext) else 0) or path.stat().st_size
        needed = int(size * _bytes_per_file_byte(ext))
        what = f"{size / 2**20:,.0f} MiB of {ext[1:].upper()}"
    avail = available_memory() if available is None else available
    if needed > avail:
        raise MeshTooLargeError(path, needed, avail, what)


def check_mesh_file(path) -> str:
    """What :func:`load_mesh` checks before reading: a mesh extension, a file that exists and
    is not empty, and one that fits in memory. Returns the extension (lower case).

    Raises:
        MissingFileError, FileFormatError, MeshTooLargeError: as :func:`load_mesh`.
    """
    path = Path(path)
    if path.is_dir():
        raise FileFormatError(path, "is a folder, not a mesh file")
    if not path.is_file():                  # first: a mistyped path is more likely than an unknown format
        raise MissingFileError(path, "mesh file")
    ext = mesh_suffix(path)
    if ext not in MESH_EXTENSIONS:
        raise FileFormatError(path, f"unknown extension {ext!r}; expected one of {', '.join(MESH_EXTENSIONS)} "
                                    f"(or one of them {GZIP_SUFFIX}-compressed)")
    if path.stat().st_size == 0:
        raise FileFormatError(path, "file is empty")
    if _gzipped_name(path) and not _is_gzip(path):
        raise FileFormatError(path, f"named {GZIP_SUFFIX} but not gzip-compressed (rename it to {path.stem})")
    check_mesh_fits_in_memory(path)
    return ext


def _is_gzip(path: Path) -> bool:
    """Whether the file begins with gzip's magic bytes."""
    try:
        with open(path, "rb") as f:
            return f.read(2) == b"\x1f\x8b"
    except OSError:
        return False


def load_mesh(path, dtype: torch.dtype = torch.float32) -> Mesh:
    """Read a triangle mesh, keeping the file's vertex order (an STL, which stores every
    triangle's corners apart, has its coincident corners merged: :func:`merge_coincident_vertices`).

    Args:
        path: ``.obj``, ``.ply``, ``.stl``, ``.off``, VRML ``.wrl`` file (every shape in it,
            transforms applied, polygons cut into triangles), or a range image: FRGC ``.abs``
            (:func:`_read_abs`) or Bosphorus ``.bnt`` (:func:`_read_bnt`); any of them may be
            gzip-compressed, named ``<name>.<extension>.gz`` (FRGC's ``.abs.gz``).
        dtype: floating dtype of the vertices.

    Returns:
        :class:`Mesh` with ``(N, 3)`` vertices and ``(F, 3)`` faces. A file of vertices alone (a
        point cloud) gives a mesh without faces: :func:`~torchmorph.fit.fit_scan` fits it;
        cleaning and correspondence need triangles and say so.

    Raises:
        MissingFileError: the file does not exist.
        FileFormatError: unknown extension, unreadable/corrupt or empty file, NaN/inf
            coordinates or face indices out of range (the message names the file).
        MeshTooLargeError: the file would not fit in the available memory (checked before
            anything is read beyond the header).
    """
    path = Path(path)
    ext = check_mesh_file(path)
    vertices, faces = _read_gzipped(path, ext) if _compressed(path, ext) else _read(path, ext)
    bad = ~np.isfinite(vertices).all(axis=-1) if vertices.ndim == 2 else np.zeros(0, dtype=bool)
    if bad.any():
        first, n = int(np.argmax(bad)), int(bad.sum())
        raise FileFormatError(path, f"{n} of its {len(vertices)} vertices {'has' if n == 1 else 'have'} NaN/inf "
                                    f"coordinates, the first vertex {first}: {vertices[first].tolist()}")
    try:
        return Mesh(torch.from_numpy(vertices).to(dtype), torch.from_numpy(faces.reshape(-1, 3)))
    except TorchmorphError as e:
        raise FileFormatError(path, str(e)) from e


def _read(path: Path, ext: str) -> tuple:
    return _READERS[ext](path) if ext in _READERS else _read_trimesh(path, ext)


#: Bytes decompressed at a time from a ``.gz`` mesh file.
GZIP_CHUNK = 1 << 22
#: Format names in messages, where the extension is not one.
_FORMAT_NAMES = {".wrl": "VRML", ".abs": "FRGC .abs", ".bnt": "Bosphorus .bnt"}


def _size_text(n: int) -> str:
    """``n`` bytes as whole MiB, or KiB below one MiB."""
    return f"{n / 2**20:,.0f} MiB" if n >= 2**20 else f"{n / 2**10:,.0f} KiB"


def _read_gzipped(path: Path, ext: str) -> tuple:
    """``(vertices, faces)`` of a gzip-compressed mesh file: decompressed into a temporary
    file (the system's temporary folder), read as ``ext``, removed. Errors name ``path``. The
    decompression stops with a :class:`MeshTooLargeError` once the content outgrows what the
    available memory could load (the trailer's size, which the memory check used, is modulo
    4 GiB and may lie; a PLY or OFF, whose header counts were checked, may not outgrow the
    memory itself). A temporary folder without room is an ``OSError`` saying to set ``TMPDIR``."""
    import gzip
    import tempfile
    import zlib

    per_byte = 1.0 if ext in LOAD_BYTES_PER_ELEMENT else _bytes_per_file_byte(ext)
    limit = available_memory() / per_byte
    with tempfile.TemporaryDirectory(prefix="torchmorph-") as d:
        plain = Path(d) / f"scan{ext}"
        written = 0
        with gzip.open(path, "rb") as src, open(plain, "wb") as dst:
            while True:
                try:
                    chunk = src.read(GZIP_CHUNK)
                except (OSError, EOFError, zlib.error) as e:        # a cut or damaged gzip stream
                    name = _FORMAT_NAMES.get(ext, ext[1:].upper())
                    raise FileFormatError(path, f"cannot read as gzip-compressed {name} (cannot decompress: "
                                                f"{type(e).__name__}: {e})") from e
                if not chunk:
                    break
                written += len(chunk)
                if written > limit:
                    raise MeshTooLargeError(path, int(written * per_byte), available_memory(),
                                            f"more than {_size_text(written)} of {ext[1:].upper()} (decompressed)")
                try:
                    dst.write(chunk)
                except OSError as e:
                    raise OSError(e.errno, f"{path}: cannot decompress into the temporary folder {d} ({e.strerror}); "
                                           f"set TMPDIR to a folder with room") from e
        if written == 0:
            raise FileFormatError(path, "file is empty (decompressed)")
        try:
            return _read(plain, ext)
        except FileFormatError as e:
            raise FileFormatError(path, e.problem.replace(str(plain), str(path))) from e


def _read_trimesh(path: Path, ext: str) -> tuple:
    """``(vertices, faces)`` of an OBJ, PLY, STL or OFF file, through trimesh, in the file's
    vertex order (an STL's coincident corners merged; a file without faces: its points)."""
    import trimesh

    try:
        loaded = trimesh.load(str(path), file_type=ext[1:], process=False, maintain_order=True,
                              force="mesh", skip_materials=True)
    except Exception as e:  # trimesh raises many types on corrupt input
        why = f"missing element or property {e}" if isinstance(e, KeyError) else f"{type(e).__name__}: {e}"
        raise FileFormatError(path, f"cannot parse as {ext[1:].upper()} ({why})") from e
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64)
    if vertices.size == 0:                  # no faces: trimesh's mesh drops every vertex; a point cloud?
        vertices, faces = _point_cloud(path, ext), np.zeros((0, 3), dtype=np.int64)
    if ext == ".stl":           # a triangle soup: each face's corners stored apart
        del loaded
        vertices, faces = merge_coincident_vertices(vertices, faces.reshape(-1, 3))
    return vertices, faces


def grid_faces(valid: np.ndarray, depth: np.ndarray, jump: np.ndarray, wrap: bool = False) -> np.ndarray:
    """Triangles of a range grid: two per quad of ``valid (H, W)`` pixels whose corners differ by
    at most ``jump`` (``(H, W)`` or a number) in ``depth (H, W)``, indexing the valid pixels in
    row-major order; ``wrap`` joins the last column to the first (a turntable's full circle).
    Wound toward the scanner for a grid whose rows run down and columns across it, seen from
    where the depth is smallest."""
    H, W = valid.shape
    jump = np.broadcast_to(np.asarray(jump, dtype=np.float64), valid.shape)
    idx = np.full(valid.shape, -1, dtype=np.int64)
    idx[valid] = np.arange(valid.sum())
    jn = (np.arange(W) + 1) % W
    if not wrap:
        jn = jn[:-1]
    jj = np.arange(len(jn))
    a, b = idx[:-1][:, jj], idx[:-1][:, jn]           # row i: (i, j), (i, j+1)
    c, d = idx[1:][:, jj], idx[1:][:, jn]             # row i+1
    ra, rb, rc, rd = depth[:-1][:, jj], depth[:-1][:, jn], depth[1:][:, jj], depth[1:][:, jn]
    lim = jump[:-1][:, jj]
    faces = []
    for (p, q, r), (rp, rq, rr) in (((a, c, b), (ra, rc, rb)), ((b, c, d), (rb, rc, rd))):
        ok = (p >= 0) & (q >= 0) & (r >= 0)
        spread = np.maximum(np.maximum(rp, rq), rr) - np.minimum(np.minimum(rp, rq), rr)
        ok &= spread <= lim
        faces.append(np.stack([p[ok], r[ok], q[ok]], 1))
    return np.concatenate(faces)


def _read_wrl(path: Path) -> tuple:
    """``(vertices, faces)`` of a plain VRML 2.0 file, through MeshLab's reader
    (:mod:`torchmorph._meshlab`; VRML 1.0, which it does not read, is refused saying so). A
    gzip-compressed one comes here decompressed (:func:`_read_gzipped`)."""
    from .. import _meshlab

    try:
        with open(path, "rb") as f:
            head = f.readline(64)
        if head.upper().startswith(b"#VRML V1"):
            raise FileFormatError(path, "a VRML 1.0 file: only VRML 2.0 (VRML97, '#VRML V2.0 utf8') is read; convert "
                                        "it to VRML 2.0 or PLY first (e.g. in a 3-D viewer that reads VRML 1.0)")
        vertices, faces = _meshlab.read_mesh(str(path))
    except OSError as e:
        raise FileFormatError(path, f"cannot read as VRML ({type(e).__name__}: {e})") from e
    except ValueError as e:
        raise FileFormatError(path, f"cannot parse as VRML ({e})") from e
    if len(vertices) == 0:
        raise FileFormatError(path, "mesh has no vertices")
    return vertices, faces


def _read_abs(path: Path) -> tuple:
    """``(vertices (N, 3) float64, faces (F, 3))`` of an FRGC ``.abs`` range image: the lines
    ``<R> rows``, ``<C> columns``, ``pixels (flag X Y Z):``, then ``R x C`` flags, X, Y and Z
    values (row by row from the top; flag 0, or X = -999999, where the scanner saw nothing). The
    valid pixels, in that order, are the vertices; the grid's quads, but those that span a depth
    step (:data:`ABS_DEPTH_JUMP`), are the faces, wound so that they face the sensor at the
    origin (FRGC's frame: the Minolta Vivid's, in mm)."""
    try:
        *head, body = path.read_bytes().split(b"\n", 3)
        R, C = int(head[0].split()[0]), int(head[1].split()[0])
    except (ValueError, IndexError) as e:
        raise FileFormatError(path, "not an FRGC .abs range image (expected the lines '<R> rows', '<C> columns', "
                                    "'pixels (flag X Y Z):' and the values)") from e
    if not (b"row" in head[0].lower() and b"col" in head[1].lower()) or R < 2 or C < 2:
        raise FileFormatError(path, f"not an FRGC .abs range image (its first lines: {head[0][:40]!r}, "
                                    f"{head[1][:40]!r})")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")      # older numpy warns where newer raises: stopped short
            values = np.fromstring(body, dtype=np.float64, sep=" ") if body.strip() else np.zeros(0)
    except (ValueError, DeprecationWarning) as e:
        raise FileFormatError(path, f"cannot parse as an FRGC .abs range image (a value that is not a number: "
                                    f"{e})") from e
    if values.size != 4 * R * C:
        raise FileFormatError(path, f"holds {values.size:,} values after its header, not the 4 x {R} x {C} = "
                                    f"{4 * R * C:,} of flags, X, Y and Z (truncated or not an .abs)")
    flag, xyz = values[:R * C].reshape(R, C), values[R * C:].reshape(3, R, C)
    valid = (flag != 0) & (xyz[0] != ABS_INVALID) & np.isfinite(xyz).all(0)
    if not valid.any():
        raise FileFormatError(path, "mesh has no vertices (no pixel of the range image holds a point)")
    return _range_image_mesh(xyz, valid, toward=np.zeros(3))


def _range_image_mesh(xyz: np.ndarray, valid: np.ndarray, toward=None) -> tuple:
    """``(vertices, faces)`` of a range image, ``xyz (3, R, C)`` where ``valid (R, C)``: the valid
    pixels row by row, and the grid's triangles (:func:`grid_faces`) but across depth (z) steps of
    over :data:`ABS_DEPTH_JUMP` times the median spacing of neighbouring pixels; wound to face the
    point ``toward`` (the sensor), or +z where None."""
    vertices = xyz[:, valid].T.copy()
    step = np.concatenate([np.linalg.norm(xyz[:, :, 1:] - xyz[:, :, :-1], axis=0)[valid[:, 1:] & valid[:, :-1]],
                           np.linalg.norm(xyz[:, 1:] - xyz[:, :-1], axis=0)[valid[1:] & valid[:-1]]])
    spacing = float(np.median(step)) if step.size else 0.0
    faces = grid_faces(valid, np.where(valid, xyz[2], 0.0), ABS_DEPTH_JUMP * spacing)
    if len(faces):
        tri = vertices[faces]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        view = (np.asarray(toward, dtype=np.float64) - tri.mean(1)) if toward is not None else np.array([0.0, 0, 1])
        if float(np.einsum("ij,ij->", normal, np.broadcast_to(view, normal.shape))) < 0:
            faces = faces[:, ::-1].copy()
    return vertices, faces.astype(np.int64)


#: A Bosphorus ``.bnt``'s points must follow its grid this closely: the correlation of each
#: point's normalised image coordinates (u, v) with its column and row, for the order read.
BNT_GRID_CORRELATION = 0.99


def _read_bnt(path: Path) -> tuple:
    """``(vertices, faces)`` of a Bosphorus database ``.bnt`` range image (little-endian, as its
    authors' reader ``read_bntfile`` reads it): ``uint16`` rows and columns, the ``float64`` depth
    ``zmin`` that marks background, a ``uint16``-counted image file name, a ``uint32`` count
    ``5 x rows x columns``, then as many ``float64``: all x, all y, all z, all u, all v. The
    points with z above ``zmin`` are the vertices, in the file's order; the grid is row by row,
    checked against each point's normalised image coordinates (u, v), else column by column,
    else an error; triangles as for ``.abs`` (:func:`_range_image_mesh`), facing +z (the viewer:
    background is the least z)."""
    import struct

    raw = path.read_bytes()
    try:
        R, C, zmin, n_name = struct.unpack_from("<HHdH", raw, 0)
        at = 14 + n_name
        (count,) = struct.unpack_from("<I", raw, at)
    except struct.error as e:
        raise FileFormatError(path, f"not a Bosphorus .bnt range image (its header is cut short: {e})") from e
    N, at = R * C, at + 4
    if count != 5 * N or N < 4 or len(raw) < at + 8 * count:
        raise FileFormatError(path, f"not a Bosphorus .bnt range image, or truncated: a {R} x {C} grid needs "
                                    f"{5 * N:,} values, its header counts {count:,} and the file holds "
                                    f"{max(len(raw) - at, 0) // 8:,}")
    x, y, z, u, v = np.frombuffer(raw, dtype="<f8", count=count, offset=at).reshape(5, N)
    valid = (z != zmin) & np.isfinite(z) & np.isfinite(x) & np.isfinite(y)
    if not valid.any():
        raise FileFormatError(path, "mesh has no vertices (every point is background, z = zmin)")
    k = np.nonzero(valid)[0]
    for order, (row, col) in (("row by row", (k // C, k % C)), ("column by column", (k % R, k // R))):
        if _follows(u[k], col) and _follows(v[k], row):
            grid = np.zeros((R, C), dtype=bool)
            xyz = np.zeros((3, R, C))
            grid[row, col] = True
            xyz[:, row, col] = np.stack([x[k], y[k], z[k]])
            return _range_image_mesh(xyz, grid)
    raise FileFormatError(path, f"its points follow neither a row-by-row nor a column-by-column {R} x {C} grid "
                                f"(checked by their image coordinates u, v): not a .bnt layout this reader knows")


def _follows(coord: np.ndarray, index: np.ndarray) -> bool:
    """Whether ``coord`` rises or falls with ``index`` (|correlation| of at least
    :data:`BNT_GRID_CORRELATION`; a constant index, one row or column, says nothing against it)."""
    if np.ptp(index) == 0:
        return True
    if np.ptp(coord) == 0:
        return False
    return abs(float(np.corrcoef(coord, index)[0, 1])) >= BNT_GRID_CORRELATION


#: The formats read here rather than by trimesh.
_READERS = {".abs": _read_abs, ".wrl": _read_wrl, ".bnt": _read_bnt}


def _point_cloud(path: Path, ext: str) -> np.ndarray:
    """The vertices of a file without faces (a point cloud), or an error that it has none."""
    import trimesh

    try:
        cloud = trimesh.load(str(path), file_type=ext[1:], process=False, skip_materials=True)
    except Exception:                       # readable as a mesh but not as anything else: empty
        cloud = None
    vertices = np.asarray(getattr(cloud, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    if vertices.size == 0:
        raise FileFormatError(path, "mesh has no vertices")
    return vertices


def _mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser (a bijection of uint64 that spreads every input bit)."""
    with np.errstate(over="ignore"):
        z = x + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def merge_coincident_vertices(vertices: np.ndarray, faces: np.ndarray) -> tuple:
    """Vertices with bit-identical coordinates merged into one, in order of first appearance,
    and ``faces`` renumbered: a triangle soup (STL) becomes a connected mesh, whose shared
    edges and vertex normals correspondence and cleaning rely on.

    Rows are grouped by a 64-bit hash of their coordinates' bits, sorted; the grouping is then
    verified exactly (a hash collision falls back to grouping the raw bytes). 3.45M corners of
    a 1.15M-face scan: 0.7-0.9 s (trimesh's reading: 0.8-1.05 s).
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    if v.shape[0] == 0:
        return v, faces
    bits = v.view(np.uint64)
    key = _mix64(_mix64(_mix64(bits[:, 0]) ^ bits[:, 1]) ^ bits[:, 2])
    sk, order = torch.sort(torch.from_numpy(key.view(np.int64)), stable=True)
    start = torch.ones(sk.shape[0], dtype=torch.bool)
    start[1:] = sk[1:] != sk[:-1]
    inv = torch.empty_like(order)
    inv[order] = torch.cumsum(start.to(torch.int64), 0) - 1           # group of each row
    first = order[start]                                               # its first row (stable sort)
    tv, rep = torch.from_numpy(v), first[inv]
    if not all(bool((tv[:, c][rep] == tv[:, c]).all()) for c in range(3)):   # a hash collision (or NaN)
        _, first_np, inv_np = np.unique(v.view(np.dtype((np.void, 24))).reshape(-1), return_index=True,
                                        return_inverse=True)
        first, inv = torch.from_numpy(first_np), torch.from_numpy(inv_np.reshape(-1))
    by_appearance = torch.argsort(first)
    rank = torch.empty_like(by_appearance)
    rank[by_appearance] = torch.arange(by_appearance.shape[0])
    return v[first[by_appearance].numpy()], rank[inv].numpy()[faces]


def heat_colors(values) -> np.ndarray:
    """RGBA ``(N, 4)`` uint8 vertex colours of ``values`` ``(N,)`` (>= 0): blue at 0, red at the
    largest (all blue where every value is 0), for :func:`save_mesh`."""
    v = np.asarray(values.detach().cpu() if isinstance(values, torch.Tensor) else values, dtype=np.float64)
    heat = v / max(float(v.max()) if v.size else 0.0, 1e-12)
    return np.stack([255 * heat, np.full_like(heat, 64), 255 * (1 - heat), np.full_like(heat, 255)], 1).astype(np.uint8)


def save_mesh(path, mesh: Mesh, *, binary: bool = True, vertex_colors=None) -> None:
    """Write ``mesh`` atomically; the format follows the extension.

    Args:
        path: ``.obj``, ``.ply``, ``.stl`` or ``.off`` (:data:`MESH_WRITE_EXTENSIONS`).
        mesh: the mesh.
        binary: PLY/STL encoding (ascii when False).
        vertex_colors: optional ``(N, 3|4)`` uint8 colours (PLY/OFF/OBJ).

    Raises:
        FileFormatError: unknown extension or a writer failure.
    """
    import trimesh

    path = Path(path)
    ext = _extension(path, MESH_WRITE_EXTENSIONS)
    tm = trimesh.Trimesh(mesh.vertices.detach().cpu().double().numpy(),
                         mesh.faces.detach().cpu().numpy(), process=False)
    if vertex_colors is not None:
        tm.visual.vertex_colors = np.asarray(vertex_colors)
    kwargs = {}
    if ext == ".ply":
        kwargs["encoding"] = "binary" if binary else "ascii"
    elif ext == ".obj":
        kwargs.update(include_normals=False, include_texture=False)
    try:
        data = tm.export(file_type=ext[1:], **kwargs)
    except Exception as e:
        raise FileFormatError(path, f"cannot write ({type(e).__name__}: {e})") from e
    with atomic_path(path) as tmp:
        mode = "wb" if isinstance(data, (bytes, bytearray)) else "w"
        with open(tmp, mode) as f:
            f.write(data)
