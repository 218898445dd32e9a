import numpy as np
import pytest
import torch

from torchmorph import Mesh
from torchmorph.data import CONTROL_POINTS, load_sfm, midpoint_subdivision, procedural_faces, simulate_scan
from torchmorph.errors import FileFormatError, MeshError, MissingFileError
from torchmorph.ops import closest_point_on_mesh


def test_procedural_population_shares_topology():
    pop = procedural_faces(6, seed=1)
    assert pop.vertices.shape[0] == 6 and len(pop.topology.landmark_ids) == len(CONTROL_POINTS) == 23
    # same seed, same faces; different faces differ
    again = procedural_faces(6, seed=1)
    assert torch.equal(pop.vertices, again.vertices)
    assert float((pop.vertices[0] - pop.vertices[1]).norm(dim=-1).mean()) > 1.0
    # outward normals (+z) and smooth: no fold-overs
    m = pop.mesh(0).to_trimesh()
    assert m.is_winding_consistent
    assert (m.face_normals[:, 2] > -0.2).mean() > 0.99 and (m.area_faces * m.face_normals[:, 2]).sum() > 0
    lm = pop.landmarks(0)
    assert lm.names[8] == "nose_tip"
    # the nose tip is the most frontal control point, subject's right eye at x < 0
    assert int(lm.points[:, 2].argmax()) == 8
    assert float(lm.select(["right_eye_outer"]).points[0, 0]) < 0 < float(lm.select(["left_eye_outer"]).points[0, 0])


def test_a_face_grid_too_coarse_for_distinct_control_points_is_refused():
    """On 18 columns the nose tip and an alar point fall on one vertex (a degenerate landmark
    set the whole pipeline would trip over later); from 19 columns on (checked to 400) each has its own."""
    with pytest.raises(ValueError, match="18 columns is too coarse: control points 'nose_tip' and 'right_alar'"):
        procedural_faces(1, resolution=18)
    ids = procedural_faces(1, resolution=19).topology.landmark_ids
    assert len(set(ids.tolist())) == len(CONTROL_POINTS)


def test_sfm_loader_reproduces_eos_sample(data):
    sfm = load_sfm(data / "sfm" / "sfm_shape_3448.npz")
    c = torch.from_numpy(sfm.raw["eos_sample_coeffs"]).double()[None]
    sfm64 = type(sfm)(sfm.mean.double(), sfm.components.double(), sfm.eigenvalues.double(), sfm.faces,
                      sfm.landmarks_ibug68, sfm.contour_right, sfm.contour_left, sfm.raw)
    x = sfm64.decode(c)[0]
    assert float((x - torch.from_numpy(sfm.raw["eos_sample"]).double()).abs().max()) < 1e-3
    a, b = sfm.sample(3, seed=7), sfm.sample(3, seed=7)
    assert torch.equal(a, b) and a.shape == (3, 3448, 3)
    lm = sfm.control_landmarks()
    assert len(lm) == 23 and bool((lm.vertex_ids >= 0).all())


def test_sfm_loader_errors(tmp_path):
    with pytest.raises(MissingFileError):
        load_sfm(tmp_path / "nope.npz")
    np.savez(tmp_path / "bad.npz", mean=np.zeros((3, 3)))
    with pytest.raises(FileFormatError, match="missing arrays"):
        load_sfm(tmp_path / "bad.npz")


def test_subdivision_is_linear_and_on_the_surface(gen):
    pop = procedural_faces(3, seed=0, resolution=32, dtype=torch.float64)
    sub = midpoint_subdivision(pop.topology.faces, pop.topology.num_vertices, levels=2)
    x = sub(pop.vertices)
    assert x.shape[1] == sub.faces.max() + 1 and sub.faces.shape[0] == 16 * pop.topology.faces.shape[0]
    # linear: subdividing a combination is the combination of the subdivisions
    w = torch.tensor([0.2, -0.5, 1.3], dtype=torch.float64)
    assert torch.allclose(sub((w[:, None, None] * pop.vertices).sum(0)), (w[:, None, None] * x).sum(0))
    # the first N vertices are the originals; new ones lie on the original surface
    assert torch.equal(x[:, : pop.topology.num_vertices], pop.vertices)
    d = closest_point_on_mesh(x[0], pop.vertices[0], pop.topology.faces).distances
    assert float(d.max()) < 1e-10


@pytest.fixture(scope="module")
def source64():
    pop = procedural_faces(1, seed=2, dtype=torch.float64)
    return pop.mesh(0), pop.landmarks(0)


def test_scanner_ground_truth_is_exact(source64):
    src, lm = source64
    s = simulate_scan(src, lm, n_angles=300, n_heights=300, rotation_deg=30, scale=(0.001, 0.001),
                      translation=50, seed=3)
    truth = s.true_points(src)
    size = float((s.mesh.vertices.max(0).values - s.mesh.vertices.min(0).values).norm())
    assert float((truth - s.mesh.vertices).norm(dim=-1).max()) < 1e-5 * size
    assert abs(float(s.transform.scale[0]) - 0.001) < 1e-12
    assert torch.allclose(s.true_landmarks.points, s.transform.apply(lm.points), atol=1e-12)
    assert bool((s.barycentric >= 0).all()) and torch.allclose(s.barycentric.sum(-1), torch.ones(len(s.barycentric),
                                                                                               dtype=torch.float64))
    # every sample lies on the source surface (first hits, not interior points)
    back = s.transform.inverse().apply(s.mesh.vertices)
    assert float(closest_point_on_mesh(back, src.vertices, src.faces).distances.max()) < 1e-9


def test_scanner_samples_first_hits_along_rays(source64):
    src, _ = source64
    s = simulate_scan(src, n_angles=256, n_heights=200, seed=0)
    v = s.mesh.vertices
    # the vertical axis: default x centre, back plane of the source
    ax = 0.5 * (src.vertices[:, 0].min() + src.vertices[:, 0].max())
    az = src.vertices[:, 2].min()
    theta = torch.atan2(v[:, 0] - ax, v[:, 2] - az)
    col = ((theta + torch.pi) / (2 * torch.pi) * 256 - 0.5)
    assert float((col - s.grid_index[:, 1]).abs().max()) < 1e-6          # on the ray's angle
    # faces join grid neighbours only, and none spans a depth jump
    gi = s.grid_index[s.mesh.faces]                                        # (F, 3, 2)
    assert int((gi[..., 0].max(1).values - gi[..., 0].min(1).values).max()) <= 1


def test_scanner_corruptions(source64):
    src, lm = source64
    clean = simulate_scan(src, lm, n_angles=256, n_heights=256, seed=1)
    s = simulate_scan(src, lm, n_angles=256, n_heights=256, range_noise=0.2, holes=5, spikes=0.01,
                      floating_pieces=2, landmark_noise=1.0, seed=1)
    assert s.mesh.num_vertices < clean.mesh.num_vertices + 200
    assert int((s.source_face >= 0).sum()) < clean.mesh.num_vertices      # holes removed real samples
    n_float = int((s.source_face < 0).sum())
    assert n_float > 0 and bool(s.outlier[s.source_face < 0].all())
    spikes = s.outlier & (s.source_face >= 0)
    err = (s.true_points(src) - s.mesh.vertices).norm(dim=-1)
    good = ~s.outlier
    assert 0.1 < float(err[good].std()) / 0.2 < 2.0                       # noise of the set size (0.2)
    assert float(err[spikes].min()) > float(err[good].max())              # spikes stand out of the noise
    d = (s.landmarks.points - s.true_landmarks.points).norm(dim=-1)
    assert 0.5 < float(d.mean()) < 3.0                                     # ~1 mm picking noise
    # reproducible
    again = simulate_scan(src, lm, n_angles=256, n_heights=256, range_noise=0.2, holes=5, spikes=0.01,
                          floating_pieces=2, landmark_noise=1.0, seed=1)
    assert torch.equal(again.mesh.vertices, s.mesh.vertices)


def test_scanner_resolution_and_sfm_size(data):
    sfm = load_sfm(data / "sfm" / "sfm_shape_3448.npz")
    sub = midpoint_subdivision(sfm.faces, 3448, 2)
    x = sub(sfm.sample(1, seed=0))[0]
    assert 50_000 < x.shape[0] < 60_000
    s = simulate_scan(Mesh(x, sub.faces), sfm.control_landmarks(x), seed=0)
    assert 50_000 <= s.mesh.num_vertices <= 600_000
    assert len(s.mesh.to_trimesh().outline().entities) >= 1             # it has borders


def test_scanner_rejects_bad_source():
    with pytest.raises(MeshError):
        simulate_scan(Mesh(torch.zeros(3, 3), torch.zeros(0, 3, dtype=torch.long)))


def test_frontal_view_sees_the_front_only(data):
    from torchmorph.data import frontal_view
    from torchmorph.structures import compute_face_normals

    sfm = load_sfm(data / "sfm" / "sfm_shape_3448.npz")
    src = Mesh(sfm.mean, sfm.faces)
    nz = compute_face_normals(src.vertices.double(), src.faces)[:, 2]
    front = simulate_scan(src, **frontal_view(sfm.mean, 128), seed=0)
    ring = simulate_scan(src, n_angles=512, n_heights=128, seed=0)
    # every ray of the single view arrives within a few degrees of -z: no surface seen beyond
    # the incidence limit, and the sides of the head (seen by the turntable) are not captured
    assert float(nz[front.source_face].min()) > np.cos(np.radians(80 + 5))
    assert float((nz[ring.source_face] < 0.3).float().mean()) > 3 * float((nz[front.source_face] < 0.3).float().mean())
    cols = torch.unique(front.grid_index[:, 1]).numel()
    assert 100 <= cols <= 135                                             # ~128 columns across the face


def test_cut_scan(data):
    from torchmorph.evaluate.reconstruction import cut_scan

    sfm = load_sfm(data / "sfm" / "sfm_shape_3448.npz")
    src = Mesh(sfm.mean, sfm.faces)
    s = simulate_scan(src, n_angles=256, n_heights=256, seed=0)
    p = s.true_points(src)
    for cut, test in (("left_half", lambda q: q[:, 0] < 0), ("right_half", lambda q: q[:, 0] > 0),
                      ("lower_face", lambda q: q[:, 1] > -30)):
        part, ids, info = cut_scan(s.mesh, p, cut)
        assert bool(test(p[ids]).all()) and 0.2 < info["missing_fraction"] < 0.8
        assert torch.equal(torch.unique(part.faces), torch.arange(part.num_vertices))   # compact
        assert torch.equal(part.vertices, s.mesh.vertices[ids])
    fractions = [cut_scan(s.mesh, p, "blobs", seed=k)[2]["missing_fraction"] for k in range(5)]
    assert all(0.08 < f < 0.45 for f in fractions) and len(set(fractions)) == 5
    part, _, info = cut_scan(s.mesh, p, "complete")
    assert info["missing_fraction"] < 0.01 and part.num_faces == s.mesh.num_faces   # (isolated vertices go)
    with pytest.raises(ValueError, match="unknown cut"):
        cut_scan(s.mesh, p, "top")
