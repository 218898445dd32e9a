"""Downstream learning through PCAModel.forward (the experiment's training loop, run small)."""
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from downstream_learning import LandmarkRegressor, train  # noqa: E402

from torchmorph.io import load_sfm_model  # noqa: E402


def test_regressor_learns_through_the_decoder(data):
    model = load_sfm_model(data / "sfm" / "sfm_shape_3448.npz").truncate(10)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    out = train(model, steps=300, batch=32)
    L = out["losses"]
    assert sum(L[-10:]) / 10 < 0.1 * sum(L[:10]) / 10              # an order of magnitude lower
    for k, v in model.state_dict().items():                           # the model is not trained
        assert torch.equal(v, before[k])
    assert not any(p.requires_grad for p in model.parameters())
    # gradients reach the network through the decoder
    net = out["net"]
    ids = model.landmark_ids
    x = model(torch.randn(4, 10))
    loss = (model(net((x[:, ids] - model.mean[ids]) / float(model.stddev[0]))) - x).square().mean()
    net.zero_grad()
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())
    assert any(float(p.grad.abs().sum()) > 0 for p in net.parameters())
    # .to() and state_dict round trips
    m64 = model.to(torch.float64)
    assert m64.components.dtype == torch.float64
    again = model.__class__(torch.zeros_like(model.mean), torch.zeros_like(model.components),
                            torch.ones_like(model.stddev), torch.zeros_like(model.faces),
                            torch.zeros_like(model.landmark_ids))
    again.load_state_dict(model.state_dict())
    c = torch.randn(2, 10, dtype=torch.float64)
    assert torch.allclose(again.to(torch.float64)(c), m64(c))
    assert isinstance(net, LandmarkRegressor)
