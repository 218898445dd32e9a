import re

import numpy as np
import pytest
import torch

from torchmorph import Landmarks, Mesh
from torchmorph.clean import clean_mesh, spike_scores
from torchmorph.data import procedural_faces, simulate_scan
from torchmorph.errors import LandmarkError, MeshError
from torchmorph.io import load_landmarks, load_mesh


@pytest.fixture(scope="module")
def dirty_scan():
    pop = procedural_faces(1, seed=3)
    return simulate_scan(pop.mesh(0), pop.landmarks(0), n_angles=256, n_heights=256, spikes=0.004,
                         floating_pieces=3, holes=2, seed=5)


def _with_duplicates(mesh: Mesh, k: int = 50) -> Mesh:
    """Append exact copies of k vertices and re-point some faces to them."""
    v, f = mesh.vertices.clone(), mesh.faces.clone()
    ids = torch.arange(k) * 7
    v2 = torch.cat([v, v[ids]])
    remap = torch.arange(len(v))
    remap[ids] = len(v) + torch.arange(k)
    f[: len(f) // 2] = remap[f[: len(f) // 2]]
    return Mesh(v2, f)


def test_removes_spikes_floating_pieces_and_duplicates(dirty_scan):
    s = dirty_scan
    mesh = _with_duplicates(s.mesh)
    res = clean_mesh(mesh, s.landmarks)
    out = res.mesh
    v_in = s.mesh.vertices.double()
    # every cleaned vertex is an original good sample (spikes / floating pieces gone)
    from torchmorph.ops import nearest_neighbors
    nn = nearest_neighbors(out.vertices.double(), v_in)
    assert float(nn.distances.max()) < 1e-9
    kept_outliers = s.outlier[nn.indices].sum().item()
    assert kept_outliers == 0
    # duplicates merged: no two cleaned vertices coincide
    from scipy.spatial import cKDTree
    d, _ = cKDTree(out.vertices.double().numpy()).query(out.vertices.double().numpy(), k=2)
    assert d[:, 1].min() > 1e-9
    # the face is kept: nearly all good vertices survive
    good = (~s.outlier).sum().item()
    assert out.num_vertices >= 0.97 * good
    # one piece
    assert len(out.to_trimesh().split(only_watertight=False)) == 1
    steps = [st.name for st in res.report.steps]
    assert steps == ["merge_and_repair", "remove_spikes", "remove_small_components"]
    assert res.report.steps[0].vertices_after < res.report.steps[0].vertices_before   # merged duplicates
    assert all(st.seconds >= 0 for st in res.report.steps)


def test_spike_score_singles_out_the_spike():
    pop = procedural_faces(1, seed=0)
    m = pop.mesh(0)
    v = m.vertices.clone().double()
    normals = m.vertex_normals().double()
    i = 2000
    v[i] += 10.0 * normals[i]
    s = spike_scores(v, m.faces)
    assert int(s.argmax()) == i
    ring = torch.unique(m.faces[(m.faces == i).any(1)])
    ring = ring[ring != i]
    assert float(s[ring].max()) < 0.2 * float(s[i])


def test_crop_radius_removes_what_lies_beyond(dirty_scan):
    s = dirty_scan
    names = s.landmarks.names
    center = s.landmarks.points[names.index("nose_tip")].double()
    res = clean_mesh(s.mesh, s.landmarks.select(["nose_tip", "nasion", "chin"]),
                     crop_center="nose_tip", crop_radius=80.0)
    d = (res.mesh.vertices.double() - center).norm(dim=-1)
    assert float(d.max()) <= 80.0 + 1e-9
    d_in = (s.mesh.vertices.double() - center).norm(dim=-1)
    assert res.mesh.num_vertices < (d_in <= 80).sum() + 1      # nothing beyond was kept
    assert res.mesh.num_vertices > 0.9 * (d_in[~s.outlier] <= 80).sum() * 0.9
    assert [st.name for st in res.report.steps][1] == "crop"


def test_crop_plane(dirty_scan):
    s = dirty_scan
    res = clean_mesh(s.mesh, crop_planes=[((0.0, -50.0, 0.0), (0.0, 1.0, 0.0))])   # keep y >= -50
    assert float(res.mesh.vertices[:, 1].min()) >= -50.0


def test_landmark_cropped_away_raises(dirty_scan):
    """The error names the first landmark cut away, how far it lies, and the radius that keeps
    them all; that radius does."""
    import re

    s = dirty_scan
    with pytest.raises(LandmarkError, match="'right_ear'.*crop.*beyond crop_radius 60") as e:
        clean_mesh(s.mesh, s.landmarks, crop_center="nose_tip", crop_radius=60.0)
    radius = float(re.search(r"a radius of ([0-9.]+) keeps every landmark", str(e.value)).group(1))
    nose = s.landmarks.points[s.landmarks.names.index("nose_tip")]
    assert radius == pytest.approx(float((s.landmarks.points - nose).norm(dim=-1).max()), rel=1e-3)
    clean_mesh(s.mesh, s.landmarks, crop_center="nose_tip", crop_radius=radius * 1.001)


def test_landmark_off_the_scan_raises(dirty_scan):
    s = dirty_scan
    far = s.landmarks.points.clone()
    far[0] += torch.tensor([0.0, 0.0, 200.0])       # floating far off the face: not this scan's
    with pytest.raises(LandmarkError, match="right_ear.*off the scan's surface"):
        clean_mesh(s.mesh, Landmarks(far, s.landmarks.names))


def test_landmarks_in_other_units_shrunk_onto_the_surface_raise(dirty_scan):
    """Landmarks in cm on a scan in mm centred on its nose tip lie within the snapping tolerance
    of the surface; snapped, they would pass every later check. Most lie off it: an error."""
    s = dirty_scan
    tip = s.landmarks.points[s.landmarks.names.index("nose_tip")]
    mesh = Mesh(s.mesh.vertices - tip, s.mesh.faces)
    with pytest.raises(LandmarkError, match="the landmarks lie off their mesh's surface: the median one"):
        clean_mesh(mesh, Landmarks((s.landmarks.points - tip) / 10, s.landmarks.names))
    clean_mesh(mesh, Landmarks(s.landmarks.points - tip, s.landmarks.names))       # in mm: fine


def _patch_copy(mesh: Mesh, center, n_faces: int, shift) -> tuple:
    """The mesh with a copy of the ``n_faces`` faces nearest ``center`` moved by ``shift`` (a
    separate small piece), and the centroid of the copied face nearest ``center``."""
    v, f = mesh.vertices.double(), mesh.faces
    cen = v[f].mean(1)
    near = (cen - center).norm(dim=-1).argsort()[:n_faces]
    used, local = torch.unique(f[near], return_inverse=True)
    piece_v = v[used] + torch.as_tensor(shift, dtype=v.dtype)
    out = Mesh(torch.cat([v, piece_v]).to(mesh.vertices.dtype), torch.cat([f, local.reshape(-1, 3) + len(v)]))
    return out, cen[near[0]] + torch.as_tensor(shift, dtype=v.dtype)


def test_landmark_on_a_removed_piece_raises(dirty_scan):
    s = dirty_scan
    nose = s.landmarks.points[s.landmarks.names.index("nose_tip")].double()
    mesh, on_piece = _patch_copy(s.mesh, nose, 10, [0.0, 0.0, 40.0])     # 10 faces < 25: removed
    lm = s.landmarks.points.clone()
    lm[0] = on_piece.float()
    with pytest.raises(LandmarkError, match="right_ear.*removed part.*farther from it"):
        clean_mesh(mesh, Landmarks(lm, s.landmarks.names))


def test_landmark_in_a_hole_keeps_its_place_others_are_snapped(dirty_scan):
    """A landmark where the scan has a hole (the nose tip, 9 mm around it cut out) is off the
    surface through no fault of cleaning: it stays where it was picked, no error; landmarks on
    the surface are snapped onto it."""
    from torchmorph.ops import closest_point_on_mesh

    s = dirty_scan
    i = s.landmarks.names.index("nose_tip")
    v, f = s.mesh.vertices, s.mesh.faces
    hole = (v[f].mean(1) - s.landmarks.points[i]).norm(dim=-1) < 9.0
    mesh = Mesh(v, f[~hole])
    res = clean_mesh(mesh, s.landmarks)
    d = closest_point_on_mesh(s.landmarks.points.double(), mesh.vertices.double(), mesh.faces).distances
    tol = 0.02 * res.mesh.bounding_box_diagonal()
    assert float(d[i]) > tol                                               # off the surface ...
    assert torch.allclose(res.landmarks.points[i], s.landmarks.points[i], atol=1e-5)   # ... kept
    assert res.report.landmark_displacement[i] < 1e-5
    on = d <= tol
    after = closest_point_on_mesh(res.landmarks.points.double(), res.mesh.vertices.double(), res.mesh.faces)
    assert float(after.distances[on].max()) < 1e-5                          # the others: on the surface
    assert torch.allclose(torch.tensor(res.report.landmark_displacement, dtype=torch.float64)[on], d[on], atol=1e-4)


def test_vertex_id_landmarks_are_remapped(dirty_scan):
    s = dirty_scan
    mesh = _with_duplicates(s.mesh)
    ids = torch.tensor([100, 2000, 5000])
    lm = Landmarks.from_vertex_ids(mesh, ids)
    res = clean_mesh(mesh, lm)
    assert torch.allclose(res.mesh.vertices[res.landmarks.vertex_ids], mesh.vertices[ids])


def test_all_removed_raises():
    pop = procedural_faces(1, seed=0)
    with pytest.raises(MeshError, match="removed all"):
        clean_mesh(pop.mesh(0), crop_center=(0.0, 0.0, 1000.0), crop_radius=1.0)


def test_optional_steps_run(dirty_scan):
    res = clean_mesh(dirty_scan.mesh, fill_holes=200, target_vertices=8000, smooth_steps=3)
    names = [st.name for st in res.report.steps]
    assert names[-3:] == ["fill_holes", "decimate", "taubin_smooth"]
    assert 6000 < res.mesh.num_vertices < 10000
    res = clean_mesh(dirty_scan.mesh, target_vertices=8000, remesh="isotropic")
    assert 4000 < res.mesh.num_vertices < 16000


def test_an_unknown_remesh_fails_before_any_work(monkeypatch, dirty_scan):
    import torchmorph.clean.pipeline as pl

    def no_work(*a, **k):
        raise AssertionError("a step ran")

    monkeypatch.setattr(pl._State, "run", no_work)
    with pytest.raises(ValueError, match="remesh must be 'decimate' or 'isotropic', got 'quads'"):
        clean_mesh(dirty_scan.mesh, target_vertices=8000, remesh="quads")
    # a negative spike threshold would remove every vertex, a negative crop radius every landmark
    for kw, says in ((dict(spike_threshold=-3.0), "spike_threshold must be at least 0 (0 or None: off), got -3.0"),
                     (dict(crop_radius=-3.0, crop_center=(0.0, 0.0, 0.0)), "crop_radius must be positive, got -3.0"),
                     (dict(smooth_steps=-1, min_component_diameter=float("nan")),
                      "min_component_diameter must be at least 0 (0 or None: off), got nan; smooth_steps must be"),
                     (dict(min_component_diameter=1.5), "min_component_diameter is a share of the largest piece's "
                                                        "diameter, at most 1 (above, the largest piece goes too)"),
                     (dict(crop_radius=50.0), "crop_radius needs crop_center")):
        with pytest.raises(ValueError, match=re.escape(says)):
            clean_mesh(dirty_scan.mesh, **kw)


def test_real_scan_james_loses_fragments_keeps_landmarks(data):
    mesh = load_mesh(data / "menpo3d" / "james.obj")
    lm = load_landmarks(data / "menpo3d" / "james_landmarks_ibug68.npy")
    res = clean_mesh(mesh, lm)
    before = mesh.to_trimesh().split(only_watertight=False)
    after = res.mesh.to_trimesh().split(only_watertight=False)
    assert len(before) == 10 and len(after) == 1
    assert res.mesh.num_faces == 12177                    # the head, as the data README counts it
    assert max(res.report.landmark_displacement) < 0.5    # mm


def test_landmark_closest_points_search_only_nearby_faces_exactly(dirty_scan, gen):
    """A few points' closest points on a big scan (the landmarks' in cleaning), searched among
    the faces that can hold them, equal the search over every face (spikes and floating pieces
    included; points on, near and far off the surface), boundary flags included."""
    from torchmorph.ops import SurfaceIndex, closest_point_on_mesh
    from torchmorph.ops.closest_point import FEW_QUERY_FACES

    m = dirty_scan.mesh
    assert m.num_faces > FEW_QUERY_FACES
    base = m.vertices[torch.randint(0, m.num_vertices, (60,), generator=gen)].double()
    q = base + torch.randn(60, 3, generator=gen, dtype=torch.float64) * torch.logspace(-2, 1.5, 60)[:, None]
    got = closest_point_on_mesh(q, m.vertices.double(), m.faces)
    full = SurfaceIndex(m.vertices.double(), m.faces).query(q)
    assert torch.allclose(got.distances, full.distances, atol=1e-9)
    assert torch.allclose(got.points, full.points, atol=1e-6)          # ties (an edge, a vertex) agree in place
    assert torch.equal(got.on_boundary, full.on_boundary)
    assert torch.allclose(got.points, got.barycentric[:, :, None].mul(m.vertices.double()[m.faces[got.face_index]])
                          .sum(1), atol=1e-9)                          # face ids index the whole mesh
    # a vertex in no face, right at a query, is no surface: it must not shrink the search
    far = int(full.distances.argmax())                                 # ~ 10 mm off the surface
    stray = Mesh(torch.cat([m.vertices, q[far:far + 1].float()]), m.faces)
    got = closest_point_on_mesh(q[far:far + 1], stray.vertices.double(), stray.faces)
    assert float(full.distances[far]) > 5.0
    assert torch.allclose(got.distances, full.distances[far:far + 1], atol=1e-5)


def test_a_patch_wound_the_other_way_is_rewound():
    """A band of faces wound the other way round (normals inward there, as merged views can
    leave) comes back coherently wound: no edge is run the same way by both its faces, and the
    vertex normals agree with the intact scan's again. A coherent scan's faces are left alone."""
    from torchmorph.structures import compute_vertex_normals, winding_conflicts

    pop = procedural_faces(1, seed=3)
    scan = simulate_scan(pop.mesh(0), n_angles=160, n_heights=160, seed=2).mesh
    steps = dict(spike_threshold=None, min_component_faces=None, min_component_diameter=None)
    intact = clean_mesh(scan, **steps).mesh
    assert winding_conflicts(intact.faces.numpy()) == 0
    f = intact.faces.clone()
    x = intact.vertices[f].mean(1)[:, 0]
    band = x < float(x.min() + 0.3 * (x.max() - x.min()))
    f[band] = f[band][:, [0, 2, 1]]
    assert winding_conflicts(f.numpy()) > 50
    rewound = clean_mesh(Mesh(intact.vertices, f), **steps).mesh
    assert winding_conflicts(rewound.faces.numpy()) == 0 and rewound.num_faces == intact.num_faces
    n0 = compute_vertex_normals(intact.vertices, intact.faces)
    n1 = compute_vertex_normals(rewound.vertices, rewound.faces)
    agree = (n0 * n1).sum(-1)
    agree = agree * agree.median().sign()              # the whole piece may have come back reversed
    assert float((agree > 0.99).float().mean()) > 0.99
    again = clean_mesh(intact, **steps).mesh
    assert torch.equal(again.faces, intact.faces)


def test_winding_conflicts_counts_flipped_faces_not_repeated_ones():
    """Two faces sharing an edge, wound alike: no conflict; the same face again (also rotated)
    is a repeat, not a conflict; one of the two flipped: their shared edge conflicts."""
    from torchmorph.structures import winding_conflicts

    quad = np.array([[0, 1, 2], [0, 2, 3]])
    assert winding_conflicts(quad) == 0
    assert winding_conflicts(np.concatenate([quad, [[1, 2, 0]], [[0, 2, 3]]])) == 0
    assert winding_conflicts(np.array([[0, 1, 2], [0, 3, 2]])) == 1
    assert winding_conflicts(torch.tensor([[0, 1, 2], [0, 3, 2], [2, 0, 1]])) == 1
