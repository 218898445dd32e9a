import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


def data_dir() -> Path:
    """The shared face data: $TORCHMORPH_DATA, else ../shared/data beside the repository."""
    return Path(os.environ.get("TORCHMORPH_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture
def data():
    d = data_dir()
    if not (d / "sfm" / "sfm_shape_3448.npz").is_file():
        pytest.skip(f"shared face data not found at {d} (set TORCHMORPH_DATA to its folder)")
    return d


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)


def random_rotation(B, generator=None, dtype=torch.float64):
    """Uniform random proper rotations (B, 3, 3) via QR."""
    A = torch.randn(B, 3, 3, generator=generator, dtype=dtype)
    Q, R = torch.linalg.qr(A)
    Q = Q * torch.sign(torch.diagonal(R, dim1=-2, dim2=-1))[:, None, :]
    det = torch.linalg.det(Q)
    Q[det < 0, :, 0] *= -1
    return Q
