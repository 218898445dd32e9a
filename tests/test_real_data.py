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
