"""The accelerator path against the CPU path (run where CUDA is available).

On CUDA the geometry takes other backends (blocked exact search instead of the k-d tree,
the site search instead of libigl's AABB tree); these tests check that the results agree with
the CPU's. Without a GPU they are skipped; ``TORCHMORPH_TEST_DEVICE=cpu`` runs them on the CPU
(which checks the tests themselves).
"""
import importlib.util
import os

import pytest
import torch

from torchmorph.align import coarse_align, fit_tps, procrustes
from torchmorph.correspond import correspond, correspond_batch, nearest_neighbors
from torchmorph.data import procedural_faces
from torchmorph.fit import fit_scans
from torchmorph.model import fit_pca
from torchmorph.ops import PointIndex, SurfaceIndex

from conftest import random_rotation, write_scan_folder

DEVICE = os.environ.get("TORCHMORPH_TEST_DEVICE") or ("cuda" if torch.cuda.is_available() else None)
pytestmark = pytest.mark.skipif(DEVICE is None, reason="no CUDA device (TORCHMORPH_TEST_DEVICE=cpu runs these "
                                                        "checks on the CPU)")


#: The two runs a command test compares, each in its own folder (the same folder would resume
#: the first run instead of redoing it, also where DEVICE is the CPU).
RUNS = (("cpu", "cpu"), ("device", DEVICE))


#: Tests whose runs clean scans. pymeshlab is a dependency, always there where the project is
#: installed; a GPU machine that is lent bare may lack it (its wheel is over 100 MB to carry),
#: and there these are skipped, saying so, while the geometry's device checks still run.
needs_meshlab = pytest.mark.skipif(importlib.util.find_spec("pymeshlab") is None, reason="pymeshlab is not installed here (the runs clean scans)")


@pytest.fixture(scope="module")
def faces():
    return procedural_faces(6, seed=7, resolution=48, dtype=torch.float64)


def test_nearest_neighbors_on_device_equal_cpu(gen):
    q = torch.randn(2, 3000, 3, generator=gen, dtype=torch.float64)
    p = torch.randn(2, 5000, 3, generator=gen, dtype=torch.float64)
    ql, pl = torch.tensor([3000, 1200]), torch.tensor([5000, 4000])
    cpu = nearest_neighbors(q, p, query_lengths=ql, point_lengths=pl)
    dev = nearest_neighbors(q.to(DEVICE), p.to(DEVICE), query_lengths=ql.to(DEVICE), point_lengths=pl.to(DEVICE))
    assert dev.indices.device.type == torch.device(DEVICE).type
    assert torch.equal(dev.indices.cpu(), cpu.indices)
    assert torch.allclose(dev.distances.cpu(), cpu.distances, atol=1e-12)


def test_point_index_on_device_equals_cpu(gen):
    q = torch.randn(2000, 6, generator=gen, dtype=torch.float64)        # 6-D: position + scaled normal
    p = torch.randn(4000, 6, generator=gen, dtype=torch.float64)
    cpu, dev = PointIndex(p).query(q), PointIndex(p.to(DEVICE)).query(q.to(DEVICE))
    assert dev.indices.device.type == torch.device(DEVICE).type
    assert torch.equal(dev.indices.cpu(), cpu.indices)
    assert torch.allclose(dev.distances.cpu(), cpu.distances, atol=1e-12)


def test_closest_points_on_device_equal_cpu(faces, gen):
    m = faces.mesh(0)
    q = m.vertices[torch.randperm(m.num_vertices, generator=gen)[:1500]] + \
        torch.randn(1500, 3, generator=gen, dtype=torch.float64)            # mm, off the surface
    cpu = SurfaceIndex(m.vertices, m.faces).query(q)
    dev = SurfaceIndex(m.vertices.to(DEVICE), m.faces.to(DEVICE)).query(q.to(DEVICE))
    assert torch.allclose(dev.distances.cpu(), cpu.distances, atol=1e-10)
    assert torch.allclose(dev.points.cpu(), cpu.points, atol=1e-9)
    assert torch.equal(dev.on_boundary.cpu(), cpu.on_boundary)


def test_procrustes_and_tps_on_device_equal_cpu(faces, gen):
    lm = faces.landmarks(0).points
    R = random_rotation(1, gen)[0]
    y = 1.3 * lm @ R.T + 0.2
    T_cpu, T_dev = procrustes(lm, y), procrustes(lm.to(DEVICE), y.to(DEVICE))
    assert torch.allclose(T_dev.rotation.cpu(), T_cpu.rotation, atol=1e-12)
    warp = fit_tps(lm[None], faces.landmarks(1).points[None])
    warp_dev = fit_tps(lm[None].to(DEVICE), faces.landmarks(1).points[None].to(DEVICE))
    x = faces.mesh(0).vertices[None]
    assert torch.allclose(warp_dev(x.to(DEVICE)).cpu(), warp(x), atol=1e-9)


@pytest.mark.parametrize("kw", [dict(target="vertex", localize="inverse_tps"), dict(target="surface"),
                                dict(refine="tps")])
def test_correspond_on_device_agrees_with_cpu(faces, kw):
    ref, lm, scan, slm = faces.mesh(0), faces.landmarks(0), faces.mesh(1), faces.landmarks(1)
    cpu = correspond(ref, lm, scan, slm, **kw)
    dev = correspond(ref.to(DEVICE), lm.points.to(DEVICE), scan.to(DEVICE), slm.points.to(DEVICE), **kw)
    assert dev.points.device.type == torch.device(DEVICE).type
    both = cpu.valid & dev.valid.cpu()
    assert float(both.float().mean()) > 0.99 * float(cpu.valid.float().mean())
    size = float((ref.vertices.max(0).values - ref.vertices.min(0).values).norm())
    # the refinement pairs approximately (another backend may pick another near-equal point)
    tol = 1e-3 * size if "refine" in kw else 1e-9
    assert float((dev.points.cpu() - cpu.points)[both].norm(dim=-1).mean()) < tol


def test_correspond_batch_on_device_is_batched_and_equals_cpu(faces):
    ref, lm = faces.mesh(0), faces.landmarks(0)
    scans, lms = [faces.mesh(i) for i in (1, 2, 3)], [faces.landmarks(i).points for i in (1, 2, 3)]
    cpu = correspond_batch(ref, lm, scans, lms)
    dev = correspond_batch(ref.to(DEVICE), lm.points.to(DEVICE), [s.to(DEVICE) for s in scans],
                           [p.to(DEVICE) for p in lms], batched=None if DEVICE != "cpu" else True)
    for c, d in zip(cpu, dev):
        assert d.diagnostics["batch_size"] == 3 and d.points.device.type == torch.device(DEVICE).type
        assert torch.equal(d.valid.cpu(), c.valid)
        assert torch.allclose(d.points.cpu()[c.valid], c.points[c.valid], atol=1e-9)


def test_correspond_cli_on_device_agrees_with_cpu(tmp_path, faces):
    import numpy as np

    from torchmorph.cli import main
    from torchmorph.io import save_landmarks, save_mesh

    save_mesh(tmp_path / "ref.ply", faces.mesh(0))
    save_landmarks(tmp_path / "ref.json", faces.landmarks(0))
    for i in (1, 2):
        save_mesh(tmp_path / "scans" / f"s{i}.ply", faces.mesh(i))
        save_landmarks(tmp_path / "scans" / f"s{i}.json", faces.landmarks(i))
    runs = {}
    for tag, device in RUNS:
        out = tmp_path / f"out_{tag}"
        assert main(["correspond", "--reference", str(tmp_path / "ref.ply"), "--scans", str(tmp_path / "scans"),
                     "--out", str(out), "--device", device, "--no-refine", "--no-progress"]) == 0
        runs[tag] = np.load(out / "s1.npz")
    cpu, dev = runs["cpu"], runs["device"]
    assert np.array_equal(cpu["valid"], dev["valid"])
    assert np.allclose(cpu["points"][cpu["valid"]], dev["points"][dev["valid"]], atol=1e-4)


def test_fit_cli_on_device_agrees_with_cpu(tmp_path, faces):
    import numpy as np

    from torchmorph.cli import main
    from torchmorph.io import save_landmarks, save_mesh, save_model

    t = faces.topology
    model = fit_pca(faces.vertices[:5], t.faces, landmark_ids=torch.as_tensor(t.landmark_ids),
                    landmark_names=t.landmark_names)
    save_model(tmp_path / "model.pt", model)
    save_mesh(tmp_path / "s.ply", faces.mesh(5))
    save_landmarks(tmp_path / "s.json", faces.landmarks(5))
    got = {}
    for tag, device in RUNS:
        assert main(["fit", str(tmp_path / "s.ply"), "--model", str(tmp_path / "model.pt"), "--out",
                     str(tmp_path / tag), "--device", device, "--write-landmarks", "--no-progress"]) == 0
        got[tag] = np.load(tmp_path / tag / "s.npz")["reconstruction"]
    size = float((faces.vertices[5].max(0).values - faces.vertices[5].min(0).values).norm())
    assert np.abs(got["device"] - got["cpu"]).max() < 1e-3 * size
    from torchmorph.io import load_landmarks                         # the predicted landmarks agree too

    a, b = (load_landmarks(tmp_path / tag / "landmarks" / "s.json") for tag in ("cpu", "device"))
    assert a.names == b.names and float((a.points - b.points).norm(dim=-1).max()) < 1e-3 * size


def test_fit_scans_and_coarse_align_on_device_agree_with_cpu(faces):
    shapes = torch.stack([faces.mesh(i).vertices for i in range(1, 6)])
    model = fit_pca(shapes, faces.mesh(0).faces, n_components=3, align="gpa")
    scan = faces.mesh(0)
    lm_ids = torch.tensor([0, 50, 400, 900, 1500])
    lm = scan.vertices[lm_ids]
    cpu = fit_scans(model, [scan], [lm], [lm_ids], noise_std=0.01, max_iter=5)[0]
    dev = fit_scans(model.to(DEVICE), [scan.to(DEVICE)], [lm.to(DEVICE)], [lm_ids.to(DEVICE)], noise_std=0.01,
                    max_iter=5)[0]
    assert dev.reconstruction.device.type == torch.device(DEVICE).type
    assert float((dev.reconstruction.cpu() - cpu.reconstruction).norm(dim=-1).max()) < 1e-3 * float(
        (scan.vertices.max(0).values - scan.vertices.min(0).values).norm())
    T = coarse_align(model.mean.to(DEVICE), scan.vertices.to(DEVICE))
    Tc = coarse_align(model.mean, scan.vertices)
    assert torch.allclose(T.rotation.cpu(), Tc.rotation, atol=1e-6)


def test_fit_pca_with_missing_data_on_device_equals_cpu(faces, gen):
    shapes = torch.stack([faces.mesh(i).vertices for i in range(6)])
    mask = torch.rand(shapes.shape[:2], generator=gen) > 0.1                  # 10% missing: imputed
    cpu = fit_pca(shapes, mask=mask, n_components=3, align="gpa")
    dev = fit_pca(shapes.to(DEVICE), mask=mask.to(DEVICE), n_components=3, align="gpa")
    assert dev.mean.device.type == torch.device(DEVICE).type and cpu.fit_report["missing_fraction"] > 0.05
    assert torch.allclose(dev.mean.cpu(), cpu.mean, atol=1e-8)
    assert torch.allclose(dev.stddev.cpu(), cpu.stddev, rtol=1e-6)


@needs_meshlab
@pytest.mark.filterwarnings("ignore:missing-data PCA stopped")   # 3 scans: imputation may not settle
def test_build_cli_on_device_agrees_with_cpu(tmp_path, capsys):
    """``torchmorph build --device``: the correspondences on the device, the same model."""
    import numpy as np

    from torchmorph.cli import main
    from torchmorph.io import load_model

    pop = procedural_faces(3, seed=9, resolution=40)
    scans = tmp_path / "scans"
    write_scan_folder(scans, pop, range(3))
    models = {}
    for tag, device in RUNS:
        assert main(["build", "--scans", str(scans), "--out", str(tmp_path / tag), "--device", device,
                     "--no-progress"]) == 0
        models[tag] = load_model(tmp_path / tag / "model.pt")
        corr = np.load(tmp_path / tag / "correspondence" / "f1.npz")
        models[tag + "_valid"] = corr["valid"]
    size = float((pop.vertices[0].max(0).values - pop.vertices[0].min(0).values).norm())
    assert (models["device_valid"] != models["cpu_valid"]).mean() < 0.01
    assert float((models["device"].mean - models["cpu"].mean).norm(dim=-1).max()) < 1e-3 * size


@needs_meshlab
@pytest.mark.parametrize("experiment,keys", [
    ("correspondence_benchmark", [("methods", "refined", "mean"), ("methods", "paper", "mean")]),
    ("partial_reconstruction", [("cuts", "left_half", "pipeline_fit_missing_mean"),
                                ("cuts", "james", "cut_fit_mean")]),
    ("registration", [("mean",)]),
])
def test_config_runs_on_device_agree_with_cpu(experiment, keys, tmp_path, data):
    """A run config's ``device``: its correspondences and fits there, the same figures."""
    import json

    from torchmorph.cli import main
    from torchmorph.config import load_config

    from test_config_runs import CONFIGS, SMALL

    path = next(p for p in CONFIGS if p.stem != "base" and load_config(p).experiment == experiment)
    got = {}
    for tag, device in RUNS:
        out = tmp_path / tag
        assert main(["run", str(path), f"out_root={out}", f"device={device}", *SMALL[experiment],
                     "--no-progress"]) == 0
        run_dir = next(next(out.iterdir()).iterdir())
        got[tag] = json.loads((run_dir / "metrics.json").read_text())
    for key in keys:
        a, b = got["cpu"], got["device"]
        for k in key:
            a, b = a[k], b[k]
        assert abs(a - b) <= 1e-3 * abs(a) + 1e-6, key
