"""The main job, run small: simulate, clean, correspond, build, evaluate, write files; then resume."""
import json

import numpy as np
import torch

from torchmorph.cli import main
from torchmorph.io import load_mesh, load_model


def test_demo_small_end_to_end_and_resume(tmp_path, capsys):
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--scans", "6", "--resolution", "160", "--face-resolution", "48",
            "--no-progress"]
    assert main(args) == 0
    m = json.loads((out / "metrics.json").read_text())
    model = load_model(out / "model.pt")
    assert model.num_vertices == m["model_vertices"] and model.num_components == m["components"] >= 1
    assert 0 < m["compactness"][-1] <= 1.0 + 1e-6
    assert m["scans"] + len(m["skipped"]) == 6
    assert m["correspondence_error"]["mean_mm"] < 10.0
    for f in ("modes.png", "metrics.png", "correspondence_error.png"):
        assert (out / "figures" / f).stat().st_size > 1000
    assert "correspondence error" in (out / "summary.txt").read_text()
    # the model carries the reference's landmarks, each at the model vertex nearest to it
    ref_name = model.metadata["reference"]
    ref = load_mesh(out / "cleaned" / f"{ref_name}.ply")
    ref_lm = torch.from_numpy(np.load(out / "cleaned" / f"{ref_name}_landmarks.npy"))
    kept = torch.tensor(model.metadata["reference_vertex_ids"])
    at = ref.vertices[kept[model.landmark_ids]]
    assert len(model.landmark_ids) == len(ref_lm) == 23
    assert torch.equal((ref_lm[:, None].float() - ref.vertices[kept][None]).norm(dim=-1).argmin(1), model.landmark_ids)
    edge = float((ref.vertices[ref.faces[:, 0]] - ref.vertices[ref.faces[:, 1]]).norm(dim=-1).median())
    assert float((at - ref_lm.float()).norm(dim=-1).max()) < 3 * edge
    # resumable: a second run redoes no cleaning or correspondence (their files are reused)
    stamp = {p.name: p.stat().st_mtime_ns for p in (out / "correspondence").iterdir()}
    assert main(args) == 0
    assert {p.name: p.stat().st_mtime_ns for p in (out / "correspondence").iterdir()} == stamp
    again = load_model(out / "model.pt")
    assert torch.allclose(again.mean, model.mean)
