"""Downstream learning through the PCA decoder: a small network regresses standardised shape
coefficients from 3-D landmark positions, with the loss on the decoded shapes.

    python experiments/downstream_learning.py [--steps 400] [--components 20]

The model's buffers are fixed (they are not parameters); gradients flow through
``PCAModel.forward`` into the network.
"""
from __future__ import annotations

import argparse
import time

import torch
from torch import nn

from _common import require_data
from torchmorph.io import load_sfm_model


class LandmarkRegressor(nn.Module):
    """MLP: flattened landmarks (B, L*3) -> coefficients (B, K)."""

    def __init__(self, n_landmarks: int, n_components: int, hidden: int = 128):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(3 * n_landmarks, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, n_components))

    def forward(self, landmarks):
        return self.net(landmarks.flatten(1))


def train(model, steps: int = 400, batch: int = 64, lr: float = 1e-2, seed: int = 0) -> dict:
    """Train a :class:`LandmarkRegressor` on random model samples; returns losses and the net."""
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    ids = model.landmark_ids
    mean_lm = model.mean[ids]
    scale = float(model.stddev[0])
    net = LandmarkRegressor(len(ids), model.num_components)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps)
    losses = []
    for step in range(steps):
        c = torch.randn(batch, model.num_components, generator=g)
        x = model(c)                                                    # ground-truth shapes
        pred = model(net((x[:, ids] - mean_lm) / scale))                # decode the regressed coefficients
        loss = (pred - x).square().sum(-1).mean()                       # mean squared vertex error (mm^2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
    return {"losses": losses, "net": net}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--components", type=int, default=20)
    a = ap.parse_args()
    model = load_sfm_model(require_data() / "sfm" / "sfm_shape_3448.npz").truncate(a.components)
    t = time.perf_counter()
    out = train(model, a.steps)
    L = out["losses"]
    first, last = sum(L[:10]) / 10, sum(L[-10:]) / 10
    print(f"SFM ({a.components} components, {len(model.landmark_ids)} landmarks): {a.steps} steps in "
          f"{time.perf_counter() - t:.1f} s; loss {first:.1f} -> {last:.2f} mm^2 ({first / last:.0f}x lower); "
          f"RMS vertex error {last ** 0.5:.2f} mm")


if __name__ == "__main__":
    main()
