import json
import re

import numpy as np
import pytest
import torch

from torchmorph import Landmarks, Mesh
from torchmorph.errors import FileFormatError, LandmarkError, MeshError, MissingFileError, ShapeError
from torchmorph.io import load_landmarks, load_mesh, save_landmarks, save_mesh


def _mesh(gen):
    import trimesh

    tm = trimesh.creation.icosphere(subdivisions=2)
    perm = torch.randperm(len(tm.vertices), generator=gen).numpy()     # a non-trivial vertex order
    inv = np.argsort(perm)
    return Mesh(torch.as_tensor(tm.vertices[perm]), torch.as_tensor(inv[tm.faces]))


@pytest.mark.parametrize("ext,binary", [(".obj", True), (".ply", True), (".ply", False), (".off", True)])
def test_mesh_round_trip_keeps_order(tmp_path, gen, ext, binary):
    m = _mesh(gen)
    path = tmp_path / f"m{ext}"
    save_mesh(path, m, binary=binary)
    back = load_mesh(path, dtype=torch.float64)
    assert back.vertices.shape == m.vertices.shape
    assert torch.allclose(back.vertices, m.vertices, atol=1e-6)
    assert torch.equal(back.faces, m.faces)


@pytest.mark.parametrize("collide", [False, True])
def test_stl_is_read_as_a_connected_mesh(tmp_path, gen, monkeypatch, collide):
    """STL stores every triangle's corners apart; they are merged back, in order of first
    appearance, so the sphere is closed again (no boundary edge, each corner shared by its
    faces). ``collide``: every coordinate hashed alike, so the exact fallback does the grouping."""
    import torchmorph.io.meshes as meshes
    from torchmorph.ops import boundary_edges

    if collide:
        monkeypatch.setattr(meshes, "_mix64", lambda x: np.zeros_like(x))
    m = _mesh(gen)
    save_mesh(tmp_path / "m.stl", m)
    back = load_mesh(tmp_path / "m.stl", dtype=torch.float64)
    assert back.num_vertices == m.num_vertices and back.num_faces == m.num_faces
    assert torch.allclose(back.vertices[back.faces], m.vertices[m.faces], atol=1e-6)   # the same triangles
    assert not bool(boundary_edges(back.faces, back.num_vertices)[0].any())
    seen = {}
    for i in back.faces.reshape(-1).tolist():                                           # order of first appearance
        seen.setdefault(i, len(seen))
    assert list(seen) == list(range(back.num_vertices))


def test_trimesh_conversion(gen):
    m = _mesh(gen)
    back = Mesh.from_trimesh(m.to_trimesh(), dtype=torch.float64)
    assert torch.equal(back.vertices, m.vertices) and torch.equal(back.faces, m.faces)
    n = m.vertex_normals()
    assert torch.allclose(n.norm(dim=-1), torch.ones(len(n), dtype=n.dtype))
    # outward on a sphere centred at the origin
    assert bool(((n * m.vertices).sum(-1) > 0.9).all())


def test_save_is_atomic(tmp_path, gen, monkeypatch):
    m = _mesh(gen)
    path = tmp_path / "keep.ply"
    save_mesh(path, m)
    before = path.read_bytes()
    def boom(*a, **k):
        raise OSError("disk full")

    import torchmorph.io._atomic as atomic
    monkeypatch.setattr(atomic.os, "fsync", boom)
    with pytest.raises(OSError):
        save_mesh(path, m.with_vertices(m.vertices * 2))
    assert path.read_bytes() == before                  # the old file is intact
    assert [p.name for p in tmp_path.iterdir()] == ["keep.ply"]   # no temp file left behind


def test_written_files_get_ordinary_permissions(tmp_path, gen, monkeypatch):
    """An atomically written file has a new file's permissions (0o666 less the umask, as open()
    gives), not its private temporary file's 0o600; a file written over keeps its own."""
    import os

    import torchmorph.io._atomic as atomic
    from torchmorph.io import atomic_write_text

    mask = os.umask(0o022)
    os.umask(mask)
    assert atomic.NEW_FILE_MODE == 0o666 & ~mask
    # whatever this machine's umask, a mode other than the temporary file's 0o600 must arrive
    monkeypatch.setattr(atomic, "NEW_FILE_MODE", 0o644)
    atomic_write_text(tmp_path / "shared.json", "{}")
    assert (tmp_path / "shared.json").stat().st_mode & 0o777 == 0o644
    monkeypatch.undo()
    save_mesh(tmp_path / "new.ply", _mesh(gen))
    atomic_write_text(tmp_path / "new.json", "{}")
    with open(tmp_path / "plain.txt", "w"):
        pass
    plain = (tmp_path / "plain.txt").stat().st_mode & 0o777
    assert plain == 0o666 & ~mask
    for name in ("new.ply", "new.json"):
        assert (tmp_path / name).stat().st_mode & 0o777 == plain, name
    os.chmod(tmp_path / "new.json", 0o640)
    atomic_write_text(tmp_path / "new.json", "[]")
    assert (tmp_path / "new.json").stat().st_mode & 0o777 == 0o640


def test_bad_mesh_files(tmp_path):
    with pytest.raises(MissingFileError, match="nope.obj"):
        load_mesh(tmp_path / "nope.obj")
    with pytest.raises(MissingFileError, match="nope.xyz: mesh file does not exist"):   # whatever its extension
        load_mesh(tmp_path / "nope.xyz")
    with pytest.raises(FileFormatError, match="is a folder, not a mesh file"):
        load_mesh(tmp_path)
    (tmp_path / "a.xyz").write_text("1 2 3\n")
    with pytest.raises(FileFormatError, match="unknown extension"):
        load_mesh(tmp_path / "a.xyz")
    (tmp_path / "empty.ply").write_bytes(b"")
    with pytest.raises(FileFormatError, match="empty.ply: file is empty"):
        load_mesh(tmp_path / "empty.ply")
    (tmp_path / "junk.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9\nend_header\n\x00")
    with pytest.raises(FileFormatError, match="junk.ply"):
        load_mesh(tmp_path / "junk.ply")
    (tmp_path / "noy.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n")
    with pytest.raises(FileFormatError, match="noy.ply: cannot parse as PLY \\(missing element or property 'y'\\)"):
        load_mesh(tmp_path / "noy.ply")
    (tmp_path / "nov.obj").write_text("# nothing\n")
    with pytest.raises(FileFormatError, match="nov.obj: mesh has no vertices"):
        load_mesh(tmp_path / "nov.obj")
    (tmp_path / "cloud.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 2\n")          # a point cloud: no faces
    (tmp_path / "cloud.ply").write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n"
                                        "property float y\nproperty float z\nend_header\n0 0 0\n1 2 3\n")
    for name, pts in (("cloud.obj", [[0, 0, 0], [1, 0, 0], [0, 1, 2]]), ("cloud.ply", [[0, 0, 0], [1, 2, 3]])):
        m = load_mesh(tmp_path / name)
        assert m.num_faces == 0 and m.vertices.tolist() == pts
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(FileFormatError, match=re.escape("nan.obj: 1 of its 3 vertices has NaN/inf coordinates, "
                                                         "the first vertex 1: [1.0, 0.0, nan]")):
        load_mesh(tmp_path / "nan.obj")
    (tmp_path / "range.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")
    with pytest.raises(FileFormatError, match="range.off.*(face index|face indices)"):
        load_mesh(tmp_path / "range.off")
    (tmp_path / "range.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                                        "property float y\nproperty float z\nelement face 1\n"
                                        "property list uchar int vertex_indices\nend_header\n"
                                        "0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")
    with pytest.raises(FileFormatError, match="range.ply.*face indices"):
        load_mesh(tmp_path / "range.ply")


def test_mesh_validation():
    with pytest.raises(MeshError, match="no vertices"):
        Mesh(torch.zeros(0, 3), torch.zeros(0, 3, dtype=torch.long))
    with pytest.raises(ShapeError):
        Mesh(torch.zeros(4, 2), torch.zeros(0, 3, dtype=torch.long))
    with pytest.raises(MeshError, match="face indices"):
        Mesh(torch.zeros(3, 3), torch.tensor([[0, 1, 3]]))


def _landmarks(gen, names=True):
    pts = torch.randn(7, 3, generator=gen, dtype=torch.float64) * 50
    return Landmarks(pts, tuple(f"eye_{i}" for i in range(7)) if names else None)


@pytest.mark.parametrize("ext", [".npy", ".txt", ".csv", ".json", ".pp", ".ljson", ".fcsv", ".mrk.json"])
@pytest.mark.parametrize("names", [True, False])
def test_landmark_round_trip(tmp_path, gen, ext, names):
    lm = _landmarks(gen, names)
    path = tmp_path / f"lm{ext}"
    save_landmarks(path, lm)
    back = load_landmarks(path, dtype=torch.float64)
    assert torch.allclose(back.points, lm.points, atol=1e-12)
    if ext == ".npy":
        assert back.names is None
    elif ext == ".pp" and not names:
        assert back.names == tuple(str(i) for i in range(7))
    else:
        assert back.names == lm.names


@pytest.mark.parametrize("ext", [".npy", ".txt", ".json"])
def test_vertex_id_landmarks(tmp_path, gen, ext):
    m = _mesh(gen)
    lm = Landmarks.from_vertex_ids(m, [3, 10, 0, 41])
    save_landmarks(tmp_path / f"ids{ext}", lm, as_vertex_ids=True)
    back = load_landmarks(tmp_path / f"ids{ext}", mesh=m, dtype=m.vertices.dtype)
    assert torch.equal(back.vertex_ids, torch.tensor([3, 10, 0, 41]))
    assert torch.equal(back.points, m.vertices[[3, 10, 0, 41]])
    with pytest.raises(FileFormatError, match="pass the mesh"):
        load_landmarks(tmp_path / f"ids{ext}")
    with pytest.raises(LandmarkError):
        Landmarks.from_vertex_ids(m, [m.num_vertices])


def test_landmark_selection(gen):
    lm = _landmarks(gen)
    sub = lm.select(["eye_3", 0])
    assert sub.names == ("eye_3", "eye_0")
    assert torch.equal(sub.points, lm.points[[3, 0]])
    with pytest.raises(LandmarkError, match="no landmark named"):
        lm.select(["nose"])
    with pytest.raises(LandmarkError, match="out of range"):
        lm.select([7])
    with pytest.raises(LandmarkError, match="unique"):
        Landmarks(torch.zeros(2, 3), ("a", "a"))


def test_landmarks_matched_to_another_sets_names(gen):
    """Named on both sides: reordered to the other set's names, extras dropped; a missing name
    is an error starting with the context. Unnamed on either side: unchanged (by order)."""
    lm = _landmarks(gen)
    got = lm.matched_to(["eye_2", "eye_0"])
    assert got.names == ("eye_2", "eye_0") and torch.equal(got.points, lm.points[[2, 0]])
    assert lm.matched_to(lm.names) is lm and lm.matched_to(None) is lm
    unnamed = Landmarks(lm.points)
    assert unnamed.matched_to(["eye_2"]) is unnamed
    with pytest.raises(LandmarkError, match=r"^scan\.json: no landmark named 'nose'"):
        lm.matched_to(["eye_0", "nose"], "scan.json: ")


def test_bad_landmark_files(tmp_path):
    (tmp_path / "cols.txt").write_text("1 2 3\n4 5\n")
    with pytest.raises(FileFormatError, match=r"cols.txt: line 2: .*2 column"):
        load_landmarks(tmp_path / "cols.txt")
    (tmp_path / "word.txt").write_text("1 2 3\nnose 5 6\n")                  # a name, a coordinate missing
    with pytest.raises(FileFormatError,
                       match=r"word.txt: line 2: .*got 'nose 5 6' \(3 column\(s\), not a number: 'nose'\)"):
        load_landmarks(tmp_path / "word.txt")
    (tmp_path / "twice.json").write_text('{"chin": [0, 0, 0], "nose": [0, 0, 1], "chin": [1, 1, 1]}')
    with pytest.raises(FileFormatError, match=r"twice.json: landmark names must be unique, repeated: \['chin'\]"):
        load_landmarks(tmp_path / "twice.json")                  # json alone would keep the last 'chin'
    (tmp_path / "nan.csv").write_text("1,2,3\nnan,1,1\n")
    with pytest.raises(FileFormatError, match="nan.csv.*NaN.*row 1"):
        load_landmarks(tmp_path / "nan.csv")
    (tmp_path / "nan.json").write_text('{"chin": [0, 0, 0], "nose_tip": [NaN, 0, 1], "nasion": [1, 2, Infinity]}')
    with pytest.raises(FileFormatError, match=r"nan.json: 2 landmark\(s\) with NaN/inf.*'nose_tip' \(row 1\)"):
        load_landmarks(tmp_path / "nan.json")
    (tmp_path / "long.json").write_text(json.dumps({"a": [{"name": f"p{i}", "point": [0, 0, 0]} for i in range(50)]}))
    with pytest.raises(FileFormatError, match=r"landmark 'a': expected \[x, y, z\]") as e:
        load_landmarks(tmp_path / "long.json")
    assert len(str(e.value)) < 200                      # the offending value is quoted, shortened
    (tmp_path / "bad.json").write_text("{ not json")
    with pytest.raises(FileFormatError, match="bad.json: cannot parse"):
        load_landmarks(tmp_path / "bad.json")
    (tmp_path / "two.json").write_text(json.dumps({"a": [1, 2]}))
    with pytest.raises(FileFormatError, match="two.json.*'a'"):
        load_landmarks(tmp_path / "two.json")
    (tmp_path / "e.txt").write_text("# only a comment\n")
    with pytest.raises(FileFormatError, match="e.txt: contains no landmarks"):
        load_landmarks(tmp_path / "e.txt")
    (tmp_path / "x.pp").write_text("<PickedPoints><point x='1' y='2'/></PickedPoints>")
    with pytest.raises(FileFormatError, match="x.pp.*lacks attribute"):
        load_landmarks(tmp_path / "x.pp")
    np.save(tmp_path / "w.npy", np.zeros((4, 2)))
    with pytest.raises(FileFormatError, match=r"w.npy.*\(4, 2\)"):
        load_landmarks(tmp_path / "w.npy")
    with pytest.raises(MissingFileError):
        load_landmarks(tmp_path / "none.pp")
    with pytest.raises(MissingFileError, match="gone"):                 # absent: said so, whatever its extension
        load_landmarks(tmp_path / "gone")
    with pytest.raises(FileFormatError, match="is a folder, not a landmark file"):
        load_landmarks(tmp_path)
    (tmp_path / "a.lmk").write_text("")
    with pytest.raises(FileFormatError, match="unknown landmark extension"):
        load_landmarks(tmp_path / "a.lmk")


def test_menpo_ljson_reader(tmp_path):
    obj = {"version": 2, "labels": [{"label": "chin", "mask": [0, 1]}, {"label": "nose", "mask": [2]}],
           "landmarks": {"points": [[0, 0, 0], [1, 0, 0], [0, 1, 2]], "connectivity": [[0, 1]]}}
    (tmp_path / "a.ljson").write_text(json.dumps(obj))
    lm = load_landmarks(tmp_path / "a.ljson")
    assert lm.names == ("chin_0", "chin_1", "nose_0")
    assert lm.select(["nose_0"]).points.tolist() == [[0.0, 1.0, 2.0]]
    obj["landmarks"]["points"][1] = [None, None, None]                 # menpo's missing point (occluded)
    (tmp_path / "b.ljson").write_text(json.dumps(obj))
    lm = load_landmarks(tmp_path / "b.ljson")
    assert lm.names == ("chin_0", "nose_0") and lm.points.tolist() == [[0.0, 0.0, 0.0], [0.0, 1.0, 2.0]]
    obj["labels"] = [{"label": "all", "mask": [0, 1, 2]}]              # unnamed rows: the others cannot be matched
    (tmp_path / "c.ljson").write_text(json.dumps(obj))
    with pytest.raises(FileFormatError, match=r"c.ljson: 1 point\(s\) are null \(missing\), the first row 1"):
        load_landmarks(tmp_path / "c.ljson")
    obj["landmarks"]["points"] = [[None] * 3] * 3
    obj["labels"] = [{"label": "chin", "mask": [0, 1, 2]}]
    (tmp_path / "d.ljson").write_text(json.dumps(obj))
    with pytest.raises(FileFormatError, match="d.ljson: all 3 points are null"):
        load_landmarks(tmp_path / "d.ljson")
    for labels, says in (("chin", "labels must be a list of objects"), ([{"label": "chin", "mask": [0, 3]}],
                         r"label 'chin': mask entry 3 is not a row of its 3 points"),
                         ([{"mask": [0]}], r"cannot parse \(KeyError: 'label'\)")):
        (tmp_path / "e.ljson").write_text(json.dumps({**obj, "labels": labels}))
        with pytest.raises(FileFormatError, match=f"e.ljson: {says}"):
            load_landmarks(tmp_path / "e.ljson")


def test_meshlab_pp_leaves_out_inactive_points(tmp_path):
    """MeshLab writes every point of a template; an unticked one (active="0") was not placed on
    this mesh, and its coordinates are stale: it is left out, the others keep their names."""
    pts = "".join(f'<point x="{i}" y="{2 * i}" z="1" active="{int(i != 1)}" name="p{i}"/>' for i in range(4))
    (tmp_path / "a.pp").write_text(f"<!DOCTYPE PickedPoints>\n<PickedPoints>{pts}</PickedPoints>")
    lm = load_landmarks(tmp_path / "a.pp")
    assert lm.names == ("p0", "p2", "p3") and lm.points[:, 0].tolist() == [0.0, 2.0, 3.0]
    save_landmarks(tmp_path / "b.pp", lm)                                  # written back: all active
    assert load_landmarks(tmp_path / "b.pp").names == lm.names
    (tmp_path / "c.pp").write_text('<PickedPoints><point x="0" y="0" z="0" active="0" name="a"/></PickedPoints>')
    with pytest.raises(FileFormatError, match=r"c.pp: all 1 points are inactive"):
        load_landmarks(tmp_path / "c.pp")


_SLICER_FCSV = '''# Markups fiducial file version = 5.6
# CoordinateSystem = LPS
# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID
vtkMRMLMarkupsFiducialNode_0,-31.5,12.25,80,0,0,0,1,1,1,0,nose tip,,vtkMRMLModelNode4
vtkMRMLMarkupsFiducialNode_1,40.125,-2.5e1,7.5,0,0,0,1,0,1,1,"eye, outer ""L""",a note,vtkMRMLModelNode4
'''


def test_3d_slicer_fcsv_reader(tmp_path):
    """A .fcsv as Slicer 4.11-5.x writes it: positions as written, labels as names (quoted ones
    with commas and quotes too), hidden or locked points kept; Slicer 4.10's numeric
    CoordinateSystem and Slicer 3's unversioned label,x,y,z rows read alike; a short row or one
    labelled among unlabelled ones is an error naming the file and line."""
    (tmp_path / "a.fcsv").write_text(_SLICER_FCSV)
    lm = load_landmarks(tmp_path / "a.fcsv", dtype=torch.float64)
    assert lm.names == ("nose tip", 'eye, outer "L"')
    assert lm.points.tolist() == [[-31.5, 12.25, 80.0], [40.125, -25.0, 7.5]]
    flipped = lm.points * torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64)
    for version, system, as_written in (("4.10.2", "0", True), ("4.10.2", "RAS", True), ("4.10.2", "1", False),
                                        ("5.6", "RAS", False), ("4.11", "0", False), ("5.6", "1", True)):
        (tmp_path / "b.fcsv").write_text(_SLICER_FCSV.replace("= 5.6", f"= {version}").replace("= LPS", f"= {system}"))
        b = load_landmarks(tmp_path / "b.fcsv", dtype=torch.float64).points    # in the mesh file's frame
        assert torch.equal(b, lm.points if as_written else flipped), (version, system)
    (tmp_path / "b.fcsv").write_text(_SLICER_FCSV.replace("= LPS", "= IJK"))
    with pytest.raises(FileFormatError, match="b.fcsv: unknown coordinate system 'IJK'"):
        load_landmarks(tmp_path / "b.fcsv")
    (tmp_path / "c.fcsv").write_text("F-1,1,2,3,1,1\nF-2,4,5,6,1,1\n")           # Slicer 3: no header
    c = load_landmarks(tmp_path / "c.fcsv", dtype=torch.float64)
    assert c.names == ("F-1", "F-2") and c.points.tolist() == [[1, 2, 3], [4, 5, 6]]
    (tmp_path / "d.fcsv").write_text(_SLICER_FCSV.replace(",nose tip,", ",,"))
    with pytest.raises(FileFormatError, match=r"d.fcsv: some points have a label and some do not .*row 0"):
        load_landmarks(tmp_path / "d.fcsv")
    (tmp_path / "e.fcsv").write_text(_SLICER_FCSV.replace("-31.5,12.25,80", "-31.5,twelve,80"))
    with pytest.raises(FileFormatError, match=r"e.fcsv: line 4: expected x, y, z in columns 2-4"):
        load_landmarks(tmp_path / "e.fcsv")
    (tmp_path / "f.fcsv").write_text("# Markups fiducial file version = 5.6\n")
    with pytest.raises(FileFormatError, match="f.fcsv: contains no landmarks"):
        load_landmarks(tmp_path / "f.fcsv")


def _mrk(points, kind="Fiducial"):
    return json.dumps({"@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
                                  "Resources/Schema/markups-schema-v1.0.3.json#",
                       "markups": [{"type": kind, "coordinateSystem": "LPS", "coordinateUnits": "mm",
                                    "controlPoints": points}]})


def test_3d_slicer_mrk_json_reader(tmp_path):
    """A .mrk.json's point lists: labels as names; points skipped while placing (positionStatus
    missing / undefined) left out where the labels name the rest, an error where they do not; a
    file of lines or curves only, or a position that is not 3 numbers, is an error naming it."""
    pts = [{"id": "1", "label": "a", "position": [1.0, 2.0, 3.0], "positionStatus": "defined"},
           {"id": "2", "label": "b", "position": [0.0, 0.0, 0.0], "positionStatus": "missing"},
           {"id": "3", "label": "c", "position": [4, 5, 6]}]                     # no status: placed
    (tmp_path / "a.mrk.json").write_text(_mrk(pts))
    lm = load_landmarks(tmp_path / "a.mrk.json", dtype=torch.float64)
    assert lm.names == ("a", "c") and lm.points.tolist() == [[1, 2, 3], [4, 5, 6]]
    (tmp_path / "ras.mrk.json").write_text(_mrk(pts).replace('"LPS"', '"RAS"'))
    assert load_landmarks(tmp_path / "ras.mrk.json", dtype=torch.float64).points.tolist() == [[-1, -2, 3], [-4, -5, 6]]
    (tmp_path / "b.mrk.json").write_text(_mrk([{**p, "label": ""} for p in pts]))
    with pytest.raises(FileFormatError, match=r"b.mrk.json: 1 point\(s\) are not placed and the points have no "
                                              r"labels"):
        load_landmarks(tmp_path / "b.mrk.json")
    (tmp_path / "c.mrk.json").write_text(_mrk([{**p, "positionStatus": "undefined"} for p in pts]))
    with pytest.raises(FileFormatError, match="c.mrk.json: none of its 3 points is placed"):
        load_landmarks(tmp_path / "c.mrk.json")
    (tmp_path / "d.mrk.json").write_text(_mrk(pts, kind="Curve"))
    with pytest.raises(FileFormatError, match=r"d.mrk.json: a 3D Slicer markups file without a point list "
                                              r"\(its markups: \['Curve'\]\)"):
        load_landmarks(tmp_path / "d.mrk.json")
    (tmp_path / "e.mrk.json").write_text(_mrk([{**pts[0], "position": [1, 2]}]))
    with pytest.raises(FileFormatError, match=r"e.mrk.json: control point 'a': expected a position"):
        load_landmarks(tmp_path / "e.mrk.json")
    (tmp_path / "f.mrk.json").write_text(_mrk(pts[:2]).replace('"controlPoints": [', '"controlPoints": [7, '))
    with pytest.raises(FileFormatError, match="f.mrk.json: a point list's controlPoints must be a list of objects"):
        load_landmarks(tmp_path / "f.mrk.json")
    unnamed = load_landmarks(tmp_path / "a.mrk.json")                             # a plain .json is unchanged
    save_landmarks(tmp_path / "plain.json", unnamed)
    assert json.loads((tmp_path / "plain.json").read_text()) == {"a": [1.0, 2.0, 3.0], "c": [4.0, 5.0, 6.0]}


@pytest.mark.parametrize("name", ["scan.fcsv", "scan.mrk.json", "scan_landmarks.mrk.json"])
def test_slicer_landmark_files_are_found_next_to_their_scan(tmp_path, name):
    from torchmorph._batch import find_landmark_file

    (tmp_path / "scan.ply").write_bytes(b"")
    (tmp_path / name).write_text(_SLICER_FCSV if name.endswith(".fcsv") else _mrk([]))
    assert find_landmark_file(tmp_path / "scan.ply") == tmp_path / name


def test_mesh_too_large_for_memory_is_refused_before_loading(tmp_path, gen, monkeypatch):
    from torchmorph.errors import MeshTooLargeError
    from torchmorph.io import meshes

    # a header that promises 3 billion vertices (a corrupt or absurd file): refused, file named
    (tmp_path / "huge.ply").write_text("ply\nformat binary_little_endian 1.0\nelement vertex 3000000000\n"
                                       "property float x\nproperty float y\nproperty float z\nend_header\n")
    with pytest.raises(MeshTooLargeError, match=r"huge.ply: too large to load: 3,000,000,000 vertices"):
        load_mesh(tmp_path / "huge.ply")
    with pytest.raises(MemoryError):                                   # also a MemoryError
        load_mesh(tmp_path / "huge.ply")
    # a real file against a machine with little memory left: the estimate decides, per format
    m = _mesh(gen)
    for ext in (".ply", ".off", ".obj", ".stl"):
        p = tmp_path / f"m{ext}"
        save_mesh(p, m)
        meshes.check_mesh_fits_in_memory(p)                            # fits here
        with pytest.raises(MeshTooLargeError, match=f"m{ext}"):
            meshes.check_mesh_fits_in_memory(p, available=1000)
    monkeypatch.setattr(meshes, "available_memory", lambda: 1000)
    with pytest.raises(MeshTooLargeError, match="0.0 GiB available"):
        load_mesh(tmp_path / "m.obj")
    assert meshes.available_memory() == 1000 and meshes._header_counts(tmp_path / "m.off", ".off") == \
        (m.num_vertices, m.num_faces)


def test_mesh_submesh_keeps_order_and_drops_cut_faces():
    v = torch.arange(15, dtype=torch.float64).reshape(5, 3)
    m = Mesh(v, torch.tensor([[0, 1, 2], [1, 2, 3], [2, 3, 4]]))
    keep = torch.tensor([True, True, True, True, False])
    sub, ids = m.submesh(keep)
    assert ids.tolist() == [0, 1, 2, 3] and sub.faces.tolist() == [[0, 1, 2], [1, 2, 3]]
    assert torch.equal(sub.vertices, v[:4])
    sub, ids = m.submesh(torch.tensor([True, False, True, True, True]), drop_unreferenced=True)
    assert ids.tolist() == [2, 3, 4] and sub.faces.tolist() == [[0, 1, 2]]          # vertex 0 lost its faces


def test_correspondence_and_fit_files_load_back_as_what_was_saved(tmp_path):
    """``save_correspondence`` / ``load_correspondence`` and ``save_fit`` / ``load_fit`` round trip:
    every array, the transform, the landmark TPS and refined deformation (they map points as
    before), the diagnostics and the fit's history; a bad file names itself."""
    from torchmorph.correspond import correspond
    from torchmorph.data import procedural_faces
    from torchmorph.fit import fit_scan
    from torchmorph.io import load_correspondence, load_fit, save_correspondence, save_fit
    from torchmorph.model import fit_pca

    pop = procedural_faces(6, seed=2, resolution=40)
    ref, lm, scan, scan_lm = pop.mesh(0), pop.landmarks(0), pop.mesh(1), pop.landmarks(1)
    for refine in (None, "tps"):
        c = correspond(ref, lm, scan, scan_lm, refine=refine)
        save_correspondence(tmp_path / "c.npz", c)
        back = load_correspondence(tmp_path / "c.npz")
        for k in ("points", "valid", "distances", "face_index", "barycentric"):     # NaN where missing
            torch.testing.assert_close(getattr(back, k), getattr(c, k), rtol=0, atol=0, equal_nan=True)
        for k in ("scale", "rotation", "translation"):
            assert torch.equal(getattr(back.transform, k), getattr(c.transform, k))
        x = ref.vertices[::7]
        assert torch.equal(back.tps(x), c.tps(x)) and back.tps.kernel == c.tps.kernel
        assert (back.deformation is None) == (c.deformation is None)
        if c.deformation is not None:
            assert torch.equal(back.deformation(x), c.deformation(x))
        assert back.coverage == c.coverage and back.diagnostics["coverage"] == c.diagnostics["coverage"]
        assert back.diagnostics.keys() == c.diagnostics.keys() - {"timings"}   # a file depends on its inputs alone
    t = pop.topology
    model = fit_pca(pop.vertices[2:], t.faces, landmark_ids=torch.as_tensor(t.landmark_ids),
                    landmark_names=t.landmark_names)
    r = fit_scan(model, scan, scan_lm, max_iter=5)
    save_fit(tmp_path / "f.npz", r)
    f = load_fit(tmp_path / "f.npz")
    for k in ("coefficients", "reconstruction", "reconstruction_stddev"):
        assert torch.equal(getattr(f, k), getattr(r, k)), k
    assert torch.equal(f.transform.apply(x[None]), r.transform.apply(x[None]))
    assert f.converged == r.converged and f.history == r.history and len(f.history) == len(r.history) > 0
    with pytest.raises(FileFormatError, match=r"f\.npz: is not a correspondence file: it lacks points"):
        load_correspondence(tmp_path / "f.npz")
    a = dict(np.load(tmp_path / "c.npz"))
    found = int(np.flatnonzero(a["valid"])[3])
    a["points"][found, 1] = np.nan                                      # found, yet no point: corrupt
    np.savez(tmp_path / "nan.npz", **a)
    with pytest.raises(FileFormatError, match=rf"nan\.npz: 1 vertex marked found has NaN/inf points \(the first "
                                              rf"{found}\): the file is corrupt"):
        load_correspondence(tmp_path / "nan.npz")
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04 cut")
    with pytest.raises(FileFormatError, match=r"bad\.npz: cannot read as a fit"):
        load_fit(tmp_path / "bad.npz")
    with pytest.raises(MissingFileError, match="gone.npz"):
        load_fit(tmp_path / "gone.npz")


def _write_abs(path, X, Y, Z, valid):
    """An FRGC .abs range image as the Minolta Vivid's software writes it."""
    R, C = Z.shape
    X, Y, Z = (np.where(valid, a, -999999.0) for a in (X, Y, Z))
    rows = [" ".join(map(str, valid.astype(int).ravel()))] + [" ".join(f"{v:.6f}" for v in a.ravel()) for a in (X, Y, Z)]
    path.write_text(f"{R} rows\n{C} columns\npixels (flag X Y Z):\n" + "\n".join(rows) + "\n")


def test_frgc_abs_range_images_read_as_the_grid_s_triangles(tmp_path):
    """An .abs's valid pixels, row by row, are the vertices (as written, to its 6 decimals); every
    grid quad of valid pixels is two triangles, facing the sensor at the origin, except where a
    depth step (here 30 mm against 0.5 mm pixels) lies between them, and around a hole; bad files
    are errors naming the file; .abs is read only."""
    R, C = 60, 80
    yy, xx = np.mgrid[0:R, 0:C]
    X, Y = (xx - C / 2) * 0.5, -(yy - R / 2) * 0.5
    Z = -1200 + 8 * np.exp(-(X ** 2 + Y ** 2) / 200.0)                      # a bump toward the sensor
    valid = np.ones((R, C), dtype=bool)
    valid[20:24, 30:36] = False                                             # a hole
    Z = np.where(X > 10, Z - 30, Z)                                         # a step between columns 60 and 61
    _write_abs(tmp_path / "a.abs", X, Y, Z, valid)
    m = load_mesh(tmp_path / "a.abs", dtype=torch.float64)
    assert m.num_vertices == valid.sum()
    assert np.abs(m.vertices.numpy() - np.stack([X[valid], Y[valid], Z[valid]], 1)).max() < 1e-6
    upper = valid[:-1, :-1] & valid[1:, :-1] & valid[:-1, 1:]               # each quad's two triangles
    lower = valid[:-1, 1:] & valid[1:, :-1] & valid[1:, 1:]
    js = int(np.nonzero(X[0] > 10)[0][0]) - 1                               # the quads across the step
    assert m.num_faces == upper.sum() + lower.sum() - upper[:, js].sum() - lower[:, js].sum()
    z = m.vertices[:, 2][m.faces]
    assert float((z.max(1).values - z.min(1).values).max()) < 1.0                # no face bridges the step
    from torchmorph.structures import compute_vertex_normals

    n = compute_vertex_normals(m.vertices, m.faces)
    assert bool((n[:, 2] > 0).all())                                        # toward the sensor (+z from z < 0)
    text = (tmp_path / "a.abs").read_text()
    bad = {"b.abs": ("480 lines\n" + text.split("\n", 1)[1], "not an FRGC .abs range image"),
           "c.abs": (text[: len(text) // 2], r"holds [\d,]+ values after its header, not the 4 x 60 x 80"),
           "d.abs": (text.replace("-999999.000000", "n/a", 1), "a value that is not a number"),
           "e.abs": ("60 rows\n80 columns\npixels (flag X Y Z):\n" + " ".join(["0"] * 4 * R * C), "no vertices")}
    for name, (content, says) in bad.items():
        (tmp_path / name).write_text(content)
        with pytest.raises(FileFormatError, match=f"{name}: .*{says}"):
            load_mesh(tmp_path / name)
    with pytest.raises(FileFormatError, match="unknown extension '.abs'"):
        save_mesh(tmp_path / "out.abs", m)


def _frontal_range_scan(pop=None, i: int = 1):
    """``(faces, scan, xyz (3, R, C), valid (R, C))``: a simulated frontal range scan of face
    ``i`` of ``pop`` (procedural face 1 of 2) and its grid, as a range image file holds it."""
    from torchmorph.data import frontal_view, procedural_faces, simulate_scan

    pop = procedural_faces(2, seed=5) if pop is None else pop
    view = frontal_view(pop.vertices[i], 120)
    sim = simulate_scan(pop.mesh(i), pop.landmarks(i), axis=view["axis"], n_angles=view["n_angles"], n_heights=140,
                        seed=i, range_noise=0.1, holes=2)
    g = (sim.grid_index - sim.grid_index.min(0).values).numpy()
    R, C = g.max(0) + 1
    xyz, valid = np.zeros((3, R, C)), np.zeros((R, C), dtype=bool)
    xyz[:, g[:, 0], g[:, 1]] = sim.mesh.vertices.double().numpy().T
    valid[g[:, 0], g[:, 1]] = True
    return pop, sim, xyz, valid


def test_a_range_scan_read_from_abs_corresponds_as_its_mesh_does(tmp_path):
    """A simulated frontal range scan of a procedural face, written as an .abs from its grid:
    read back, it holds the scan's vertices and about its triangles, and corresponds onto another
    face as the simulator's own mesh does (coverage and error against the truth)."""
    from torchmorph.correspond import correspond

    pop, sim, xyz, valid = _frontal_range_scan()
    _write_abs(tmp_path / "scan.abs", *xyz, valid)
    m = load_mesh(tmp_path / "scan.abs")
    assert m.num_vertices == sim.mesh.num_vertices and abs(m.num_faces - sim.mesh.num_faces) < 0.01 * m.num_faces
    truth = sim.transform.apply(pop.vertices[1][None].double())[0]
    got = {}
    for name, scan in (("simulated", sim.mesh), ("abs", m)):
        c = correspond(pop.mesh(0), pop.landmarks(0), scan, sim.landmarks, refine="tps")
        got[name] = (float(c.valid.float().mean()), float((c.points.double() - truth).norm(dim=-1)[c.valid].mean()))
    assert got["simulated"][0] > 0.9 and abs(got["abs"][0] - got["simulated"][0]) < 0.01
    assert abs(got["abs"][1] - got["simulated"][1]) < 0.05 and got["abs"][1] < 1.5


def _vrml(shapes) -> str:
    """A VRML 2.0 file of ``shapes``: ``(points, polygons, translation or None)`` each."""
    out = ["#VRML V2.0 utf8"]
    for pts, polys, shift in shapes:
        shape = (f"Shape {{ geometry IndexedFaceSet {{ coord Coordinate {{ point [ "
                 f"{', '.join(' '.join(repr(float(c)) for c in p) for p in pts)} ] }} "
                 f"coordIndex [ {', '.join(' '.join(map(str, f)) + ' -1' for f in polys)} ] }} }}")
        out.append(shape if shift is None else f"Transform {{ translation {' '.join(map(str, shift))} children [ {shape} ] }}")
    return "\n".join(out) + "\n"


def test_vrml_files_read_through_meshlab(tmp_path, gen):
    """A .wrl (3dMD's and BU-3DFE's format) reads as the mesh it holds: a mesh written as VRML
    comes back with its vertices in order and its faces; several shapes are joined in the file's
    order, a Transform applied, a quad cut into two triangles; a broken file names the file and
    where MeshLab stopped; .wrl is read only."""
    m = _mesh(gen)
    (tmp_path / "a.wrl").write_text(_vrml([(m.vertices.tolist(), m.faces.tolist(), None)]))
    back = load_mesh(tmp_path / "a.wrl", dtype=torch.float64)
    assert torch.allclose(back.vertices, m.vertices.double(), atol=1e-5) and torch.equal(back.faces, m.faces)
    quad = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    (tmp_path / "b.wrl").write_text(_vrml([(m.vertices.tolist(), m.faces.tolist(), None),
                                            (quad, [[0, 1, 2, 3]], (10, 0, 0))]))
    b = load_mesh(tmp_path / "b.wrl", dtype=torch.float64)
    n = m.num_vertices
    assert b.num_vertices == n + 4 and b.num_faces == m.num_faces + 2
    assert b.vertices[n:].tolist() == [[10, 0, 0], [11, 0, 0], [11, 1, 0], [10, 1, 0]]
    assert sorted(b.faces[m.num_faces:].reshape(-1).tolist()) == sorted([n, n + 2] * 2 + [n + 1, n + 3])
    (tmp_path / "c.wrl").write_text((tmp_path / "a.wrl").read_text()[:200])
    with pytest.raises(FileFormatError, match=r"c.wrl: cannot parse as VRML \(.*line 2"):
        load_mesh(tmp_path / "c.wrl")
    (tmp_path / "d.wrl").write_text("#VRML V2.0 utf8\n")
    with pytest.raises(FileFormatError, match="d.wrl: "):
        load_mesh(tmp_path / "d.wrl")
    (tmp_path / "v1.wrl").write_text("#VRML V1.0 ascii\nSeparator { Coordinate3 { point [ 0 0 0, 1 0 0, 0 1 0 ] } "
                                     "IndexedFaceSet { coordIndex [ 0, 1, 2, -1 ] } }\n")
    with pytest.raises(FileFormatError, match="v1.wrl: a VRML 1.0 file: only VRML 2.0"):
        load_mesh(tmp_path / "v1.wrl")
    import gzip

    (tmp_path / "z.wrl").write_bytes(gzip.compress((tmp_path / "a.wrl").read_bytes()))   # VRML's own compression
    z = load_mesh(tmp_path / "z.wrl", dtype=torch.float64)
    assert torch.equal(z.vertices, back.vertices) and torch.equal(z.faces, back.faces)
    from torchmorph.errors import MeshTooLargeError
    from torchmorph.io.meshes import check_mesh_fits_in_memory

    (tmp_path / "big.wrl").write_bytes(gzip.compress(b"#VRML V2.0 utf8\n" + b" " * 8 * 2 ** 20))   # 8 MiB in 8 kB
    with pytest.raises(MeshTooLargeError, match=r"big.wrl: too large to load: 8 MiB of WRL"):   # its text's size
        check_mesh_fits_in_memory(tmp_path / "big.wrl", available=100 * 2 ** 20)
    (tmp_path / "zc.wrl").write_bytes((tmp_path / "z.wrl").read_bytes()[:100])
    with pytest.raises(FileFormatError, match="zc.wrl: cannot read as gzip-compressed VRML"):
        load_mesh(tmp_path / "zc.wrl")
    with pytest.raises(FileFormatError, match="unknown extension '.wrl'"):
        save_mesh(tmp_path / "out.wrl", m)


def _write_bnt(path, xyz, valid, zmin=-1e9, column_major=False, name="bs000_N_N_0.png", order=None):
    """A Bosphorus .bnt as its authors' read_bntfile reads it (little-endian); ``order``: the
    points written in this order instead (each with its image coordinates)."""
    import struct

    R, C = valid.shape
    u, v = np.meshgrid(np.arange(C) / (C - 1), np.arange(R) / (R - 1))
    cols = [np.where(valid, a, zmin) for a in (*xyz, u, v)]
    flat = [a.T.ravel() if column_major else a.ravel() for a in cols]
    flat = flat if order is None else [a[order] for a in flat]
    head = struct.pack("<HHdH", R, C, zmin, len(name)) + name.encode() + struct.pack("<I", 5 * R * C)
    path.write_bytes(head + np.concatenate(flat).astype("<f8").tobytes())


def test_bosphorus_bnt_range_images(tmp_path):
    """A .bnt's points above zmin are the vertices in the file's order; the grid's order (row by
    row, or column by column) is found from their image coordinates and gives the same
    triangles, facing +z; a scrambled order, a count that does not match, a cut file or all
    background are errors naming the file."""
    R, C = 30, 40
    yy, xx = np.mgrid[0:R, 0:C]
    X, Y = (xx - C / 2) * 0.6, -(yy - R / 2) * 0.6
    Z = 50 + 10 * np.exp(-(X ** 2 + Y ** 2) / 100.0)
    valid = np.ones((R, C), dtype=bool)
    valid[10:13, 15:19] = False
    _write_bnt(tmp_path / "a.bnt", (X, Y, Z), valid)
    _write_bnt(tmp_path / "b.bnt", (X, Y, Z), valid, column_major=True)
    a, b = load_mesh(tmp_path / "a.bnt", dtype=torch.float64), load_mesh(tmp_path / "b.bnt", dtype=torch.float64)
    assert torch.equal(a.vertices, torch.from_numpy(np.stack([X[valid], Y[valid], Z[valid]], 1)))
    tri = lambda m: sorted(map(tuple, np.sort(np.round(m.vertices[m.faces].numpy(), 6).reshape(-1, 9), 1)))  # noqa: E731
    assert a.num_faces > 2 * (R - 2) * (C - 2) and tri(a) == tri(b)
    from torchmorph.structures import compute_vertex_normals

    assert bool((compute_vertex_normals(a.vertices, a.faces)[:, 2] > 0).all())
    raw = (tmp_path / "a.bnt").read_bytes()
    bad = {"c.bnt": (raw[:20], "header is cut short"), "d.bnt": (raw[:len(raw) // 2], "truncated: a 30 x 40 grid")}
    for name, (content, says) in bad.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(FileFormatError, match=f"{name}: .*{says}"):
            load_mesh(tmp_path / name)
    _write_bnt(tmp_path / "e.bnt", (X, Y, Z), np.zeros_like(valid))
    with pytest.raises(FileFormatError, match="e.bnt: mesh has no vertices"):
        load_mesh(tmp_path / "e.bnt")
    _write_bnt(tmp_path / "f.bnt", (X, Y, Z), valid, order=np.random.default_rng(0).permutation(R * C))
    with pytest.raises(FileFormatError, match="f.bnt: its points follow neither a row-by-row nor a column-by-column"):
        load_mesh(tmp_path / "f.bnt")


def test_gzip_compressed_meshes_read_as_what_they_hold(tmp_path, gen, monkeypatch):
    """``<name>.<ext>.gz`` of every readable format loads the same mesh as the plain file, goes by
    the stem ``<name>``; a damaged or mislabelled one is an error naming it; one too large for the
    memory is refused from its trailer's size, or, where the trailer lies, while it is decompressed."""
    import gzip
    import tempfile
    from pathlib import Path

    from torchmorph.errors import MeshTooLargeError
    from torchmorph.io import meshes
    from torchmorph.io.meshes import is_mesh_name, mesh_suffix, scan_stem

    m = _mesh(gen)
    for ext in (".ply", ".obj", ".off", ".stl"):
        save_mesh(tmp_path / f"m{ext}", m)
    R, C = 12, 16
    yy, xx = np.mgrid[0:R, 0:C]
    _write_abs(tmp_path / "m.abs", xx * 0.5, -yy * 0.5, -1000 + np.sin(xx / 3.0), np.ones((R, C), dtype=bool))
    (tmp_path / "m.wrl").write_text(_vrml([(np.eye(3), [(0, 1, 2)], None)]))
    for ext in (".ply", ".obj", ".off", ".stl", ".abs", ".wrl"):
        gz = tmp_path / f"m{ext}.GZ"                                    # (any case)
        gz.write_bytes(gzip.compress((tmp_path / f"m{ext}").read_bytes()))
        assert mesh_suffix(gz) == ext and scan_stem(gz) == "m" and is_mesh_name(gz)
        a, b = load_mesh(tmp_path / f"m{ext}", dtype=torch.float64), load_mesh(gz, dtype=torch.float64)
        assert torch.equal(a.vertices, b.vertices) and torch.equal(a.faces, b.faces), ext
        assert meshes.mesh_file_counts(gz) == meshes.mesh_file_counts(tmp_path / f"m{ext}")   # header through gzip
    assert scan_stem(tmp_path / "a.b.ply") == "a.b" and scan_stem(tmp_path / "notes.gz") == "notes"
    assert not is_mesh_name(tmp_path / "notes.gz") and not is_mesh_name(tmp_path / "m.json.gz")
    raw = gzip.compress((tmp_path / "m.obj").read_bytes())
    flip = bytearray(raw)
    flip[len(raw) // 2] ^= 0xFF
    bad = {"cut.obj.gz": (raw[: len(raw) // 2], "cannot decompress"),
           "damaged.obj.gz": (bytes(flip), "cannot decompress|CRC check failed|mesh|parse"),
           "plain.obj.gz": ((tmp_path / "m.obj").read_bytes(), r"named .gz but not gzip-compressed \(rename it to plain.obj\)"),
           "nothing.obj.gz": (gzip.compress(b""), r"file is empty \(decompressed\)"),
           "junk.abs.gz": (gzip.compress(b"hello\n" * 5), "not an FRGC .abs range image"),
           "x.gz": (raw, "unknown extension '.gz'")}
    for name, (content, says) in bad.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(FileFormatError, match=f"{name}: .*({says})"):
            load_mesh(tmp_path / name)
    # too large: the trailer's size (the uncompressed text) decides before anything is decompressed ...
    big = tmp_path / "big.obj.gz"
    big.write_bytes(gzip.compress(b"# padding\n" * 400_000 + (tmp_path / "m.obj").read_bytes()))
    with pytest.raises(MeshTooLargeError, match=r"big.obj.gz: too large to load: 4 MiB of OBJ"):
        meshes.check_mesh_fits_in_memory(big, available=10 * 2 ** 20)
    # ... and where the trailer understates it, the decompression stops once past what could load
    lie = bytearray(big.read_bytes())
    lie[-4:] = (1000).to_bytes(4, "little")
    (tmp_path / "lie.obj.gz").write_bytes(bytes(lie))
    monkeypatch.setattr(meshes, "available_memory", lambda: 10 * 2 ** 20)
    monkeypatch.setattr(meshes, "GZIP_CHUNK", 1 << 16)
    before = set(Path(tempfile.gettempdir()).glob("torchmorph-*"))
    with pytest.raises(MeshTooLargeError, match=r"lie.obj.gz: too large to load: more than 1 MiB of OBJ \(decompressed\)"):
        load_mesh(tmp_path / "lie.obj.gz")
    assert set(Path(tempfile.gettempdir()).glob("torchmorph-*")) == before           # its temporary copy removed
    # a VRML compressed under its own name goes through the same decompression, and its guard
    lie_wrl = bytearray(gzip.compress(b"#VRML V2.0 utf8\n" + b" " * 2 * 2 ** 20))
    lie_wrl[-4:] = (1000).to_bytes(4, "little")
    (tmp_path / "lie.wrl").write_bytes(bytes(lie_wrl))
    with pytest.raises(MeshTooLargeError, match=r"lie.wrl: too large to load: more than \d+ KiB of WRL \(decompressed\)"):
        load_mesh(tmp_path / "lie.wrl")
    # a PLY's header counts decide it; its decompression is not held to the per-byte factors
    # (25 per byte would refuse this 0.57 MB binary PLY, which needs 8.1 MB of the 10 MiB)
    g = torch.Generator().manual_seed(3)
    ply = Mesh(torch.randn(15_000, 3, generator=g), torch.randint(0, 15_000, (30_000, 3), generator=g))
    save_mesh(tmp_path / "p.ply", ply)
    (tmp_path / "p.ply.gz").write_bytes(gzip.compress((tmp_path / "p.ply").read_bytes()))
    assert (tmp_path / "p.ply").stat().st_size > 10 * 2 ** 20 / 25
    assert torch.equal(load_mesh(tmp_path / "p.ply.gz").faces, ply.faces)


def test_bosphorus_lm3_landmarks(tmp_path):
    """A Bosphorus .lm3 (header, '<N> landmarks:', then a name line and an 'x y z' line each) gives
    the named points in the file's order; it is found next to its .bnt scan; a count that does not
    match, a bad coordinate line or no count line are errors naming the file; .lm3 is read only."""
    from torchmorph._batch import find_landmark_file

    rows = {"Outer left eyebrow": (-52.5, 29.4, -36.25), "Nose tip": (1.0, -5.0, 30.2), "Left mouth corner": (-20, -40, 5),
            "Right mouth corner": (20.5, -40, 5), "Chin middle": (0, -70.125, 1e1)}
    body = "".join(f"{k}\n{x} {y} {z}\n" for k, (x, y, z) in rows.items())
    (tmp_path / "bs000_N_N_0.lm3").write_text(f"# Landmark Points File (3D)\n\n{len(rows)} landmarks:\n{body}\n")
    lm = load_landmarks(tmp_path / "bs000_N_N_0.lm3", dtype=torch.float64)
    assert lm.names == tuple(rows) and torch.equal(lm.points, torch.tensor(list(rows.values()), dtype=torch.float64))
    (tmp_path / "bs000_N_N_0.bnt").write_bytes(b"")
    assert find_landmark_file(tmp_path / "bs000_N_N_0.bnt") == tmp_path / "bs000_N_N_0.lm3"
    bad = {"count.lm3": (f"6 landmarks:\n{body}", "says 6 landmarks but holds 10 non-empty lines after it, not 12"),
           "coords.lm3": (f"5 landmarks:\n{body.replace('1.0 -5.0 30.2', '1.0 -5.0')}", r"line 5: expected the 'x y z' of 'Nose tip'"),
           "none.lm3": (body, r"not a Bosphorus .lm3 landmark file \(no line '<N> landmarks:'\)"),
           "nan.lm3": (f"5 landmarks:\n{body.replace('30.2', 'nan')}", r"1 landmark\(s\) with NaN/inf coordinates, the first 'Nose tip'")}
    for name, (text, says) in bad.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(FileFormatError, match=f"{name}: {says}"):
            load_landmarks(tmp_path / name)
    with pytest.raises(FileFormatError, match="out.lm3: .lm3 landmark files are read, not written"):
        save_landmarks(tmp_path / "out.lm3", lm)
    assert not (tmp_path / "out.lm3").exists()


def test_bu3dfe_bnd_landmarks(tmp_path):
    """A BU-3DFE .bnd ('index x y z' a line, tab separated) gives its positions in order, unnamed
    (the vertex index is not used); it is found next to its .wrl scan; a line of another shape is
    an error naming the file and the line; .bnd is read only."""
    from torchmorph._batch import find_landmark_file

    pts = np.random.default_rng(0).normal(0, 50, (83, 3)).round(4)
    text = "".join(f"{3000 + 7 * i}\t\t{x}\t{y}\t{z}\n" for i, (x, y, z) in enumerate(pts))
    (tmp_path / "F0001_AN01WH_F3D.bnd").write_text(text)
    lm = load_landmarks(tmp_path / "F0001_AN01WH_F3D.bnd", dtype=torch.float64)
    assert lm.names is None and lm.vertex_ids is None and torch.equal(lm.points, torch.from_numpy(pts))
    (tmp_path / "F0001_AN01WH_F3D.wrl").write_bytes(b"")
    assert find_landmark_file(tmp_path / "F0001_AN01WH_F3D.wrl") == tmp_path / "F0001_AN01WH_F3D.bnd"
    lines = text.splitlines()
    for name, bad_line in (("three.bnd", "12\t1.0\t2.0"), ("named.bnd", "nose 1 2 3"), ("word.bnd", "12 1 2 z")):
        (tmp_path / name).write_text("\n".join(lines[:5] + [bad_line] + lines[5:]) + "\n")
        with pytest.raises(FileFormatError, match=f"{name}: line 6: expected 'index x y z'"):
            load_landmarks(tmp_path / name)
    with pytest.raises(FileFormatError, match="out.bnd: .bnd landmark files are read, not written"):
        save_landmarks(tmp_path / "out.bnd", lm)


def _write_lm3(path, landmarks, without=()):
    """``landmarks`` as a Bosphorus ``.lm3`` file, in a shuffled order, without the names ``without``."""
    order = [r for r in np.random.default_rng(0).permutation(len(landmarks)) if landmarks.names[r] not in without]
    body = "".join(f"{landmarks.names[r]}\n{' '.join(repr(float(c)) for c in landmarks.points[r])}\n" for r in order)
    path.write_text(f"# Landmark Points File (3D)\n\n{len(order)} landmarks:\n{body}")


def test_a_bosphorus_folder_builds_a_model_through_the_cli(tmp_path):
    """``torchmorph build`` on a Bosphorus-style folder: gzip-compressed .bnt range scans, each with
    an .lm3 of its visible landmarks, two lacking one each. Every scan is corresponded with the
    reference's landmarks it has, the missing ones listed per scan; the model keeps them all."""
    import gzip

    from torchmorph.cli import main
    from torchmorph.data import procedural_faces
    from torchmorph.io import load_model

    pop = procedural_faces(3, seed=7)
    scans = tmp_path / "bosphorus"
    scans.mkdir()
    lacks = {"bs001": ["chin"], "bs002": ["left_ear"]}
    for i in range(3):
        _, sim, xyz, valid = _frontal_range_scan(pop, i)
        _write_bnt(tmp_path / "x.bnt", xyz, valid)
        (scans / f"bs00{i}.bnt.gz").write_bytes(gzip.compress((tmp_path / "x.bnt").read_bytes()))
        _write_lm3(scans / f"bs00{i}.lm3", sim.landmarks, lacks.get(f"bs00{i}", []))
    assert main(["build", "--scans", str(scans), "--out", str(tmp_path / "model"), "--reference", "bs000",
                 "--no-progress"]) == 0
    metrics = json.loads((tmp_path / "model" / "metrics.json").read_text())
    assert metrics["scans"] == 3 and metrics["skipped"] == {} and metrics["landmarks_missing"] == lacks
    assert min(metrics["coverage_per_scan"]) > 0.8
    residuals = {n: np.load(tmp_path / "model" / "correspondence" / f"{n}.npz")["landmark_residuals"].shape[0]
                 for n in ("bs000", "bs001", "bs002")}
    assert residuals == {"bs000": 23, "bs001": 22, "bs002": 22}
    assert set(load_model(tmp_path / "model" / "model.pt").landmark_names) == set(pop.landmarks(0).names)


def test_a_bosphorus_folder_corresponds_through_the_cli(tmp_path):
    """A Bosphorus-style folder (a frontal range scan as a gzip-compressed .bnt, its visible
    landmarks in an .lm3 in another order, one left out) corresponds through ``torchmorph
    correspond`` onto a named reference: found by stem, matched by name, near the truth."""
    import gzip

    from torchmorph.cli import main

    pop, sim, xyz, valid = _frontal_range_scan()
    scans = tmp_path / "bosphorus"
    scans.mkdir()
    _write_bnt(tmp_path / "bs001.bnt", xyz, valid)
    (scans / "bs001.bnt.gz").write_bytes(gzip.compress((tmp_path / "bs001.bnt").read_bytes()))
    _write_lm3(scans / "bs001.lm3", sim.landmarks, ["chin"])
    save_mesh(tmp_path / "ref.ply", pop.mesh(0))
    save_landmarks(tmp_path / "ref.json", pop.landmarks(0))
    assert main(["correspond", "--reference", str(tmp_path / "ref.ply"), "--scans", str(scans), "--out",
                 str(tmp_path / "out"), "--no-progress"]) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert list(summary["scans"]) == ["bs001"]
    d = np.load(tmp_path / "out" / "bs001.npz")
    truth = sim.transform.apply(pop.vertices[1][None].double())[0].numpy()
    err = np.linalg.norm(d["points"] - truth, axis=-1)[d["valid"]]
    assert d["valid"].mean() > 0.9 and err.mean() < 1.5
