"""The mesh renderer behind the figures: which side a view sees, and what lies in front."""
import numpy as np
import pytest
import torch

from torchmorph.evaluate.figures import draw_mesh


def _render(vertices, faces, values, view):
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 2), dpi=50)
    ax.set_position([0, 0, 1, 1])
    draw_mesh(ax, vertices, faces, values=values, view=view, vmin=0.0, vmax=1.0, cmap="bwr")
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(float)
    plt.close(fig)
    return img


def _square(axis: int, at: float, half: float) -> np.ndarray:
    """4 corners of a square of side ``2 half`` across ``axis`` at coordinate ``at``."""
    u, v = [a for a in range(3) if a != axis]
    corners = np.zeros((4, 3))
    corners[:, axis] = at
    corners[:, u] = [-half, half, half, -half]
    corners[:, v] = [-half, -half, half, half]
    return corners


@pytest.mark.parametrize("view, axis", [("frontal", 2), ("profile", 0)])
def test_a_view_sees_the_nearer_of_two_layers_from_the_right_side(view, axis):
    """Two squares stacked along the view's axis (the face looks along +z, the profile is
    seen from the subject's left, +x): the one on the camera's side covers the other, whichever
    order the triangles come in. The frontal view once looked from behind the face."""
    near, far = _square(axis, 1.0, 1.0), _square(axis, 0.0, 1.0)
    quad = np.array([[0, 1, 2], [0, 2, 3]])
    for first_near in (True, False):
        pieces = (near, far) if first_near else (far, near)
        v = torch.from_numpy(np.concatenate(pieces))
        f = torch.from_numpy(np.concatenate([quad, quad + 4]))
        values = torch.tensor([1.0] * 4 + [0.0] * 4 if first_near else [0.0] * 4 + [1.0] * 4)   # near: red
        img = _render(v, f, values, view)
        centre = img[img.shape[0] // 2, img.shape[1] // 2]
        assert centre[0] > 100 and centre[2] < 0.5 * centre[0], (view, first_near, centre)


def test_frontal_view_puts_the_subjects_left_on_the_viewers_right():
    """A photo's convention: +x (the subject's left) on the right of the frontal view."""
    quad = np.array([[0, 1, 2], [0, 2, 3]])
    left = _square(2, 0.0, 0.5) + [1.0, 0.0, 0.0]                         # x in [0.5, 1.5]
    right = _square(2, 0.0, 0.5) - [1.0, 0.0, 0.0]
    v = torch.from_numpy(np.concatenate([left, right]))
    f = torch.from_numpy(np.concatenate([quad, quad + 4]))
    img = _render(v, f, torch.tensor([1.0] * 4 + [0.0] * 4), "frontal")
    row = img[img.shape[0] // 2]
    red = np.nonzero((row[:, 0] > 100) & (row[:, 2] < 0.5 * row[:, 0]))[0]
    assert red.size and red.min() > img.shape[1] // 2


def test_a_model_without_faces_is_drawn_as_points(tmp_path):
    """fit_pca without faces makes a model of points: drawn as points (mplot3d drew empty panels;
    this renderer's first version failed on the empty triangle list)."""
    from torchmorph.evaluate.figures import plot_error_map, plot_modes
    from torchmorph.model import fit_pca

    model = fit_pca(torch.randn(6, 300, 3, generator=torch.Generator().manual_seed(0)))
    assert model.faces.numel() == 0
    assert plot_modes(tmp_path / "modes.png", model).stat().st_size > 1000
    assert plot_error_map(tmp_path / "err.png", model.mean, model.faces, torch.rand(300)).stat().st_size > 1000
    img = _render(model.mean, model.faces, torch.ones(300), "frontal")
    assert (img.sum(-1) < 3 * 250).any()                     # the points are drawn, not a blank panel
