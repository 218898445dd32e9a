"""Foundation checks on the real face data in ../shared/data (skipped where it is absent)."""
import numpy as np
import pytest
import torch

from torchmorph.align import procrustes, procrustes_rms
from torchmorph.io import load_landmarks, load_mesh


def _sfm_landmarks(data):
    sfm = np.load(data / "sfm" / "sfm_shape_3448.npz")
    numbers = sfm["landmark_ibug_numbers"]                  # 1-based iBUG numbers
    return torch.from_numpy(sfm["mean"][sfm["landmark_vertex_ids"]]).double(), numbers - 1


def test_james_and_template_load(data):
    james = load_mesh(data / "menpo3d" / "james.obj")
    assert james.num_vertices == 6393 and james.num_faces == 12228
    template = load_mesh(data / "menpo3d" / "template.ply")
    assert template.num_vertices == 53349 and template.num_faces == 106111
    for name in ("james", "template"):
        lm = load_landmarks(data / "menpo3d" / f"{name}_landmarks_ibug68.npy")
        assert lm.points.shape == (68, 3)
    fran = load_mesh(data / "fran" / "fran_cut.ply")
    assert fran.num_vertices == 2205 and fran.num_faces == 4224


@pytest.mark.parametrize("name,scale,angle,rms", [("james", 0.9435, 8.1, 3.97),
                                                  ("template", 0.00105, 4.8, 4.67)])
def test_procrustes_onto_sfm_matches_published_fit(data, name, scale, angle, rms):
    target, rows = _sfm_landmarks(data)
    lm = load_landmarks(data / "menpo3d" / f"{name}_landmarks_ibug68.npy", dtype=torch.float64)
    source = lm.points[torch.from_numpy(rows)]
    T = procrustes(source, target)
    assert T.scale.item() == pytest.approx(scale, rel=5e-4)
    assert T.rotation_angle_degrees().item() == pytest.approx(angle, abs=0.05)
    assert procrustes_rms(source, target, T).item() == pytest.approx(rms, abs=0.005)


def test_fit_sfm_to_the_laser_scan_fran_wound_inward(data):
    """fran_cut, a real laser scan in metres in an arbitrary pose and without landmarks, has its
    faces wound inward (normals pointing into the head). fit_scan reads its normals reversed:
    the fit lies on the scan, at a plausible size (the README: a 0.106 x 0.154 x 0.123 m crop), and
    the same as for the scan rewound outward. (Before, every normal test failed and the fit
    collapsed onto a patch at ten times the scale.)"""
    from torchmorph import Mesh
    from torchmorph.fit import fit_scan
    from torchmorph.io import load_sfm_model
    from torchmorph.ops import SurfaceIndex
    from torchmorph.structures import orientation_sign

    fran = load_mesh(data / "fran" / "fran_cut.ply")
    model = load_sfm_model(data / "sfm" / "sfm_shape_3448.npz")
    assert orientation_sign(fran.vertices, fran.faces) == -1.0 == -orientation_sign(model.mean, model.faces)
    fits = [fit_scan(model, m, noise_std=4.0) for m in (fran, Mesh(fran.vertices, fran.faces[:, [0, 2, 1]]))]
    for r in fits:
        s = float(r.transform.scale[0])                                  # model mm -> scan metres
        assert 0.0008 < s < 0.0015
        d = SurfaceIndex(r.reconstruction.double(), model.faces).query(fran.vertices.double()).distances / s
        assert float(d.median()) < 1.5                                   # mm
    assert torch.allclose(fits[0].reconstruction, fits[1].reconstruction, atol=1e-6)


def test_fit_cli_takes_the_surrey_model_and_an_unnamed_ibug68_file(data, tmp_path):
    """``torchmorph fit --model sfm_shape_3448.npz``: the SFM's landmarks are iBUG-68 rows, so a
    scan's unnamed 68-row landmark file (james's) is read as rows 0-67 and poses the fit."""
    import json
    import shutil

    from torchmorph.cli import main
    from torchmorph.ops import SurfaceIndex

    shutil.copy(data / "menpo3d" / "james.obj", tmp_path / "james.obj")
    shutil.copy(data / "menpo3d" / "james_landmarks_ibug68.npy", tmp_path / "james.npy")
    out = tmp_path / "fit"
    assert main(["fit", str(tmp_path / "james.obj"), "--model", str(data / "sfm" / "sfm_shape_3448.npz"),
                 "--out", str(out), "--noise-std", "4", "--no-progress"]) == 0
    rec = json.loads((out / "summary.json").read_text())["scans"]["james"]
    assert rec["pose"] == "landmarks" and rec["rms_residual"] < 2.0
    fit = np.load(out / "james.npz")
    from torchmorph.io import load_sfm_model
    faces = load_sfm_model(data / "sfm" / "sfm_shape_3448.npz").faces
    james = load_mesh(data / "menpo3d" / "james.obj")
    d = SurfaceIndex(torch.from_numpy(fit["reconstruction"]).double(), faces).query(james.vertices.double()).distances
    assert float(d[d < 10].median()) < 1.5                  # mm: james's face lies on the fit


@pytest.mark.parametrize("cleaned", [False, True])
def test_fit_sfm_to_the_whole_head_james_without_landmarks(data, cleaned):
    """james.obj is a whole head (hair, neck, ears) and the SFM only a face, so pairing the
    scan's points with the model (coarse_align's ``subset="data"``) blows the model up over the
    head. ``"auto"`` also pairs the model's points with the scan and keeps the better residual:
    turned and scaled at random, the landmark-free fit lands where the landmarks put it, also
    once cleaned (a 58-vertex piece at the neck gone, which moves the reverse search's starts:
    with them pruned after 10 iterations, not 20, the face was lost in all 16 poses of a set,
    and in this one)."""
    from scipy.spatial.transform import Rotation

    from torchmorph import Landmarks, Mesh
    from torchmorph.align import coarse_align
    from torchmorph.fit import fit_scan
    from torchmorph.io import load_sfm_model
    from torchmorph.structures import compute_vertex_normals, orientation_sign

    model = load_sfm_model(data / "sfm" / "sfm_shape_3448.npz")
    james = load_mesh(data / "menpo3d" / "james.obj")
    if cleaned:
        from torchmorph.clean import clean_mesh

        james = clean_mesh(james).mesh
    lm = torch.from_numpy(np.load(data / "menpo3d" / "james_landmarks_ibug68.npy")).float()
    R = torch.from_numpy(Rotation.random(random_state=3).as_matrix()).float()
    head = Mesh(1.7 * james.vertices @ R.T + torch.tensor([40.0, -300.0, 25.0]), james.faces)
    lm = Landmarks(1.7 * lm @ R.T + torch.tensor([40.0, -300.0, 25.0]), tuple(f"ibug_{r}" for r in range(68)))
    with_lm = fit_scan(model, head, lm, noise_std=4.0)
    without = fit_scan(model, head, noise_std=4.0)
    gap = (without.reconstruction - with_lm.reconstruction).norm(dim=-1) / 1.7      # james's mm
    assert float(gap.mean()) < 3.0 and abs(float(without.transform.scale[0] / with_lm.transform.scale[0]) - 1) < 0.03
    # the scan-to-model search alone (the only one before) lands far off
    X, V = model.mean.double(), head.vertices.double()
    sign = orientation_sign(X, model.faces) * orientation_sign(V, head.faces)
    T = coarse_align(X, V, template_normals=compute_vertex_normals(X, model.faces),
                     data_normals=sign * compute_vertex_normals(V, head.faces), subset="data")
    assert float((T.apply(X[None])[0] - with_lm.transform.to(torch.float64).apply(X[None])[0]).norm(dim=-1).mean()) > 50


def test_predicted_landmarks_on_james_lie_near_his_annotation(data, tmp_path):
    """``fit --no-landmarks --write-landmarks`` with the Surrey Face Model on the real head: its
    iBUG landmarks, put on james's surface, lie nearer james's annotation than the mean shape's
    in the same pose: the fitted shape, not the pose alone, places them."""
    import shutil

    from torchmorph.cli import main

    shutil.copy(data / "menpo3d" / "james.obj", tmp_path / "james.obj")
    out = tmp_path / "fit"
    assert main(["fit", str(tmp_path / "james.obj"), "--model", str(data / "sfm" / "sfm_shape_3448.npz"),
                 "--out", str(out), "--noise-std", "3", "--no-landmarks", "--write-landmarks", "--no-progress"]) == 0
    got = load_landmarks(out / "landmarks" / "james.json")
    truth = load_landmarks(data / "menpo3d" / "james_landmarks_ibug68.npy").points.double()
    rows = [int(n.split("_")[1]) for n in got.names]
    assert len(rows) >= 45                                       # of the SFM's 50 rows
    err = (got.points.double() - truth[rows]).norm(dim=-1)
    # mm; measured 3.38 mean, 2.96 median (3.58, 3.07 before moving onto the surface); the mean shape in the
    # fit's pose: 4.73 and 4.49
    assert float(err.mean()) < 4.2 and float(err.median()) < 3.6


def test_a_weakly_regularised_fit_of_the_sfm_to_james_settles(data):
    """At noise 1 (the fit's default) the Surrey Face Model cannot match the real head james
    (its own residual there is about 4 mm), and the fit without landmarks swung by 13-21 mm every
    iteration for all 30, never converging. With its steps shortened after a rise of the
    residual (``STEP_SCALES``) it settles, with a lower residual than the swinging fit had."""
    from torchmorph.fit import fit_scan
    from torchmorph.io import load_sfm_model

    model = load_sfm_model(data / "sfm" / "sfm_shape_3448.npz")
    james = load_mesh(data / "menpo3d" / "james.obj")
    r = fit_scan(model, james, noise_std=1.0, max_iter=30)
    assert r.converged and len(r.history) < 30
    assert r.history[-1]["rms"] < 1.1                        # model units (mm); 1.13-1.41 while it swung
    assert min(h["step_scale"] for h in r.history) < 1       # it had to shorten its steps
