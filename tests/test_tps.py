import numpy as np
import pytest
import torch
from scipy.interpolate import RBFInterpolator

from torchmorph.align import fit_tps, fit_tps_smoothing, smoothing_objective
from torchmorph.errors import DegenerateError, LandmarkError, NonFiniteError, ShapeError


def _pair(gen, B=3, L=23, dtype=torch.float64, scale=1.0, offset=0.0):
    p = torch.randn(B, L, 3, generator=gen, dtype=dtype) * scale + offset
    q = p + 0.2 * scale * torch.randn(B, L, 3, generator=gen, dtype=dtype)
    return p, q


@pytest.mark.parametrize("kernel", ["cubic", "linear"])
@pytest.mark.parametrize("units", [(1.0, 0.0), (1e5, 3e5), (1e-3, 0.05)])
def test_interpolates_control_points(gen, kernel, units):
    p, q = _pair(gen, scale=units[0], offset=units[1])
    f = fit_tps(p, q, kernel=kernel)
    err = (f(p) - q).norm(dim=-1).max() / (q - q.mean(1, keepdim=True)).norm(dim=-1).max()
    assert err < 1e-6


def test_interpolates_in_float32(gen):
    p, q = _pair(gen, dtype=torch.float32, scale=100.0, offset=1000.0)
    f = fit_tps(p, q)
    rel = (f(p) - q).norm(dim=-1).max() / 100.0
    assert rel < 1e-4 and f(p).dtype == torch.float32


@pytest.mark.parametrize("kernel", ["cubic", "linear"])
def test_affine_map_has_zero_bending(gen, kernel):
    p = torch.randn(2, 15, 3, generator=gen, dtype=torch.float64)
    A = torch.randn(2, 3, 3, generator=gen, dtype=torch.float64) + 2 * torch.eye(3, dtype=torch.float64)
    b = torch.randn(2, 1, 3, generator=gen, dtype=torch.float64)
    q = p @ A.transpose(1, 2) + b
    f = fit_tps(p, q, kernel=kernel)
    assert f.weights.abs().max() < 1e-10
    assert f.bending_energy().abs().max() < 1e-18
    x = torch.randn(2, 100, 3, generator=gen, dtype=torch.float64) * 3
    assert torch.allclose(f(x), x @ A.transpose(1, 2) + b, atol=1e-9)
    # a non-affine warp bends
    g = fit_tps(p, q + 0.1 * torch.randn(q.shape, generator=gen, dtype=torch.float64), kernel=kernel)
    assert bool((g.bending_energy() > 1e-6).all())


@pytest.mark.parametrize("kernel", ["cubic", "linear"])
def test_matches_scipy_rbf_interpolator(gen, kernel):
    p, q = _pair(gen, B=2, L=30)
    x = torch.randn(2, 500, 3, generator=gen, dtype=torch.float64) * 1.5
    f = fit_tps(p, q, kernel=kernel)
    y = f(x)
    for b in range(2):
        ref = RBFInterpolator(p[b].numpy(), q[b].numpy(), kernel="cubic" if kernel == "cubic" else "linear",
                              degree=1)(x[b].numpy())
        rel = np.abs(y[b].numpy() - ref).max() / np.abs(ref).max()
        assert rel < 1e-8


@pytest.mark.parametrize("kernel", ["cubic", "linear"])
def test_regularization_matches_scipy_smoothing(gen, kernel):
    # scipy's smoothing adds lambda to K's diagonal in raw units, with its kernels r^3 and -r
    # (both with a positive bending energy); with the normalisation scale taken out the two agree.
    p, q = _pair(gen, B=1, L=25)
    f = fit_tps(p, q, regularization=0.5, kernel=kernel)
    s = f.scale[0].item()
    x = torch.randn(1, 200, 3, generator=gen, dtype=torch.float64)
    ref = RBFInterpolator(((p[0] - f.center[0]) / s).numpy(), q[0].numpy(), kernel=kernel, degree=1,
                          smoothing=0.5)(((x[0] - f.center[0]) / s).numpy())
    assert np.abs(f(x)[0].numpy() - ref).max() < 1e-8
    assert (f(p) - q).norm(dim=-1).max() > 1e-3        # no longer interpolates


def _affine_lstsq(x, y, w):
    X = torch.cat([torch.ones_like(x[..., :1]), x], -1)
    sw = w.sqrt()[..., None]
    return torch.linalg.lstsq(X * sw, y * sw).solution                   # (B, 4, 3)


@pytest.mark.parametrize("kernel", ["cubic", "linear"])
def test_regularization_smooths_toward_the_affine_fit(gen, kernel):
    """More regularization, less bending, for both kernels; at the limit the (weighted) affine
    least-squares fit, for fit_tps and for fit_tps_smoothing."""
    p, q = _pair(gen, B=2, L=30)
    energies = [float(fit_tps(p, q, regularization=lam, kernel=kernel).bending_energy().sum())
                for lam in (0.0, 0.1, 1.0, 10.0)]
    assert all(a > b for a, b in zip(energies, energies[1:]))
    x = torch.randn(2, 300, 3, generator=gen, dtype=torch.float64)
    y = x + 0.3 * torch.sin(2 * x)
    w = torch.rand(2, 300, generator=gen, dtype=torch.float64) + 0.1
    nodes = x[:, :40]
    smooth = [float(fit_tps_smoothing(nodes, x, y, weights=w, kernel=kernel, regularization=lam)
                    .bending_energy().sum()) for lam in (0.01, 0.1, 1.0, 10.0)]
    assert all(a > b for a, b in zip(smooth, smooth[1:]))
    X = torch.cat([torch.ones_like(x[..., :1]), x], -1)
    stiff = fit_tps_smoothing(nodes, x, y, weights=w, kernel=kernel, regularization=1e9)
    assert (stiff(x) - X @ _affine_lstsq(x, y, w)).abs().max() < 1e-5
    stiff = fit_tps(x, y, regularization=1e9, kernel=kernel)
    assert (stiff(x) - X @ _affine_lstsq(x, y, torch.ones_like(w))).abs().max() < 1e-5


@pytest.mark.parametrize("kernel", ["cubic", "linear"])
def test_smoothing_tps_on_its_own_pairs_is_the_regularized_tps(gen, kernel):
    """Nodes at the pairs' sources with unit weights: the same problem as fit_tps."""
    p, q = _pair(gen, B=2, L=20)
    x = torch.randn(2, 50, 3, generator=gen, dtype=torch.float64)
    for lam in (0.0, 0.3):
        a = fit_tps_smoothing(p, p, q, kernel=kernel, regularization=lam)
        b = fit_tps(p, q, kernel=kernel, regularization=lam)
        assert torch.allclose(a(x), b(x), atol=1e-8)


def test_smoothing_tps_ignores_zero_weight_pairs(gen):
    x = torch.randn(1, 200, 3, generator=gen, dtype=torch.float64)
    y = x + 0.2 * torch.randn(1, 200, 3, generator=gen, dtype=torch.float64)
    w = torch.ones(1, 200, dtype=torch.float64)
    w[:, 150:] = 0
    nodes = x[:, :30]
    a = fit_tps_smoothing(nodes, x, y, weights=w, regularization=0.2)
    b = fit_tps_smoothing(nodes, x[:, :150], y[:, :150], regularization=0.2)
    assert torch.allclose(a(x), b(x), atol=1e-9)


def test_chunked_evaluation_equals_one_chunk(gen):
    p, q = _pair(gen, B=2)
    x = torch.randn(2, 5000, 3, generator=gen, dtype=torch.float64)
    big = fit_tps(p, q, chunk_bytes=2**40)(x)
    small = fit_tps(p, q, chunk_bytes=1)(x)           # minimum chunk of 256 rows
    assert torch.allclose(big, small, atol=1e-12)


@pytest.mark.parametrize("kernel", ["cubic", "linear"])
def test_invert_returns_points(gen, kernel):
    p = torch.randn(2, 23, 3, generator=gen, dtype=torch.float64)
    q = p + 0.05 * torch.randn(2, 23, 3, generator=gen, dtype=torch.float64)   # a warp without folds
    f = fit_tps(p, q, kernel=kernel)
    x = torch.randn(2, 400, 3, generator=gen, dtype=torch.float64) * 0.8
    inv = f.invert(f(x))
    assert inv.converged
    assert (inv.points - x).norm(dim=-1).max() < 1e-8
    assert inv.residuals.max() < 1e-8
    # the paper's inverse TPS is only approximate between control points, exact at them
    approx = f.inverse()
    assert torch.allclose(approx(q), p, atol=1e-9)
    assert (approx(f(x)) - x).norm(dim=-1).max() > 10 * (inv.points - x).norm(dim=-1).max()


def test_jacobian_matches_autograd(gen):
    p, q = _pair(gen, B=1, L=12)
    for kernel in ("cubic", "linear"):
        f = fit_tps(p, q, kernel=kernel)
        x = torch.randn(1, 5, 3, generator=gen, dtype=torch.float64)
        J = f.jacobian(x)
        for n in range(5):
            ref = torch.autograd.functional.jacobian(lambda v: f(v[None, None])[0, 0], x[0, n])
            assert torch.allclose(J[0, n], ref, atol=1e-10)


def test_gradcheck(gen):
    p, q = _pair(gen, B=1, L=7)
    p.requires_grad_(True)
    q.requires_grad_(True)
    x = torch.randn(1, 9, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b, c: fit_tps(a, b)(c), (p, q, x))
    assert torch.autograd.gradcheck(lambda a, b, c: fit_tps(a, b, kernel="linear")(c), (p, q, x))
    # gradients are finite at the control points themselves (r = 0)
    y = fit_tps(p, q)(p)
    (g,) = torch.autograd.grad(y.sum(), p)
    assert torch.isfinite(g).all()


def test_degenerate_control_points(gen):
    p, q = _pair(gen, B=1, L=10)
    with pytest.raises(LandmarkError, match="at least 5"):
        fit_tps(p[:, :4], q[:, :4])
    flat = p.clone()
    flat[..., 2] = 0
    with pytest.raises(DegenerateError, match="coplanar"):
        fit_tps(flat, q)
    dup = p.clone()
    dup[0, 3] = dup[0, 7]
    with pytest.raises(DegenerateError, match="regularization"):
        fit_tps(dup, q)
    f = fit_tps(dup, q, regularization=1e-3)          # regularization makes it solvable
    assert torch.isfinite(f.weights).all()


def test_bad_input(gen):
    p, q = _pair(gen, B=1, L=10)
    with pytest.raises(ShapeError):
        fit_tps(p, q[:, :9])
    bad = q.clone()
    bad[0, 0, 0] = float("inf")
    with pytest.raises(NonFiniteError):
        fit_tps(p, bad)
    with pytest.raises(ValueError, match="kernel"):
        fit_tps(p, q, kernel="gaussian")
    with pytest.raises(ShapeError, match="batch"):
        fit_tps(p, q)(torch.randn(2, 5, 3, dtype=torch.float64))


@pytest.mark.parametrize("kernel", ["cubic", "linear"])
def test_smoothing_objective_is_minimal_at_the_smoothing_fit(gen, kernel):
    """fit_tps_smoothing minimises smoothing_objective: any other spline on the same nodes (fits at
    other stiffnesses, a shifted affine part) scores higher at the fit's own stiffness."""
    from dataclasses import replace

    x = torch.randn(2, 300, 3, generator=gen, dtype=torch.float64)
    y = x + 0.3 * torch.sin(2 * x)
    w = torch.rand(2, 300, generator=gen, dtype=torch.float64) + 0.1
    nodes = x[:, :40]
    best = fit_tps_smoothing(nodes, x, y, weights=w, kernel=kernel, regularization=0.1)
    e = smoothing_objective(best, x, y, w)
    for lam in (0.03, 0.3):
        other = replace(fit_tps_smoothing(nodes, x, y, weights=w, kernel=kernel, regularization=lam), regularization=0.1)
        assert bool((smoothing_objective(other, x, y, w) > e).all())
    shifted = replace(best, affine=best.affine + 1e-3)
    assert bool((smoothing_objective(shifted, x, y, w) > e).all())
    # unit weights by default; with no bending term the objective is the squared residual sum
    plain = replace(best, regularization=0.0)
    assert torch.allclose(smoothing_objective(plain, x, y), (best(x) - y).square().sum((-1, -2)))
