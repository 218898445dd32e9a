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


def tensors_of(obj, prefix: str = "") -> dict:
    """Every tensor an object holds, by attribute path (through nested holders such as a
    Correspondence's transform and splines)."""
    out = {}
    for k, v in vars(obj).items():
        if isinstance(v, torch.Tensor):
            out[prefix + k] = v
        elif hasattr(v, "__dict__") and not isinstance(v, (str, type)):
            out.update(tensors_of(v, f"{prefix}{k}."))
    return out


def assert_moves_every_tensor(obj) -> None:
    """``obj.to("meta")`` (a device every machine has) holds the same tensors, by path, shape and
    dtype, all on that device: none dropped, left behind or swapped."""
    before, after = tensors_of(obj), tensors_of(obj.to("meta"))
    assert set(after) == set(before)
    for k, t in after.items():
        assert t.device.type == "meta" and t.shape == before[k].shape and t.dtype == before[k].dtype, k


def write_scan_folder(folder, pop, indices, stem: str = "f") -> list:
    """Simulated scans (128 x 128 rays, seed = index) of ``pop``'s faces ``indices`` written to
    ``folder`` as ``<stem><i>.ply`` + ``<stem><i>.json`` landmarks; returns the SimulatedScans."""
    from torchmorph.data import simulate_scan
    from torchmorph.io import save_landmarks, save_mesh

    sims = []
    for i in indices:
        s = simulate_scan(pop.mesh(i), pop.landmarks(i), n_angles=128, n_heights=128, seed=i)
        save_mesh(folder / f"{stem}{i}.ply", s.mesh)
        save_landmarks(folder / f"{stem}{i}.json", s.landmarks)
        sims.append(s)
    return sims


def main_one_thread(argv: list):
    """``torchmorph argv`` in a fresh process on one torch thread, as each worker of ``--jobs`` /
    ``jobs=`` is where this process has as many threads as workers: the same arithmetic
    everywhere, so that outputs can be compared bit for bit. (Not in this process: raising
    torch's thread count again after a solve breaks torch 2.13's batched LU here.) Its stderr is
    written to this process's; returns the ``CompletedProcess`` (stdout captured)."""
    import subprocess
    import sys

    code = "import sys, torch\ntorch.set_num_threads(1)\nfrom torchmorph.cli import main\nsys.exit(main(sys.argv[1:]))"
    p = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True)
    sys.stderr.write(p.stderr)
    return p


def untimed(x):
    """``x`` (JSON-like) without its timings: every key holding "seconds", at any depth."""
    if isinstance(x, dict):
        return {k: untimed(v) for k, v in x.items() if "seconds" not in k}
    return [untimed(v) for v in x] if isinstance(x, list) else x
