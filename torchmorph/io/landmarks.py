"""Landmark files: .npy, .txt/.csv, .json, MeshLab PickPoints .pp, menpo .ljson, 3D Slicer
markups (.fcsv, .mrk.json), Bosphorus .lm3, BU-3DFE .bnd.

Formats and what each holds:

* ``.npy``: ``(L, 3)`` float positions, or ``(L,)`` integer vertex ids.
* ``.txt`` / ``.csv``: one landmark a line, ``x y z`` or ``name x y z`` (whitespace or comma
  separated; ``#`` comments and blank lines are skipped), or one integer vertex id a line.
* ``.json``: ``{name: [x, y, z]}``, ``{name: vertex_id}``, ``[[x, y, z], ...]`` or ``[id, ...]``.
* ``.pp``: MeshLab PickPoints XML (``<point x= y= z= name=/>``); points marked
  ``active="0"`` (unticked: not placed on this mesh) are left out, the others keep their names.
* ``.ljson``: menpo's landmark JSON (``landmarks.points`` and ``labels`` with masks); a
  point in group ``g`` at position ``k`` of its mask is named ``g_k``; points written as
  null (missing, e.g. occluded) are left out where the labels name the rest.
* ``.fcsv``: 3D Slicer's markups CSV (``# Markups fiducial file version = ...`` and columns
  ``id,x,y,z,...,label,...``; an unversioned Slicer 3 file is ``label,x,y,z,...``); the labels
  are the names (all empty: unnamed).
* ``.lm3``: the Bosphorus database's 3-D landmarks (read only): header lines, then ``<N>
  landmarks:``, then N pairs of lines, a name (``Nose tip``) and its ``x y z``. A scan's file
  holds the landmarks visible on it, so N and the names vary; they are matched by name. Read as
  the layout that public parsers of the database's files assume (no Bosphorus file is here).
* ``.bnd``: the BU-3DFE database's landmarks (read only): one a line, ``index x y z``
  (whitespace or tab separated; the index, the point's vertex in the scan's VRML file, is not
  used: the positions are), unnamed, so matched by order (83 in BU-3DFE's scheme). Read as the
  layout that public parsers of the database's files assume (no BU-3DFE file is here).
* ``.mrk.json``: 3D Slicer's markups JSON: the control points of its point lists (type
  ``Fiducial`` or ``PointList``), named by label; points not placed (``positionStatus``
  ``missing`` or ``undefined``, skipped while placing) are left out where the labels name the
  rest. Any other ``.json`` is read as above.

Slicer's markups are read in the frame of the mesh file they were placed on. Slicer reads a
plain mesh file (PLY, OBJ, STL without a ``SPACE=`` header) as LPS since version 4.11 and as
RAS before, and writes markups in the coordinate system their file states (LPS by default
since 4.11, RAS before): positions are taken as written where the two agree, the defaults, and
with x and y negated where the file states the other (an ``.fcsv`` of Slicer 4.11 on, or any
``.mrk.json``, saved as RAS; an ``.fcsv`` of Slicer 4.10 or before saved as LPS). Written files
state LPS and Slicer 4.11, so Slicer shows them on their mesh file.

Vertex-id landmarks need the ``mesh`` they index into.
"""
from __future__ import annotations

import json
import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Callable, Union

import numpy as np
import torch

from ..errors import FileFormatError, MissingFileError, TorchmorphError
from ..structures import Landmarks, Mesh
from ._atomic import atomic_path, atomic_write_text

LANDMARK_EXTENSIONS = (".npy", ".txt", ".csv", ".json", ".pp", ".ljson", ".fcsv", ".mrk.json", ".lm3", ".bnd")
#: What :func:`save_landmarks` writes (the databases' ``.lm3`` and ``.bnd`` are read only).
LANDMARK_WRITE_EXTENSIONS = tuple(e for e in LANDMARK_EXTENSIONS if e not in (".lm3", ".bnd"))
#: The columns of a Slicer ``.fcsv`` (version 4.11 on), as Slicer writes and reads them.
FCSV_COLUMNS = ("id", "x", "y", "z", "ow", "ox", "oy", "oz", "vis", "sel", "lock", "label", "desc", "associatedNodeID")
_NUM = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^[-+]?(nan|inf|infinity)$", re.I)


def _is_number(tok: str) -> bool:
    return bool(_NUM.match(tok))


def _read_text(path: Path):
    """Parse .txt/.csv into (points or ids, names)."""
    rows, names, ids = [], [], []
    for lineno, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        toks = [t for t in re.split(r"[,\s;]+", line) if t]
        if lineno == 1 and not any(_is_number(t) for t in toks):
            continue  # header row
        if len(toks) == 1 and re.fullmatch(r"[+]?\d+", toks[0]):
            ids.append(int(toks[0]))
            continue
        if len(toks) == 3 and all(_is_number(t) for t in toks):
            names.append(None)
        elif len(toks) == 4 and all(_is_number(t) for t in toks[1:]):
            names.append(toks[0])
            toks = toks[1:]
        else:
            words = [t for t in (toks[1:] if len(toks) == 4 else toks) if not _is_number(t)]
            what = f"{len(toks)} column(s)" + (f", not a number: {words[0]!r}" if words and len(toks) in (3, 4) else "")
            raise FileFormatError(path, f"line {lineno}: expected 'x y z' or 'name x y z' "
                                        f"(3 or 4 columns), got {raw.strip()!r} ({what})")
        rows.append([float(t) for t in toks])
    if ids and rows:
        raise FileFormatError(path, "mixes vertex ids (1 column) and coordinates (3-4 columns)")
    if ids:
        return None, np.asarray(ids, dtype=np.int64), None
    if any(n is None for n in names) and any(n is not None for n in names):
        raise FileFormatError(path, "some lines have a name column and some do not")
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3), None, (None if not names or names[0] is None else names)


def _unique_keys(path: Path):
    """A ``json`` object hook that refuses a name given twice (``json`` keeps the last silently)."""
    def hook(pairs):
        keys = [k for k, _ in pairs]
        repeated = sorted({k for k in keys if keys.count(k) > 1})
        if repeated:
            raise FileFormatError(path, f"landmark names must be unique, repeated: {repeated}")
        return dict(pairs)
    return hook


def _read_json(path: Path):
    data = json.loads(path.read_text(encoding="utf-8"), object_pairs_hook=_unique_keys(path))
    if isinstance(data, dict) and isinstance(data.get("markups"), list):
        return _read_slicer_json(path, data)
    if isinstance(data, dict):
        names = list(data.keys())
        vals = list(data.values())
    elif isinstance(data, list):
        names, vals = None, data
    else:
        raise FileFormatError(path, f"expected a JSON object or list, got {type(data).__name__}")
    if vals and all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
        return None, np.asarray(vals, dtype=np.int64), names
    for i, v in enumerate(vals):
        if not isinstance(v, (list, tuple)) or len(v) != 3:
            label = names[i] if names else i
            got = repr(v)
            got = got if len(got) <= 60 else got[:57] + "..."
            raise FileFormatError(path, f"landmark {label!r}: expected [x, y, z] (3 numbers), got {got}")
    return np.asarray(vals, dtype=np.float64).reshape(-1, 3), None, names


def _read_pp(path: Path):
    root = ET.parse(str(path)).getroot()
    pts, names, inactive = [], [], []
    for i, p in enumerate(root.iter("point")):
        name = p.attrib.get("name", str(i))
        if p.attrib.get("active", "1").strip() == "0":         # unticked in MeshLab: not placed on this mesh
            inactive.append(name)
            continue
        try:
            pts.append([float(p.attrib[k]) for k in ("x", "y", "z")])
        except KeyError as e:
            raise FileFormatError(path, f"<point> number {i} lacks attribute {e}") from None
        names.append(name)
    if inactive and not pts:
        raise FileFormatError(path, f"all {len(inactive)} points are inactive (active=\"0\"): none was placed")
    return np.asarray(pts, dtype=np.float64).reshape(-1, 3), None, names


def _read_ljson(path: Path):
    data = json.loads(path.read_text(encoding="utf-8"))
    try:
        pts = data["landmarks"]["points"]
    except (KeyError, TypeError):
        raise FileFormatError(path, "not a menpo .ljson file (no landmarks.points)") from None
    pts = [[math.nan if c is None else c for c in p] for p in pts]  # menpo writes null for missing
    for i, p in enumerate(pts):
        if len(p) != 3:
            raise FileFormatError(path, f"point {i}: expected 3 coordinates, got {len(p)}")
    names: list = [None] * len(pts)
    labels = data.get("labels", [])
    if not isinstance(labels, list) or not all(isinstance(lab, dict) and isinstance(lab.get("mask", []), list)
                                               for lab in labels):
        raise FileFormatError(path, "labels must be a list of objects ({\"label\": ..., \"mask\": [row, ...]})")
    if not (len(labels) == 1 and labels[0].get("label") == "all"):
        for lab in labels:
            for k, idx in enumerate(lab.get("mask", [])):
                if not (isinstance(idx, int) and 0 <= idx < len(pts)):
                    raise FileFormatError(path, f"label {lab.get('label')!r}: mask entry {idx!r} is not a row of "
                                                f"its {len(pts)} points")
                names[idx] = f"{lab['label']}_{k}"
    if any(n is None for n in names):
        names = None
    missing = [i for i, p in enumerate(pts) if any(math.isnan(c) for c in p)]
    if missing and names is not None:                     # named: the others stand alone, matched by name
        if len(missing) == len(pts):
            raise FileFormatError(path, f"all {len(pts)} points are null (missing)")
        keep = [i for i in range(len(pts)) if i not in set(missing)]
        pts, names = [pts[i] for i in keep], [names[i] for i in keep]
    elif missing:
        raise FileFormatError(path, f"{len(missing)} point(s) are null (missing), the first row {missing[0]}, and "
                                    f"the file's labels do not name the rows (one label 'all'), so the others "
                                    f"cannot be matched by name; give the points labels, or all the points")
    return np.asarray(pts, dtype=np.float64).reshape(-1, 3), None, names


def _slicer_names(path: Path, labels: list, rows: list, skipped: list):
    """``(points, None, names)`` of a Slicer file's placed points and their labels: names where
    every label is set, unnamed where none is; ``skipped``, the labels of points not placed, only
    where the others are named (else they could not be matched)."""
    if any(labels) and not all(labels):
        first = labels.index("")
        raise FileFormatError(path, f"some points have a label and some do not (the first unlabelled: row {first}); "
                                    f"label all of them, or none")
    if skipped and not rows:
        raise FileFormatError(path, f"none of its {len(skipped)} points is placed (positionStatus missing or "
                                    f"undefined)")
    if skipped and not all(labels):
        raise FileFormatError(path, f"{len(skipped)} point(s) are not placed and the points have no labels, so the "
                                    f"others cannot be matched by name; label the points, or place all of them")
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3), None, (labels if all(labels) and labels else None)


def _read_fcsv(path: Path):
    """3D Slicer's markups CSV (see the module docstring)."""
    import csv

    versioned, system, rows, labels = None, None, [], []
    for lineno, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = raw.strip()
        if line.startswith("#"):
            m = re.match(r"#\s*(Markups fiducial file version|CoordinateSystem)\s*=\s*(.*)", line, re.I)
            if m and m.group(1).lower().startswith("markups"):
                versioned = m.group(2).strip()
            elif m:
                system = m.group(2).strip()
            continue
        if not line:
            continue
        fields = next(csv.reader([line]))
        at, label_at = (1, 11) if versioned else (1, 0)      # Slicer 3: label,x,y,z,sel,vis
        try:
            rows.append([float(fields[at + k]) for k in range(3)])
        except (IndexError, ValueError):
            raise FileFormatError(path, f"line {lineno}: expected x, y, z in columns {at + 1}-{at + 3} "
                                        f"({', '.join(FCSV_COLUMNS) if versioned else 'label,x,y,z,sel,vis'}), "
                                        f"got {raw.strip()!r}") from None
        labels.append(fields[label_at].strip() if len(fields) > label_at else "")
    meshes_in = "LPS" if versioned and _version_at_least(versioned, (4, 11)) else "RAS"
    return _slicer_names(path, labels, _slicer_frame(path, rows, system, meshes_in), [])


def _read_lm3(path: Path):
    """A Bosphorus ``.lm3`` (see the module docstring): ``(points, None, names)``."""
    lines = path.read_text(encoding="latin-1").splitlines()
    count = next((k for k, ln in enumerate(lines) if re.fullmatch(r"\s*\d+\s+landmarks?\s*:?\s*", ln, re.I)), None)
    if count is None:
        raise FileFormatError(path, "not a Bosphorus .lm3 landmark file (no line '<N> landmarks:')")
    n = int(lines[count].split()[0])
    body = [(k + 1, ln.strip()) for k, ln in enumerate(lines[count + 1:], count + 1) if ln.strip()]
    if len(body) != 2 * n:
        raise FileFormatError(path, f"says {n} landmarks but holds {len(body)} non-empty lines after it, not "
                                    f"{2 * n} (a name line and an 'x y z' line each)")
    pts, names = [], []
    for (_, name), (lineno, xyz) in zip(body[0::2], body[1::2]):
        toks = xyz.split()
        if len(toks) != 3 or not all(_is_number(t) for t in toks):
            raise FileFormatError(path, f"line {lineno}: expected the 'x y z' of {name!r}, got {xyz!r}")
        pts.append([float(t) for t in toks])
        names.append(name)
    return np.asarray(pts, dtype=np.float64).reshape(-1, 3), None, names


def _read_bnd(path: Path):
    """A BU-3DFE ``.bnd`` (see the module docstring): ``(points, None, None)``."""
    pts = []
    for lineno, raw in enumerate(path.read_text(encoding="latin-1").splitlines(), 1):
        toks = raw.split()
        if not toks:
            continue
        if len(toks) != 4 or not all(_is_number(t) for t in toks):     # (the index: any number, unused)
            raise FileFormatError(path, f"line {lineno}: expected 'index x y z' (a BU-3DFE .bnd), got {raw.strip()[:60]!r}")
        pts.append([float(t) for t in toks[1:]])
    return np.asarray(pts, dtype=np.float64).reshape(-1, 3), None, None


def _version_at_least(text: str, least: tuple) -> bool:
    """Whether version ``text`` (``"4.10.2"``, ``"5.6"``) is at least ``least``."""
    nums = [int(n) for n in re.findall(r"\d+", text)[:2]]
    return tuple(nums) >= least


def _slicer_frame(path: Path, rows: list, system, meshes_in: str) -> list:
    """Slicer positions ``rows``, written in coordinate system ``system`` (``LPS`` / ``RAS``,
    ``1`` / ``0``; None: not stated, taken as the meshes'), in the frame Slicer reads plain mesh
    files in, ``meshes_in`` (see the module docstring)."""
    if system is None:
        return rows
    named = {"0": "RAS", "1": "LPS"}.get(str(system).strip(), str(system).strip().upper())
    if named not in ("LPS", "RAS"):
        raise FileFormatError(path, f"unknown coordinate system {system!r} (Slicer writes LPS or RAS)")
    return rows if named == meshes_in else [[-x, -y, z] for x, y, z in rows]


def _read_slicer_json(path: Path, data: dict):
    """3D Slicer's markups JSON (see the module docstring)."""
    lists = [m for m in data["markups"] if isinstance(m, dict) and m.get("type") in ("Fiducial", "PointList")]
    if not lists:
        types = sorted({str(m.get("type")) for m in data["markups"] if isinstance(m, dict)})
        raise FileFormatError(path, f"a 3D Slicer markups file without a point list (its markups: {types or 'none'}); "
                                    f"landmarks are read from point lists (type Fiducial)")
    rows, labels, skipped = [], [], []
    for m in lists:
        first, points = len(rows), m.get("controlPoints") or []
        if not isinstance(points, list) or not all(isinstance(cp, dict) for cp in points):
            raise FileFormatError(path, "a point list's controlPoints must be a list of objects "
                                        "({\"label\": ..., \"position\": [x, y, z]})")
        for i, cp in enumerate(points):
            label = str(cp.get("label") or "").strip()
            if cp.get("positionStatus", "defined") != "defined":
                skipped.append(label or str(i))
                continue
            pos = cp.get("position")
            if not (isinstance(pos, list) and len(pos) == 3 and all(isinstance(c, (int, float)) and
                                                                    not isinstance(c, bool) for c in pos)):
                got = repr(pos)
                raise FileFormatError(path, f"control point {label or i!r}: expected a position [x, y, z] (3 "
                                            f"numbers), got {got if len(got) <= 60 else got[:57] + '...'}")
            rows.append([float(c) for c in pos])
            labels.append(label)
        rows[first:] = _slicer_frame(path, rows[first:], m.get("coordinateSystem"), "LPS")   # Slicer 4.11 on
    return _slicer_names(path, labels, rows, skipped)


_READERS = {".npy": None, ".txt": _read_text, ".csv": _read_text, ".json": _read_json,
            ".pp": _read_pp, ".ljson": _read_ljson, ".fcsv": _read_fcsv, ".lm3": _read_lm3,
            ".bnd": _read_bnd}


def load_landmarks(path, mesh: Union[None, Mesh, Callable[[], Mesh]] = None,
                   dtype: torch.dtype = torch.float32) -> Landmarks:
    """Read landmarks (positions, or vertex ids into ``mesh``).

    Args:
        path: a file with one of :data:`LANDMARK_EXTENSIONS`.
        mesh: the mesh that vertex-id landmarks index into (required for such files), or a
            function of no arguments returning it, called only for such a file.
        dtype: floating dtype of the returned points.

    Returns:
        :class:`Landmarks` with ``points (L, 3)``, ``names`` when the file has them and
        ``vertex_ids (L,)`` when it stores ids.

    Raises:
        MissingFileError: no such file.
        FileFormatError: unknown extension, unparsable content, wrong column count, no
            landmarks, NaN/inf coordinates, vertex ids without a mesh or out of range.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if path.is_dir():
        raise FileFormatError(path, "is a folder, not a landmark file")
    if not path.is_file():                  # first: a mistyped path is more likely than an unknown format
        raise MissingFileError(path, "landmark file")
    if ext not in _READERS:
        raise FileFormatError(path, f"unknown landmark extension {ext!r}; expected one of "
                                    f"{', '.join(LANDMARK_EXTENSIONS)}")
    try:
        if ext == ".npy":
            arr = np.load(str(path), allow_pickle=False)
            if arr.ndim == 1 and np.issubdtype(arr.dtype, np.integer):
                pts, ids, names = None, arr.astype(np.int64), None
            elif arr.ndim == 2 and arr.shape[1] == 3 and np.issubdtype(arr.dtype, np.number):
                pts, ids, names = arr.astype(np.float64), None, None
            else:
                raise FileFormatError(path, f"expected an (L, 3) float or (L,) integer array, "
                                            f"got shape {arr.shape} dtype {arr.dtype}")
        else:
            pts, ids, names = _READERS[ext](path)
    except FileFormatError:
        raise
    except (ValueError, KeyError, TypeError, AttributeError, IndexError, UnicodeDecodeError, ET.ParseError, OSError,
            EOFError) as e:                     # a structure no reader checks for: still this file's fault
        raise FileFormatError(path, f"cannot parse ({type(e).__name__}: {e})") from e
    n = len(ids) if ids is not None else len(pts)
    if n == 0:
        raise FileFormatError(path, "contains no landmarks")
    if pts is not None and not np.isfinite(pts).all():
        bad = np.nonzero(~np.isfinite(pts).all(1))[0]
        i = int(bad[0])
        label = f"{names[i]!r} (row {i})" if names else f"row {i}"
        raise FileFormatError(path, f"{len(bad)} landmark(s) with NaN/inf coordinates, the first {label}: "
                                    f"{pts[i].tolist()}")
    try:
        if ids is not None:
            if mesh is None:
                raise FileFormatError(path, "holds vertex ids; pass the mesh they index into (mesh=...)")
            lm = Landmarks.from_vertex_ids(mesh() if callable(mesh) else mesh, torch.from_numpy(ids), names)
            return Landmarks(lm.points.to(dtype), lm.names, lm.vertex_ids)
        return Landmarks(torch.from_numpy(pts).to(dtype), names)
    except FileFormatError:
        raise
    except TorchmorphError as e:
        raise FileFormatError(path, str(e)) from e


def save_landmarks(path, landmarks: Landmarks, *, as_vertex_ids: bool = False) -> None:
    """Write landmarks atomically; the format follows the extension.

    Args:
        path: target file (see :data:`LANDMARK_EXTENSIONS`).
        landmarks: what to write.
        as_vertex_ids: write ``landmarks.vertex_ids`` instead of positions (.npy, .txt,
            .csv, .json only). A name ending ``.mrk.json`` is written as 3D Slicer's markups
            JSON, any other ``.json`` as ``{name: [x, y, z]}`` (or a list).

    Raises:
        FileFormatError: unknown extension, or ids requested where there are none.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in _READERS:
        raise FileFormatError(path, f"unknown landmark extension {ext!r}")
    if ext not in LANDMARK_WRITE_EXTENSIONS:
        raise FileFormatError(path, f"{ext} landmark files are read, not written; choose another format "
                                    f"({', '.join(LANDMARK_WRITE_EXTENSIONS)})")
    pts = landmarks.points.detach().cpu().double().numpy()
    names = landmarks.names
    slicer = ext == ".fcsv" or path.name.lower().endswith(".mrk.json")
    if as_vertex_ids:
        if landmarks.vertex_ids is None or ext in (".pp", ".ljson") or slicer:
            raise FileFormatError(path, "vertex ids cannot be written: none stored or format "
                                        "holds positions only")
        ids = landmarks.vertex_ids.cpu().numpy()
    if ext == ".npy":
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.save(f, ids if as_vertex_ids else pts)
        return
    if ext in (".txt", ".csv"):
        sep = "," if ext == ".csv" else " "
        if as_vertex_ids:
            lines = [str(int(i)) for i in ids]
        else:
            lines = [sep.join(([names[i]] if names else []) + [repr(float(c)) for c in p])
                     for i, p in enumerate(pts)]
        atomic_write_text(path, "\n".join(lines) + "\n")
        return
    if slicer:
        atomic_write_text(path, _fcsv_text(pts, names) if ext == ".fcsv" else _slicer_json_text(pts, names))
        return
    if ext == ".json":
        vals = [int(i) for i in ids] if as_vertex_ids else [[float(c) for c in p] for p in pts]
        obj = dict(zip(names, vals)) if names else vals
        atomic_write_text(path, json.dumps(obj, indent=1))
        return
    atomic_write_text(path, _pp_text(pts, names) if ext == ".pp" else _ljson_text(pts, names))


def _pp_text(pts: np.ndarray, names) -> str:
    """MeshLab's PickedPoints XML (unnamed points are named by their row)."""
    root = ET.Element("PickedPoints")
    doc = ET.SubElement(root, "DocumentData")
    ET.SubElement(doc, "DataFileName", name="")
    ET.SubElement(doc, "templateName", name="")
    for i, p in enumerate(pts):
        ET.SubElement(root, "point", x=repr(float(p[0])), y=repr(float(p[1])), z=repr(float(p[2])),
                      active="1", name=names[i] if names else str(i))
    return "<!DOCTYPE PickedPoints>\n" + ET.tostring(root, encoding="unicode")


def _fcsv_text(pts: np.ndarray, names) -> str:
    """Slicer's markups CSV, as Slicer 4.11+ writes it (coordinates as they are, said to be LPS:
    see the module docstring; unnamed points get empty labels)."""
    import csv
    import io

    buf = io.StringIO()
    buf.write("# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n")
    buf.write("# columns = " + ",".join(FCSV_COLUMNS) + "\n")
    w = csv.writer(buf, lineterminator="\n")
    for i, p in enumerate(pts):
        w.writerow([f"{i + 1}", *(repr(float(c)) for c in p), 0, 0, 0, 1, 1, 1, 0, names[i] if names else "", "", ""])
    return buf.getvalue()


def _slicer_json_text(pts: np.ndarray, names) -> str:
    """Slicer's markups JSON: one point list (see :func:`_fcsv_text` for the coordinates)."""
    points = [{"id": str(i + 1), "label": names[i] if names else "", "position": [float(c) for c in p],
               "positionStatus": "defined"} for i, p in enumerate(pts)]
    obj = {"@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/"
                      "Schema/markups-schema-v1.0.3.json#",
           "markups": [{"type": "Fiducial", "coordinateSystem": "LPS", "coordinateUnits": "mm",
                        "controlPoints": points}]}
    return json.dumps(obj, indent=1)


def _ljson_text(pts: np.ndarray, names) -> str:
    """menpo's LJSON (version 2): names ``g_0, g_1, ...`` in order become label ``g``'s mask,
    anything else one label ``"all"``."""
    labels: dict = {}
    if names and all(re.fullmatch(r".+_\d+", n) for n in names):
        for i, n in enumerate(names):
            labels.setdefault(n.rsplit("_", 1)[0], []).append(i)
        ok = all(names[idx] == f"{g}_{k}" for g, m in labels.items() for k, idx in enumerate(m))
        if not ok:
            labels = {}
    if not labels:
        labels = {"all": list(range(len(pts)))}
    obj = {"version": 2, "labels": [{"label": g, "mask": m} for g, m in labels.items()],
           "landmarks": {"points": [[float(c) for c in p] for p in pts], "connectivity": []}}
    return json.dumps(obj, indent=1)
