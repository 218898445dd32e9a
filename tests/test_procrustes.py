import math

import pytest
import torch

from torchmorph.align import SimilarityTransform, generalized_procrustes, procrustes, procrustes_rms
from torchmorph.errors import DegenerateWarning, LandmarkError, NonFiniteError, ShapeError

from conftest import random_rotation


def _random_similarity(B, gen):
    R = random_rotation(B, gen)
    s = torch.rand(B, generator=gen, dtype=torch.float64) * 2 + 0.5
    t = torch.randn(B, 3, generator=gen, dtype=torch.float64) * 10
    return SimilarityTransform(s, R, t)


@pytest.mark.parametrize("weighted", [False, True])
def test_recovers_random_similarity(gen, weighted):
    B, L = 8, 23
    x = torch.randn(B, L, 3, generator=gen, dtype=torch.float64)
    T = _random_similarity(B, gen)
    y = T.apply(x)
    w = torch.rand(B, L, generator=gen, dtype=torch.float64) + 0.1 if weighted else None
    est = procrustes(x, y, w)
    assert torch.allclose(est.scale, T.scale, atol=1e-6)
    assert torch.allclose(est.rotation, T.rotation, atol=1e-6)
    assert torch.allclose(est.translation, T.translation, atol=1e-6)
    assert torch.allclose(torch.linalg.det(est.rotation), torch.ones(B, dtype=torch.float64))


def test_weights_ignore_outliers(gen):
    x = torch.randn(1, 30, 3, generator=gen, dtype=torch.float64)
    T = _random_similarity(1, gen)
    y = T.apply(x)
    y[0, :5] += 100.0                                   # corrupted points get zero weight
    w = torch.ones(1, 30, dtype=torch.float64)
    w[0, :5] = 0
    est = procrustes(x, y, w)
    assert torch.allclose(est.rotation, T.rotation, atol=1e-9)
    assert torch.allclose(est.scale, T.scale, atol=1e-9)


def test_without_scaling_is_rigid(gen):
    x = torch.randn(4, 10, 3, generator=gen, dtype=torch.float64)
    T = _random_similarity(4, gen)
    T = SimilarityTransform(torch.ones(4, dtype=torch.float64), T.rotation, T.translation)
    est = procrustes(x, T.apply(x), scaling=False)
    assert torch.all(est.scale == 1)
    assert torch.allclose(est.rotation, T.rotation, atol=1e-9)


def test_reflection_refused_unless_allowed(gen):
    x = torch.randn(3, 12, 3, generator=gen, dtype=torch.float64)
    M = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    y = x @ M.T
    est = procrustes(x, y)
    assert torch.allclose(torch.linalg.det(est.rotation), torch.ones(3, dtype=torch.float64))
    assert bool((procrustes_rms(x, y, est) > 0.1).all())           # cannot fit a mirror image
    est_r = procrustes(x, y, allow_reflection=True)
    assert torch.allclose(torch.linalg.det(est_r.rotation), -torch.ones(3, dtype=torch.float64))
    assert torch.allclose(est_r.apply(x), y, atol=1e-9)


def test_transform_algebra(gen):
    x = torch.randn(5, 7, 3, generator=gen, dtype=torch.float64)
    A, B = _random_similarity(5, gen), _random_similarity(5, gen)
    assert torch.allclose(A.inverse().apply(A.apply(x)), x, atol=1e-10)
    assert torch.allclose(A.compose(B).apply(x), B.apply(A.apply(x)), atol=1e-10)
    hom = torch.cat([x, torch.ones(5, 7, 1, dtype=x.dtype)], -1)
    assert torch.allclose((hom @ A.to_matrix().transpose(1, 2))[..., :3], A.apply(x), atol=1e-10)
    ang = A.rotation_angle_degrees()
    assert bool(((ang >= 0) & (ang <= 180)).all())


def test_unbatched_input_and_dtype(gen):
    x = torch.randn(10, 3, generator=gen)
    T = _random_similarity(1, gen).to(torch.float32)
    est = procrustes(x, T.apply(x))
    assert est.scale.dtype == torch.float32 and est.rotation.shape == (1, 3, 3)
    assert torch.allclose(est.apply(x), T.apply(x), atol=1e-4)


def test_gradcheck(gen):
    x = torch.randn(2, 6, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    y = (x.detach() @ random_rotation(1, gen)[0].T * 1.3 + 0.2 * torch.randn(2, 6, 3, generator=gen,
                                                                              dtype=torch.float64))
    y.requires_grad_(True)

    def f(a, b):
        T = procrustes(a, b)
        return T.apply(a)

    assert torch.autograd.gradcheck(f, (x, y))


def test_bad_input():
    x = torch.randn(2, 5, 3)
    with pytest.raises(ShapeError):
        procrustes(x, torch.randn(2, 6, 3))
    with pytest.raises(ShapeError):
        procrustes(torch.randn(2, 5, 2), torch.randn(2, 5, 2))
    y = x.clone()
    y[0, 1, 2] = float("nan")
    with pytest.raises(NonFiniteError):
        procrustes(x, y)
    with pytest.raises(LandmarkError):
        procrustes(x[:, :2], x[:, :2])


def test_degenerate_input_warns():
    line = torch.linspace(0, 1, 6, dtype=torch.float64)[:, None] * torch.tensor([[1.0, 2.0, 3.0]],
                                                                                 dtype=torch.float64)
    with pytest.warns(DegenerateWarning, match="collinear"):
        procrustes(line, line + 1)
    same = torch.ones(6, 3, dtype=torch.float64)
    with pytest.warns(DegenerateWarning, match="coincident"):
        procrustes(same, torch.randn(6, 3, dtype=torch.float64))


def test_gpa_converges_to_shape_frame(gen):
    S, L = 20, 23
    base = torch.randn(L, 3, generator=gen, dtype=torch.float64) * 10
    noise = 0.05
    T = _random_similarity(S, gen)
    T.scale[0], T.rotation[0], T.translation[0] = 1.0, torch.eye(3, dtype=torch.float64), 0.0
    shapes = T.apply(base + noise * torch.randn(S, L, 3, generator=gen, dtype=torch.float64))
    res = generalized_procrustes(shapes, tol=1e-10)
    assert res.converged and res.iterations < 50
    # the mean is the base shape, in the frame of shapes[0] (= base's own frame here)
    err = (res.mean - base).norm(dim=-1).mean()
    assert err < 3 * noise / math.sqrt(S) * math.sqrt(3)
    assert torch.allclose(res.transforms.apply(shapes), res.aligned)
    spread = (res.aligned - res.mean).norm(dim=-1).mean()
    assert spread < 3 * noise * math.sqrt(3)
