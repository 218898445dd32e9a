import math
import pytest
import torch

from torchmorph import Mesh
from torchmorph.align import SimilarityTransform
from torchmorph.data import load_sfm, simulate_scan
from torchmorph.errors import DegenerateError, LandmarkError, MeshError, NonFiniteError
from torchmorph.evaluate.reconstruction import cut_scan, observed_vertices, split_errors
from torchmorph.fit import coefficient_posterior, fit_points, fit_scan, fit_scans
from torchmorph.io import load_sfm_model
from torchmorph.ops import SurfaceIndex

from conftest import assert_moves_every_tensor, random_rotation


def _scan_of_model_face(data, k=20, seed=0):
    m = load_sfm_model(data / "sfm" / "sfm_shape_3448.npz").truncate(k)
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(1, k, generator=g)
    x = m(c)[0]
    T = SimilarityTransform(torch.tensor([0.001]), random_rotation(1, g).float(), torch.tensor([[0.1, 0.2, 0.3]]))
    return m, x, T, c[0]


def test_coefficient_posterior_with_vertex_observations_matches_model_posterior(data):
    m = load_sfm_model(data / "sfm" / "sfm_shape_3448.npz").truncate(10).double()
    ids = torch.tensor([3, 100, 2000, 3000])
    y = m.mean[ids] + 3.0
    mu, _ = coefficient_posterior(m, torch.tensor([[1.0, 0.0, 0.0]]).expand(4, 3).double(),
                                  ids[:, None].expand(4, 3), y, noise_variance=0.5)
    post = m.posterior(ids, y, 0.5)
    assert torch.allclose(m(mu[None])[0], post.mean, atol=1e-8)


def test_fit_points_without_pose_is_the_model_posterior(data):
    """Known correspondences, pose fixed: one Gauss-Newton step is the exact linear posterior."""
    m = load_sfm_model(data / "sfm" / "sfm_shape_3448.npz").truncate(10).double()
    ids = torch.tensor([3, 100, 500, 2000, 3000])
    y = m.mean[ids] + torch.randn(5, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    r = fit_points(m, ids, y, noise_std=0.7, update_pose=False)
    post = m.posterior(ids, y, 0.49)
    assert torch.allclose(r.reconstruction, post.mean, atol=1e-8)
    # the posterior spread: stddev of each vertex's position, summed over the coordinates
    var = post.components.square().mul(post.stddev[:, None, None].square()).sum(0).sum(-1)
    assert torch.allclose(r.reconstruction_stddev, var.sqrt(), atol=1e-8)


def test_fit_points_recovers_pose_and_shape(data):
    m, x, T, c = _scan_of_model_face(data)
    y = T.apply(x[None])[0]
    ids = torch.arange(0, m.num_vertices, 7)
    r = fit_points(m.double(), ids, y[ids].double(), noise_std=1e-3)
    assert float((r.reconstruction - y.double()).norm(dim=-1).max()) / 0.001 < 1e-3      # mm
    assert torch.allclose(r.transform.scale.double(), T.scale.double(), rtol=1e-6)
    with pytest.raises(LandmarkError, match="points for"):
        fit_points(m, ids, y[:5])


def test_fit_points_with_normals_observes_only_normal_offsets(data):
    """Point-to-plane, pose fixed: one step is the closed-form posterior of the normal offsets,
    and sliding the points along their planes changes nothing."""
    m = load_sfm_model(data / "sfm" / "sfm_shape_3448.npz").truncate(10).double()
    g = torch.Generator().manual_seed(1)
    ids = torch.arange(0, m.num_vertices, 11)
    y = m.mean[ids] + torch.randn(ids.numel(), 3, generator=g, dtype=torch.float64)
    n = torch.nn.functional.normalize(torch.randn(ids.numel(), 3, generator=g, dtype=torch.float64), dim=-1)
    r = fit_points(m, ids, y, noise_std=0.5, update_pose=False, normals=n)
    Q = m.components * m.stddev[:, None, None]
    a = torch.einsum("kmd,md->mk", Q[:, ids], n)
    rhs = a.T @ ((y - m.mean[ids]) * n).sum(-1) / 0.25
    c = torch.linalg.solve(torch.eye(10, dtype=torch.float64) + a.T @ a / 0.25, rhs)
    assert torch.allclose(r.coefficients, c, atol=1e-8)
    slide = torch.linalg.cross(n, torch.randn(ids.numel(), 3, generator=g, dtype=torch.float64), dim=-1)
    r2 = fit_points(m, ids, y + 5.0 * slide, noise_std=0.5, update_pose=False, normals=n)
    assert torch.allclose(r2.reconstruction, r.reconstruction, atol=1e-8)
    with pytest.raises(LandmarkError, match="normals for"):
        fit_points(m, ids, y, normals=n[:5])


def test_surface_oracle_recovers_a_face_in_the_span(data):
    """The true surface of an in-span face, its normal offsets alone, pins pose and shape; a
    face outside the span is recovered no better than with known correspondences."""
    from torchmorph.evaluate.reconstruction import oracle_posterior, surface_oracle_posterior

    m, x, T, c = _scan_of_model_face(data)
    m = m.double()
    y = T.apply(x.double()[None])[0]
    ids = torch.arange(m.num_vertices)
    rec = surface_oracle_posterior(m, ids, y, noise_std=1e-3)
    assert float((rec - y).norm(dim=-1).max()) / 0.001 < 1e-2                     # mm
    # outside the span (a 5-component model of the 20-component face)
    m5 = m.truncate(5)
    e_point = (oracle_posterior(m5, ids, y, 0.3 * 0.001) - y).norm(dim=-1).mean()
    e_plane = (surface_oracle_posterior(m5, ids, y, 0.3 * 0.001) - y).norm(dim=-1).mean()
    assert e_plane >= e_point


def test_fit_complete_and_half_scans(data):
    m, x, T, c = _scan_of_model_face(data)
    scan = Mesh(T.apply(x[None])[0], m.faces)
    lm = T.apply(x[m.landmark_ids][None])[0]
    r = fit_scan(m, scan, lm, noise_std=0.1, max_iter=20)
    err = (r.reconstruction - scan.vertices).norm(dim=-1) / 0.001           # mm
    assert float(err.max()) < 0.1 and r.converged
    assert torch.allclose(r.coefficients, c, atol=1e-2)
    assert r.reconstruction_stddev.shape == (m.num_vertices,)
    assert_moves_every_tensor(r)
    cloud = fit_scan(m, Mesh(scan.vertices, m.faces[:0]), lm, noise_std=0.1, max_iter=20)   # points, no faces
    assert float(((cloud.reconstruction - scan.vertices).norm(dim=-1) / 0.001).max()) < 0.1
    # half scan (subject's left removed, its vertices too): the missing half is recovered
    half, kept, _ = cut_scan(scan, x, "left_half")
    lm_ok = x[m.landmark_ids][:, 0] < 0
    r2 = fit_scan(m, half, lm[lm_ok], m.landmark_ids[lm_ok], noise_std=0.5, max_iter=20)
    miss = x[:, 0] > 10
    e_fit = ((r2.reconstruction - scan.vertices).norm(dim=-1) / 0.001)[miss].mean()
    mean_shape = r2.transform.apply(m.mean[None])[0]
    e_mean = ((mean_shape - scan.vertices).norm(dim=-1) / 0.001)[miss].mean()
    assert float(e_fit) < 0.1 < float(e_mean)
    # uncertainty: larger where nothing was seen
    assert float(r2.reconstruction_stddev[miss].mean()) > 1.1 * float(r2.reconstruction_stddev[x[:, 0] < -10].mean())
    assert bool((x[kept][:, 0] < 0).all()) and half.num_vertices < 0.6 * m.num_vertices   # the scan really is half


def test_fit_scan_of_a_resampled_surface(data):
    """A scanner samples the face anew (correspondence unknown): still recovered < 0.1 mm."""
    sfm = load_sfm(data / "sfm" / "sfm_shape_3448.npz")
    m = sfm.model().truncate(20)
    x = sfm.sample(1, seed=4, n_components=20)[0]
    s = simulate_scan(Mesh(x, sfm.faces), sfm.control_landmarks(x), n_angles=256, n_heights=256, seed=1,
                      rotation_deg=20, scale=(0.9, 1.1), translation=30)
    ids = sfm.control_vertex_ids()
    r = fit_scan(m, s.mesh, s.landmarks.points, ids, noise_std=0.1)
    truth = s.transform.apply(x.double()[None])[0]
    seen = observed_vertices(truth, Mesh(s.true_points(Mesh(x, sfm.faces)), s.mesh.faces), 1.0)
    e = split_errors(r.reconstruction, truth, seen, s.transform)
    assert e["observed_mean"] < 0.1 and e["missing_mean"] < 0.2


def test_fit_scan_bad_input(data):
    m, x, T, _ = _scan_of_model_face(data, k=5)
    lm = x[m.landmark_ids].clone()
    lm[2, 1] = float("nan")
    with pytest.raises(NonFiniteError, match="scan landmarks contains 1 NaN"):
        fit_scan(m, Mesh(x, m.faces), lm)
    with pytest.raises(LandmarkError, match="scan landmarks for"):
        fit_scan(m, Mesh(x, m.faces), x[:3])
    with pytest.raises(DegenerateError, match="scan landmarks: all"):
        fit_scan(m, Mesh(x, m.faces), x[m.landmark_ids[:1]].expand(m.landmark_ids.shape[0], 3))
    tip = x[m.landmark_ids[:1]]                 # landmarks in metres on a scan in mm, shrunk onto a landmark
    with pytest.raises(LandmarkError, match="span .* times as much; landmarks in other units"):
        fit_scan(m, Mesh(x, m.faces), tip + (x[m.landmark_ids] - tip) / 1000)
    # in cm: their extent passes, and a fit's landmarks may lie beyond a partial scan's border
    # (not checked against its surface), so the fit runs, and says that its pose matched almost nothing
    with pytest.raises(MeshError, match="scan points match the model.*check the pose/landmarks"):
        fit_scan(m, Mesh(x, m.faces), tip + (x[m.landmark_ids] - tip) / 10)
    for bad in (dict(noise_std=0.0), dict(noise_std=-1.0), dict(noise_std=float("nan")), dict(regularization=-1.0),
                dict(outlier_threshold=0.0), dict(max_normal_angle=0.0)):
        with pytest.raises(ValueError, match=f"{next(iter(bad))} must be"):     # not a NaN deep inside the fit
            fit_scan(m, Mesh(x, m.faces), x[m.landmark_ids], **bad)
    with pytest.raises(LandmarkError, match=r"model landmark ids must lie in \[0, "):
        fit_scan(m, Mesh(x, m.faces), x[m.landmark_ids], m.landmark_ids + m.num_vertices)
    with pytest.raises(LandmarkError, match=r"vertex ids must lie in \[0, "):
        fit_points(m, m.landmark_ids - m.num_vertices - 1, x[m.landmark_ids])
    far = Mesh(x + 1e4, m.faces)
    with pytest.raises(MeshError, match="match the model"):
        fit_scan(m, far, x[m.landmark_ids], outlier_threshold=1.0)


def test_fit_scan_reports_swapped_landmarks(data):
    """Landmarks given to a fit are checked as a correspondence checks them: a swapped pair of
    rows is named (with the model's landmark names), correct ones pass silently."""
    import warnings

    from torchmorph.errors import LandmarkWarning

    m, x, T, _ = _scan_of_model_face(data, seed=3)
    scan = Mesh(T.apply(x[None])[0], m.faces)
    lm = T.apply(x[m.landmark_ids][None])[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error", LandmarkWarning)
        fit_scan(m, scan, lm, max_iter=2)
    swapped = lm.clone()
    swapped[[0, 3]] = swapped[[3, 0]]
    names = m.landmark_names
    with pytest.warns(LandmarkWarning, match=f"the model's .*row 0 \\({names[0]}\\) .*row 3 \\({names[3]}\\) "):
        fit_scan(m, scan, swapped, max_iter=2)
    sub = m.landmark_ids[:30]                                                  # a subset keeps its names
    with pytest.warns(LandmarkWarning, match=f"row 0 \\({names[0]}\\) .*row 3 \\({names[3]}\\) "):
        fit_scan(m, scan, swapped[:30], sub, max_iter=2)
    with pytest.warns(LandmarkWarning, match="^scan 1: scan landmarks: 2 lie far"):      # a batch names the scan
        fit_scans(m, [scan, scan], [lm, swapped], max_iter=2)


def test_coarse_align_recovers_a_similarity_in_any_pose(data):
    """No landmarks: a face turned by any rotation, scaled and moved is found again."""
    from torchmorph.align import coarse_align, cube_rotations

    G = cube_rotations()
    assert G.shape == (24, 3, 3) and torch.allclose(torch.linalg.det(G), torch.ones(24, dtype=G.dtype))
    assert torch.unique(G.reshape(24, 9), dim=0).shape[0] == 24
    m = load_sfm_model(data / "sfm" / "sfm_shape_3448.npz").truncate(5).double()
    g = torch.Generator().manual_seed(3)
    for trial in range(3):
        R = random_rotation(1, g)
        T = SimilarityTransform(torch.tensor([1.7], dtype=torch.float64), R, torch.randn(1, 3, generator=g, dtype=torch.float64) * 100)
        y = T.apply(m.mean[None])[0]
        est = coarse_align(m.mean, y, seed=trial)
        assert float((est.apply(m.mean[None])[0] - y).norm(dim=-1).max()) < 1e-6 * 1.7 * 200
        assert abs(float(est.scale[0]) - 1.7) < 1e-8
    with pytest.raises(DegenerateError, match="coarse_align data: all"):
        coarse_align(m.mean, torch.ones(50, 3, dtype=torch.float64))


def test_coarse_align_finds_partial_scans_in_any_pose(data):
    """Half and lower-face scans in random poses: the pose comes within 15 mm (mean, over the
    template) of the truth, where the fit takes over. With the data's centroid put only on the
    template's (the 24 axis starts alone) a half face slides: 16-31 mm on these scans."""
    from scipy.spatial.transform import Rotation

    from torchmorph.align import coarse_align
    from torchmorph.structures import compute_vertex_normals

    f64 = torch.float64
    sfm = load_sfm(data / "sfm" / "sfm_shape_3448.npz")
    mean = sfm.model().mean.double()
    mean_n = compute_vertex_normals(mean, sfm.faces)
    errors = {}
    for seed in (1, 2):
        x = sfm.sample(1, seed=seed)[0]
        s = simulate_scan(Mesh(x, sfm.faces), sfm.control_landmarks(x), n_angles=160, n_heights=160, seed=seed)
        own = s.transform.inverse().apply(s.mesh.vertices.double()[None])[0]      # the face's own frame
        R = torch.from_numpy(Rotation.random(random_state=seed).as_matrix())
        X = SimilarityTransform(torch.tensor([1.3], dtype=f64), R[None], torch.tensor([[100.0, -50.0, 30.0]], dtype=f64))
        truth = s.transform.to(f64).compose(X)                                  # face -> moved scan
        for cut in ("left_half", "right_half", "lower_face"):
            part, _, _ = cut_scan(s.mesh, own, cut, seed=seed)
            v = X.apply(part.vertices.double()[None])[0]
            used = torch.unique(part.faces)
            n = compute_vertex_normals(v, part.faces)[used]
            est = coarse_align(mean, v[used], template_normals=mean_n, data_normals=n)
            d = (est.apply(mean[None])[0] - truth.apply(mean[None])[0]).norm(dim=-1).mean() / truth.scale[0]
            errors[seed, cut] = float(d)
    assert max(errors.values()) < 15.0, errors


def test_coarse_align_finds_a_face_inside_a_head():
    """Data that show more than the template: a procedural face with the back of a head and a
    neck around it, turned, scaled and moved. Pairing the data with the template (``"data"``,
    the only search before) blows the template up over the head; ``"auto"`` also pairs the
    template with the data and lands where Procrustes on the known correspondences puts it."""
    from scipy.spatial.transform import Rotation

    from torchmorph.align import coarse_align, procrustes
    from torchmorph.data import procedural_faces

    f64 = torch.float64
    pop = procedural_faces(2, seed=0, dtype=f64)
    template, face = pop.vertices[0], pop.vertices[1]
    w, h, d = (face[:, 0].max() - face[:, 0].min()), (face[:, 1].max() - face[:, 1].min()), face[:, 2].max()
    g = torch.Generator().manual_seed(0)
    u, c = torch.rand(6000, generator=g, dtype=f64) * 2 * math.pi, -torch.rand(6000, generator=g, dtype=f64)
    back = torch.stack([0.5 * w * (1 - c ** 2).sqrt() * u.cos(), 0.5 * h * (1 - c ** 2).sqrt() * u.sin(), 2 * d * c], 1)
    a, y = torch.rand(3000, generator=g, dtype=f64) * 2 * math.pi, -0.4 * h - torch.rand(3000, generator=g, dtype=f64) * h / 2
    neck = torch.stack([0.3 * w * a.cos(), y, 0.3 * w * a.sin() - 0.4 * d], 1)
    R = torch.from_numpy(Rotation.random(random_state=4).as_matrix())
    X = SimilarityTransform(torch.tensor([1.3], dtype=f64), R[None], torch.tensor([[100.0, -50.0, 30.0]], dtype=f64))
    head = X.apply(torch.cat([face, back, neck])[None])[0]
    best = procrustes(template[None], head[None, :face.shape[0]]).apply(template[None])[0]

    def off(subset):
        return float((coarse_align(template, head, subset=subset).apply(template[None])[0] - best).norm(dim=-1).mean())

    assert off("auto") < 5.0 < 100.0 < off("data")
    with pytest.raises(ValueError, match="subset"):
        coarse_align(template, head, subset="scan")


def _turned_sfm_scan(data, resolution: int):
    """``(sfm, 20-component model, face, scan)``: an SFM face scanned at ``resolution``² in a
    random pose (any rotation), scale (0.5-2) and position."""
    sfm = load_sfm(data / "sfm" / "sfm_shape_3448.npz")
    x = sfm.sample(1, seed=6, n_components=20)[0]
    s = simulate_scan(Mesh(x, sfm.faces), sfm.control_landmarks(x), n_angles=resolution, n_heights=resolution,
                      seed=2, rotation_deg=180, scale=(0.5, 2.0), translation=300)
    return sfm, sfm.model().truncate(20), x, s


def test_fit_scan_without_landmarks_in_any_pose(data):
    """A complete scan in a random pose and scale, no landmarks: coarse alignment, then the fit
    recovers the face as with landmarks."""
    sfm, m, x, s = _turned_sfm_scan(data, 256)
    r = fit_scan(m, s.mesh, noise_std=0.1)
    truth = s.transform.apply(x.double()[None])[0]
    seen = observed_vertices(truth, Mesh(s.true_points(Mesh(x, sfm.faces)), s.mesh.faces), 1.0)
    e = split_errors(r.reconstruction, truth, seen, s.transform)
    assert e["observed_mean"] < 0.1 and e["missing_mean"] < 0.2


def test_fit_scan_starts_from_a_given_pose(data, monkeypatch):
    """``initial_pose`` replaces the landmark-free search (never called then): started from a
    coarse pose found without normals, or from a fit's own transform, the fit is the default
    fit (the scan is turned: from the identity it finds no match). A batch of poses is an
    error."""
    import torchmorph.fit.scan as fs

    _, m, _, s = _turned_sfm_scan(data, 128)
    default = fit_scan(m, s.mesh, noise_std=0.1)
    v = s.mesh.vertices.double()[torch.unique(s.mesh.faces)]
    pose = fs.coarse_align(m.mean.double(), v, template_normals=None, data_normals=None)
    monkeypatch.setattr(fs, "coarse_align", lambda *a, **k: pytest.fail("coarse_align called"))
    given = fit_scan(m, s.mesh, noise_std=0.1, initial_pose=pose)
    again = fit_scan(m, s.mesh, noise_std=0.1, initial_pose=default.transform)
    size = float(s.transform.scale[0])
    assert float((given.reconstruction - default.reconstruction).norm(dim=-1).max()) < 0.05 * size
    assert float((again.reconstruction - default.reconstruction).norm(dim=-1).max()) < 0.05 * size
    with pytest.raises(MeshError, match="only 0 scan points match"):
        fit_scan(m, s.mesh, noise_std=0.1, initial_pose=SimilarityTransform.identity(dtype=torch.float64))
    two = SimilarityTransform(pose.scale.repeat(2), pose.rotation.repeat(2, 1, 1), pose.translation.repeat(2, 1))
    with pytest.raises(ValueError, match="batch 1"):
        fit_scan(m, s.mesh, initial_pose=two)
    with pytest.raises(ValueError, match="initial poses"):
        fit_scans(m, [s.mesh, s.mesh], initial_poses=[pose])


def test_fit_scan_goes_on_while_its_residual_rises_mid_slide(data, monkeypatch):
    """From a poor start (turned by 27 degrees, 25 mm off) the residual rises once while the
    fit is still sliding into place (a step of 30+ mm): the fit must not stop there (it did, at
    15 mm mean error) but only once it has settled, at the face. The rise shows with every
    iteration on all the samples (``EARLY_FRACTION = 1``); with the default subsampling of the
    sliding iterations the fit must end at the face as well."""
    from scipy.spatial.transform import Rotation

    import torchmorph.fit.scan as fs

    sfm = load_sfm(data / "sfm" / "sfm_shape_3448.npz")
    m = sfm.model().truncate(20)
    x = sfm.sample(1, seed=4, n_components=20)[0]
    s = simulate_scan(Mesh(x, sfm.faces), sfm.control_landmarks(x), n_angles=200, n_heights=200, seed=4)
    f64 = torch.float64
    T0 = s.transform.to(f64)
    R = torch.tensor(Rotation.from_rotvec([0.0, 0.08, 0.35]).as_matrix(), dtype=f64)
    start = SimilarityTransform(T0.scale * 1.02, T0.rotation @ R[None], T0.translation + torch.tensor([[21.0, -14.0, 0.0]], dtype=f64))
    radius = float((m.mean - m.mean.mean(0)).norm(dim=-1).max())
    truth = s.transform.apply(x[None])[0]
    for fraction in (1.0, fs.EARLY_FRACTION):
        monkeypatch.setattr(fs, "EARLY_FRACTION", fraction)
        r = fit_scan(m, s.mesh, initial_pose=start, noise_std=0.5)
        rms, steps = [h["rms"] for h in r.history], [h["max_step"] for h in r.history]
        if fraction == 1.0:
            rose = [i for i in range(1, len(rms)) if rms[i] >= rms[i - 1]]
            assert rose and steps[rose[0]] > 2 * fs.SETTLED_STEP * radius     # the case the rule is for
        assert r.converged and steps[-1] <= fs.SETTLED_STEP * radius
        assert float((r.reconstruction - truth).norm(dim=-1).mean()) < 0.05 * float(s.transform.scale[0])


def test_fit_scan_of_a_scan_wound_the_other_way_equals_the_original(data):
    """Scanners and exporters differ in winding: the same scan with every face reversed (normals
    inward) gives the same fit, with landmarks and without (coarse alignment uses normals too)."""
    sfm = load_sfm(data / "sfm" / "sfm_shape_3448.npz")
    m = sfm.model().truncate(20)
    x = sfm.sample(1, seed=4, n_components=20)[0]
    s = simulate_scan(Mesh(x, sfm.faces), sfm.control_landmarks(x), n_angles=200, n_heights=200, seed=1,
                      rotation_deg=20)
    flipped = Mesh(s.mesh.vertices, s.mesh.faces[:, [0, 2, 1]])
    for lm, ids in ((s.landmarks.points, sfm.control_vertex_ids()), (None, None)):
        a = fit_scan(m, s.mesh, lm, ids, noise_std=0.1)
        b = fit_scan(m, flipped, lm, ids, noise_std=0.1)
        assert [h["matches"] for h in a.history] == [h["matches"] for h in b.history]
        assert torch.allclose(a.reconstruction, b.reconstruction, atol=1e-4)


def test_fit_scans_batch_equals_each_scan_alone(data):
    """Lockstep batch: scans that stop at different iterations, with different landmark sets
    (one without any), give what each gives alone; errors name the scan."""
    m, x, T, c = _scan_of_model_face(data, seed=1)
    scan = Mesh(T.apply(x[None])[0], m.faces)
    lm = T.apply(x[m.landmark_ids][None])[0]
    half, _, _ = cut_scan(scan, x, "left_half")
    keep = x[m.landmark_ids][:, 0] < 0
    m2, x2, T2, _ = _scan_of_model_face(data, seed=2)
    other = Mesh(T2.apply(x2[None])[0], m2.faces)
    scans, lms, ids = [scan, half, other], [lm, lm[keep], None], [m.landmark_ids, m.landmark_ids[keep], None]
    batch = fit_scans(m, scans, lms, ids, noise_std=0.2, max_iter=15, seed=5)
    assert len({len(r.history) for r in batch}) > 1                      # they stop at different iterations
    for i, (s_, l_, id_) in enumerate(zip(scans, lms, ids)):
        alone = fit_scan(m, s_, l_, id_, noise_std=0.2, max_iter=15, seed=5 + i)
        assert len(alone.history) == len(batch[i].history)
        assert torch.allclose(alone.reconstruction, batch[i].reconstruction, atol=1e-9, rtol=0)
        assert torch.allclose(alone.reconstruction_stddev, batch[i].reconstruction_stddev, atol=1e-9, rtol=0)
    with pytest.raises(LandmarkError, match="scan 1: "):
        fit_scans(m, [scan, half], [lm, lm[:3]])
    with pytest.raises(LandmarkError, match="2 scans but 1 landmark sets"):
        fit_scans(m, [scan, half], [lm])
    far = Mesh(x + 1e4, m.faces)
    with pytest.raises(MeshError, match="scan 1: fit_scan: only 0 scan points match"):
        fit_scans(m, [Mesh(x, m.faces), far], [x[m.landmark_ids]] * 2, outlier_threshold=1.0)
    # a flat list of ints is one id set for every scan
    flat = fit_scans(m, [scan, scan], [lm, lm], m.landmark_ids.tolist(), noise_std=0.2, max_iter=3)
    assert torch.allclose(flat[0].reconstruction, fit_scan(m, scan, lm, m.landmark_ids.tolist(), noise_std=0.2,
                                                           max_iter=3).reconstruction, atol=1e-9, rtol=0)
    with pytest.raises(ValueError, match="max_iter"):
        fit_scan(m, scan, lm, max_iter=0)


def test_split_errors_surface_distance_ignores_sliding():
    """Vertices slid along a plane: vertex error = the slide, surface error = 0 (away from the
    border, where nothing slides off); lifted off the plane, both see the lift."""
    n = 11
    u, v = torch.meshgrid(torch.arange(n, dtype=torch.float64), torch.arange(n, dtype=torch.float64), indexing="ij")
    truth = torch.stack([u.reshape(-1), v.reshape(-1), torch.zeros(n * n, dtype=torch.float64)], -1)
    i = torch.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).reshape(-1)
    faces = torch.cat([torch.stack([a, a + n, a + 1], -1), torch.stack([a + 1, a + n, a + n + 1], -1)])
    inner = (truth[:, :2] > 0.5).all(-1) & (truth[:, :2] < n - 1.5).all(-1)
    T = SimilarityTransform(torch.tensor([2.0], dtype=torch.float64), torch.eye(3, dtype=torch.float64)[None],
                            torch.zeros(1, 3, dtype=torch.float64))
    slid = truth + torch.tensor([0.3, 0.4, 0.0], dtype=torch.float64)
    surface = SurfaceIndex(truth, faces)
    e = split_errors(slid, truth, inner, T, surface)
    assert abs(e["observed_mean"] - 0.25) < 1e-9 and e["observed_surface_mean"] < 1e-9
    lifted = truth + torch.tensor([0.0, 0.0, 0.6], dtype=torch.float64)
    e = split_errors(lifted, truth, inner, T, surface)
    assert abs(e["observed_surface_mean"] - 0.3) < 1e-9 and abs(e["missing_surface_mean"] - 0.3) < 1e-9
    assert "observed_surface_mean" not in split_errors(lifted, truth, inner, T)


def test_fit_scan_matches_named_landmarks_to_the_models_names(data):
    from torchmorph import Landmarks

    m, x, T, _ = _scan_of_model_face(data, seed=3)
    scan = Mesh(T.apply(x[None])[0], m.faces)
    lm = Landmarks(T.apply(x[m.landmark_ids][None])[0], m.landmark_names)
    shuffled = lm.select(list(reversed(lm.names)))
    a = fit_scan(m, scan, lm, noise_std=0.2, max_iter=5)
    b = fit_scan(m, scan, shuffled, noise_std=0.2, max_iter=5)
    assert torch.allclose(a.reconstruction, b.reconstruction, atol=1e-6)
    with pytest.raises(LandmarkError, match="do not name the model's"):
        fit_scan(m, scan, lm.select(list(lm.names[1:])), max_iter=2)


def test_fit_scan_without_landmarks_tries_the_next_pose_when_it_does_not_converge(data, monkeypatch):
    """Without landmarks, a fit that has not converged after ``max_iter`` iterations from the
    coarse search's best pose starts again from the next one and keeps that fit where it
    converges with a clearly lower residual; a fit that converges from the best pose is not
    retried (its result equals that pose's own fit)."""
    from scipy.spatial.transform import Rotation

    import torchmorph.fit.scan as fs

    _, m, x, s = _turned_sfm_scan(data, 128)
    f64 = torch.float64
    good = s.transform.to(f64)
    R = torch.tensor(Rotation.from_rotvec([0.0, 1.2, 0.0]).as_matrix(), dtype=f64)
    bad = SimilarityTransform(good.scale, good.rotation @ R[None], good.translation)     # turned 69 degrees
    truth = s.transform.apply(x[None])[0]
    size = float(s.transform.scale[0])

    def poses(*order):
        T = SimilarityTransform(*(torch.cat([getattr(t, k) for t in order]) for k in ("scale", "rotation", "translation")))
        return lambda *a, **k: T[:k.get("candidates", 1)]

    monkeypatch.setattr(fs, "coarse_align", poses(bad, good, bad))
    r = fit_scan(m, s.mesh, noise_std=0.1, max_iter=8)
    assert r.converged and {h["start"] for h in r.history} == {1}
    assert float((r.reconstruction - truth).norm(dim=-1).mean()) < 0.05 * size
    stuck = fit_scan(m, s.mesh, noise_std=0.1, max_iter=8, initial_pose=bad)       # a given pose: no retry
    assert not stuck.converged and float((stuck.reconstruction - truth).norm(dim=-1).mean()) > 0.5 * size
    monkeypatch.setattr(fs, "coarse_align", poses(good, bad, bad))
    first = fit_scan(m, s.mesh, noise_std=0.1, max_iter=8)
    assert first.converged and {h["start"] for h in first.history} == {0}
    alone = fit_scan(m, s.mesh, noise_std=0.1, max_iter=8, initial_pose=good)
    assert torch.equal(first.reconstruction, alone.reconstruction)


def test_predict_landmarks_puts_the_models_landmarks_on_the_scan():
    """A model of procedural faces (exact correspondences) fitted without landmarks to scans of
    a held-out face: its landmarks land on the scan near the true points; on a half scan those
    of the missing half are left out (named), and every kept one lies on the scan's surface."""
    from torchmorph.data import procedural_faces
    from torchmorph.fit import predict_landmarks
    from torchmorph.model import fit_pca

    pop = procedural_faces(14, seed=3, resolution=40)
    t = pop.topology
    model = fit_pca(pop.vertices[:12], t.faces, landmark_ids=torch.as_tensor(t.landmark_ids),
                    landmark_names=t.landmark_names)
    s = simulate_scan(pop.mesh(13), pop.landmarks(13), n_angles=160, n_heights=160, seed=13)
    truth = s.transform.apply(pop.landmarks(13).points[None].double())[0]
    whole = predict_landmarks(model, s.mesh, noise_std=1.0)
    assert whole.landmarks.names == t.landmark_names and whole.off_scan == [] and bool(whole.on_scan.all())
    err = (whole.landmarks.points.double() - truth).norm(dim=-1)
    assert float(err.mean()) < 0.6 and float(err.max()) < 2.0          # mm; the faces differ by ~5-8 mm there
    again = predict_landmarks(model, s.mesh, result=whole.fit)           # a given fit is used, not redone
    assert torch.equal(again.landmarks.points, whole.landmarks.points) and again.fit is whole.fit
    half, _, _ = cut_scan(s.mesh, s.true_points(pop.mesh(13)), "left_half")
    part = predict_landmarks(model, half, noise_std=1.0)
    gone = set(part.off_scan)
    assert {"left_ear", "left_eye_outer", "left_brow_outer"} <= gone and not gone & {"right_ear", "right_eye_outer"}
    assert part.landmarks.names == tuple(n for n in t.landmark_names if n not in gone)
    on_surface = SurfaceIndex(half.vertices.double(), half.faces).query(part.landmarks.points.double()).distances
    assert float(on_surface.max()) < 1e-4
    err = (part.landmarks.points.double() - truth[part.on_scan]).norm(dim=-1)
    assert float(err.mean()) < 2.0
    with pytest.raises(LandmarkError, match="the model has no landmarks"):
        predict_landmarks(fit_pca(pop.vertices[:12], t.faces), s.mesh)
    with pytest.raises(MeshError, match="no faces"):
        predict_landmarks(model, Mesh(s.mesh.vertices, torch.zeros(0, 3, dtype=torch.long)))
    with pytest.raises(ValueError, match="max_distance must be positive"):
        predict_landmarks(model, s.mesh, result=whole.fit, max_distance=0.0)


def test_fit_defaults_follow_the_model_units(data):
    """The default noise and outlier cut are shares of the model's size, so a model and scan in
    metres or micrometres fit as in millimetres; a noise in mm given to a model in metres warns."""
    from torchmorph.errors import UnitsWarning
    from torchmorph.fit import fit_distances
    from torchmorph.fit.scan import NOISE_STD_SHARE, OUTLIER_SHARE
    from torchmorph.model import PCAModel

    m, x, _, _ = _scan_of_model_face(data, k=10, seed=2)
    half, _, _ = cut_scan(Mesh(x, m.faces), x, "left_half")
    lm_ok = x[m.landmark_ids][:, 0] < 0
    lm, ids = x[m.landmark_ids][lm_ok], m.landmark_ids[lm_ok]
    diag = Mesh(m.mean, m.faces).bounding_box_diagonal()
    assert fit_distances(m) == pytest.approx((NOISE_STD_SHARE * diag, OUTLIER_SHARE * diag))
    assert fit_distances(m, 0.5, 7.0) == (0.5, 7.0)

    def scaled(f):
        return (PCAModel(m.mean * f, m.components, m.stddev * f, m.faces, m.landmark_ids, m.landmark_names),
                Mesh(half.vertices * f, half.faces), lm * f)

    mm = fit_scan(m, half, lm, ids, max_iter=10)
    noise, cut = fit_distances(m)
    explicit = fit_scan(m, half, lm, ids, max_iter=10, noise_std=noise, outlier_threshold=cut)
    assert torch.equal(mm.reconstruction, explicit.reconstruction)          # the defaults are those values
    for f in (1e-3, 1e3):
        model, scan, lm_f = scaled(f)
        r = fit_scan(model, scan, lm_f, ids, max_iter=10)
        assert float(((r.reconstruction / f - mm.reconstruction).norm(dim=-1)).max()) < 5e-3        # mm
        assert len(r.history) == len(mm.history) and r.converged == mm.converged
    model, scan, lm_m = scaled(1e-3)
    with pytest.warns(UnitsWarning, match="times the model's size"):
        r = fit_scan(model, scan, lm_m, ids, max_iter=10, noise_std=1.0)   # 1 m on a 0.26 m face: the prior wins
    err = lambda rec: float((rec - x).norm(dim=-1).mean())   # noqa: E731
    assert err(mm.reconstruction) < 0.1 and err(r.reconstruction / 1e-3) > 10 * err(mm.reconstruction)


def test_model_with_landmarks_snaps_to_the_mean_and_refuses_others(data):
    from torchmorph import Landmarks
    from torchmorph.fit import model_with_landmarks

    m = load_sfm_model(data / "sfm" / "sfm_shape_3448.npz").truncate(5)
    ids = m.landmark_ids[:6]
    got = model_with_landmarks(m, Landmarks(m.mean[ids] + 0.2, tuple("abcdef")))
    assert torch.equal(got.landmark_ids, ids) and got.landmark_names == tuple("abcdef")
    assert torch.equal(got.mean, m.mean) and torch.equal(got.components, m.components)
    with pytest.raises(LandmarkError, match=r"lm.json: 1 of 6 lie off the model's mean .*\['c'\]"):
        model_with_landmarks(m, Landmarks(m.mean[ids] + torch.tensor([[0.0, 0, 0]] * 2 + [[0, 0, 40.0]] + [[0, 0, 0]] * 3),
                                          tuple("abcdef")), "lm.json")
    with pytest.raises(LandmarkError, match="two landmarks fall on one vertex"):
        model_with_landmarks(m, Landmarks(m.mean[ids[[0, 0, 1]]]))
