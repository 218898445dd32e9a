import math
import os

import numpy as np
import pytest
import torch

from torchmorph.errors import (DegenerateError, DegenerateWarning, LandmarkError, MeshError, ModelFileError,
                               NonFiniteError, ShapeError)
from torchmorph.evaluate import compactness, generalization, specificity
from torchmorph.io import load_any_model, load_model, load_sfm_model, save_model
from torchmorph.model import PCAModel, fit_pca


def _random_model(gen, N=40, K=8, dtype=torch.float64):
    A = torch.randn(3 * N, K, generator=gen, dtype=dtype)
    Q, _ = torch.linalg.qr(A)
    comps = Q.T.reshape(K, N, 3)
    sd = torch.sort(torch.rand(K, generator=gen, dtype=dtype) * 5 + 0.5, descending=True).values
    mean = torch.randn(N, 3, generator=gen, dtype=dtype) * 10
    faces = torch.tensor([[0, 1, 2], [1, 2, 3]])
    return PCAModel(mean, comps, sd, faces, torch.tensor([0, 5]), ["a", "b"])


def _cov(m):
    B = (m.components * m.stddev[:, None, None]).reshape(m.num_components, -1)
    return B.T @ B


def test_decode_encode_round_trip(gen):
    m = _random_model(gen)
    c = torch.randn(5, m.num_components, generator=gen, dtype=torch.float64)
    x = m(c)
    assert torch.allclose(m.encode(x), c, atol=1e-10)
    mask = torch.rand(5, m.num_vertices, generator=gen) > 0.5          # a vertex subset suffices
    assert torch.allclose(m.encode(x, mask=mask), c, atol=1e-8)
    assert torch.allclose(m.project(x), x, atol=1e-10)
    assert m(c[:, :3]).shape == (5, m.num_vertices, 3)                  # K' < K: the rest are zero
    assert torch.allclose(m(c[:, :3]), m(torch.cat([c[:, :3], torch.zeros(5, 5, dtype=c.dtype)], 1)))
    # any leading dims; equal up to rounding only (a single row may take BLAS's matrix-vector path)
    assert torch.allclose(m(c[0]), x[0], rtol=0, atol=1e-12)
    assert torch.allclose(m(c.reshape(5, 1, -1))[:, 0], x, rtol=0, atol=1e-12)
    with pytest.raises(ShapeError, match="coefficients"):
        m(torch.tensor(1.0, dtype=c.dtype))


def test_component_counts_and_fractions(gen):
    X = torch.randn(8, 20, 3, generator=gen, dtype=torch.float64)
    assert fit_pca(X, n_components=np.int64(3)).num_components == fit_pca(X, n_components=3).num_components == 3
    share = fit_pca(X).explained_variance_ratio().cumsum(0)
    k = int((share < 0.9).sum()) + 1                             # the fewest that explain 90%
    assert fit_pca(X, n_components=np.float32(0.9)).num_components == fit_pca(X, n_components=0.9).num_components == k
    for bad in (0, -2, 1.5, 1.0, True):                          # 0 components once crashed a build at its summary
        with pytest.raises(ValueError, match="n_components must be None, an integer of at least 1 or a variance"):
            fit_pca(X, n_components=bad)


def test_model_parts_are_checked(gen):
    m = _random_model(gen)
    with pytest.raises(MeshError, match=r"model face indices must lie in \[0, 39\], found range \[0, 40\]"):
        PCAModel(m.mean, m.components, m.stddev, torch.tensor([[0, 1, 40]]))
    with pytest.raises(LandmarkError, match=r"landmark ids must lie in \[0, 39\]"):
        PCAModel(m.mean, m.components, m.stddev, m.faces, torch.tensor([0, 40]), ["a", "b"])
    with pytest.raises(LandmarkError, match="3 landmark names for 2 landmark ids"):
        PCAModel(m.mean, m.components, m.stddev, m.faces, torch.tensor([0, 5]), ["a", "b", "c"])



def test_bad_decoder_and_encoder_input_is_named(gen):
    m = _random_model(gen)
    c = torch.randn(2, m.num_components, generator=gen, dtype=torch.float64)
    x = m(c)
    # coefficients of another dtype decode in the model's (float64 ones on a float32 model once
    # failed inside einsum), gradients too
    m32 = _random_model(gen, dtype=torch.float32)
    c64 = c.clone().requires_grad_()
    y = m32(c64)
    assert y.dtype == torch.float32 and torch.equal(y, m32(c.float()))
    y.sum().backward()
    assert c64.grad.dtype == torch.float64 and torch.isfinite(c64.grad).all()
    assert torch.equal(m(c.round().long()), m(c.round()))               # integer coefficients decode as floats
    with pytest.raises(NonFiniteError, match=r"points contains 6 NaN/inf value\(s\), first at index \(0, 7, 0\)"):
        m.encode(torch.where(torch.arange(m.num_vertices)[:, None] == 7, float("nan"), x))
    mask = torch.ones(2, m.num_vertices, dtype=torch.bool)
    mask[:, 7] = False                                                  # NaN where not observed is missing data
    assert torch.allclose(m.encode(torch.where(~mask[..., None], float("nan"), x), mask=mask), c, atol=1e-8)
    with pytest.raises(ShapeError, match="mask must be"):
        m.encode(x, mask=mask[:, :5])
    few = torch.zeros_like(mask)
    few[1, :2] = True                                                   # 6 coordinates for 8 coefficients
    few[0] = True
    with pytest.raises(DegenerateError, match=r"shape\(s\) \[1\] \(of 2\) do not determine all 8"):
        m.encode(x, mask=few)
    # with noise the MAP estimate exists; nothing observed leaves the prior's mean, 0
    assert torch.allclose(m.encode(x, mask=torch.zeros_like(mask), noise_variance=1.0), torch.zeros_like(c))
    with pytest.raises(ShapeError, match=r"vertex ids must lie in \[0, 39\]"):
        m.posterior(torch.tensor([40]), x[0, :1], 1.0)
    with pytest.raises(NonFiniteError, match="points"):
        m.posterior(torch.tensor([3]), torch.full((1, 3), float("nan"), dtype=x.dtype), 1.0)
    with pytest.raises(ShapeError, match="vertex ids"):
        m.marginal(torch.tensor([-1, 2]))
    with pytest.raises(ValueError, match="n must be an integer of at least 0"):
        m.sample(-1)


def test_degenerate_training_shapes(gen):
    X = torch.randn(1, 20, 3, generator=gen, dtype=torch.float64)
    with pytest.raises(DegenerateError, match="the 4 shapes do not vary"):
        fit_pca(X.repeat(4, 1, 1))
    # 5 shapes on a line through shape space: one direction; asking for 3 keeps 1, with a warning
    line = X + torch.linspace(-1, 1, 5, dtype=X.dtype)[:, None, None] * torch.randn(1, 20, 3, generator=gen, dtype=X.dtype)
    with pytest.warns(DegenerateWarning, match="3 components asked for, the 5 shapes vary in 1 directions only"):
        m = fit_pca(line, n_components=3)
    assert m.num_components == 1 and torch.isfinite(m.components).all()
    assert torch.allclose(m.project(line), line, atol=1e-10)

def test_log_prob_and_variance(gen):
    m = _random_model(gen)
    c = torch.randn(4, m.num_components, generator=gen, dtype=torch.float64)
    ref = torch.distributions.Normal(0.0, 1.0).log_prob(c).sum(-1)
    assert torch.allclose(m.log_prob(c), ref)
    assert float(m.explained_variance_ratio().sum()) == pytest.approx(1.0)
    assert float(compactness(m)[-1]) == pytest.approx(1.0)


def test_full_rank_model_explains_everything(gen):
    X = torch.randn(12, 30, 3, generator=gen, dtype=torch.float64)
    m = fit_pca(X)
    assert m.num_components == 11
    assert float(m.explained_variance_ratio().sum()) == pytest.approx(1.0)
    assert torch.allclose(m.project(X), X, atol=1e-9)                   # every training shape is in the span
    flat = m.components.reshape(m.num_components, -1)
    assert torch.allclose(flat @ flat.T, torch.eye(11, dtype=flat.dtype), atol=1e-10)
    # variances equal the sample covariance's eigenvalues
    Xc = X.reshape(12, -1) - X.reshape(12, -1).mean(0)
    ev = torch.linalg.eigvalsh(Xc.T @ Xc / 11).flip(0)[:11]
    assert torch.allclose(m.variance, ev, rtol=1e-8)


def test_randomized_svd_path_agrees(gen):
    X = torch.randn(60, 50, 3, generator=gen, dtype=torch.float64) * torch.linspace(3, 0.1, 50)[None, :, None]
    a = fit_pca(X, n_components=5, randomized=False)
    b = fit_pca(X, n_components=5, randomized=True)
    assert torch.allclose(a.stddev, b.stddev, rtol=1e-2)


def test_pca_of_sfm_samples_recovers_subspace(data):
    sfm = load_sfm_model(data / "sfm" / "sfm_shape_3448.npz").double()
    S, k = 2000, 5
    X = sfm.sample(S, generator=torch.Generator().manual_seed(0))
    m = fit_pca(X, n_components=k)
    A = sfm.components[:k].reshape(k, -1)
    B = m.components.reshape(k, -1)
    angles = torch.arccos(torch.linalg.svdvals(A @ B.T).clamp(max=1))
    # first-order sampling error of the subspace angle (Anderson 1963): it grows as the eigengap
    # after component k closes; allow four times it
    lam = sfm.variance
    spread = torch.sqrt((lam[k - 1] * lam[k:] / (S * (lam[k - 1] - lam[k:]) ** 2)).sum())
    assert float(angles.max()) < 4 * float(spread)
    assert float(torch.rad2deg(angles.max())) < 10.0
    rel = (m.variance / sfm.variance[:k] - 1).abs()
    assert bool((rel < 4 * math.sqrt(2 / S)).all())                   # within sampling error


def test_posterior_matches_direct_gaussian_conditioning(gen):
    m = _random_model(gen, N=10, K=6)
    ids = torch.tensor([1, 4, 7])
    y = m.mean[ids] + torch.randn(3, 3, generator=gen, dtype=torch.float64)
    s2 = 0.3
    post = m.posterior(ids, y, s2)
    # direct: joint Gaussian over all 3N coordinates
    C = _cov(m)
    o = (ids[:, None] * 3 + torch.arange(3)).reshape(-1)
    Coo = C[o][:, o] + s2 * torch.eye(len(o), dtype=C.dtype)
    gain = C[:, o] @ torch.linalg.inv(Coo)
    mean = m.mean.reshape(-1) + gain @ (y.reshape(-1) - m.mean.reshape(-1)[o])
    cov = C - gain @ C[o, :]
    assert torch.allclose(post.mean.reshape(-1), mean, atol=1e-9)
    assert torch.allclose(_cov(post), cov, atol=1e-9)
    flat = post.components.reshape(post.num_components, -1)
    assert torch.allclose(flat @ flat.T, torch.eye(post.num_components, dtype=flat.dtype), atol=1e-9)
    assert bool((post.stddev <= m.stddev.max() + 1e-12).all())           # variance shrinks
    assert float(torch.diagonal(_cov(post)).sum()) < float(torch.diagonal(C).sum())


def test_posterior_interpolates_as_noise_vanishes(gen):
    m = _random_model(gen, N=30, K=12)
    ids = torch.tensor([2, 9, 20])                                       # 9 constraints < 12 components
    y = m.mean[ids] + 2.0 * torch.randn(3, 3, generator=gen, dtype=torch.float64)
    errs = [float((m.posterior(ids, y, s2).mean[ids] - y).norm(dim=-1).max()) for s2 in (1.0, 1e-2, 1e-6)]
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-4


def test_truncate_and_marginal(gen):
    m = _random_model(gen)
    t = m.truncate(3)
    assert t.num_components == 3 and torch.equal(t.stddev, m.stddev[:3])
    ids = torch.tensor([3, 0, 1, 2, 7])
    mg = m.marginal(ids)
    C = _cov(m)
    o = (ids[:, None] * 3 + torch.arange(3)).reshape(-1)
    assert torch.allclose(_cov(mg), C[o][:, o], atol=1e-10)
    assert torch.equal(mg.mean, m.mean[ids])
    assert mg.faces.tolist() == [[1, 2, 3], [2, 3, 0]]                   # remapped to the new ids
    assert mg.landmark_names == ("a",)


def test_missing_data_estimator_beats_mean_filling(data):
    sfm = load_sfm_model(data / "sfm" / "sfm_shape_3448.npz")
    g = torch.Generator().manual_seed(3)
    X = sfm.truncate(20).sample(60, generator=g) + 0.3 * torch.randn(60, 3448, 3, generator=g)
    mask = torch.rand(60, 3448, generator=g) > 0.1                     # 10% missing at random
    full = fit_pca(X, n_components=10)
    em = fit_pca(torch.where(mask[..., None], X, torch.full_like(X, float("nan"))), mask=mask, n_components=10)
    col = (X * mask[..., None]).sum(0) / mask.sum(0)[:, None]
    filled = fit_pca(torch.where(mask[..., None], X, col), n_components=10)
    assert em.fit_report["missing_fraction"] == pytest.approx(0.1, abs=0.01)

    def dist(a):   # covariance distance (Frobenius), via the low-rank factors
        A = (a.components * a.stddev[:, None, None]).reshape(10, -1).double()
        B = (full.components * full.stddev[:, None, None]).reshape(10, -1).double()
        return float(((A @ A.T).square().sum() + (B @ B.T).square().sum() - 2 * (A @ B.T).square().sum()).sqrt())

    assert dist(em) < 0.5 * dist(filled)
    assert float((em.mean - full.mean).norm(dim=-1).mean()) < float((filled.mean - full.mean).norm(dim=-1).mean())


def test_metrics_agree_with_naive_loops(gen):
    X = torch.randn(8, 20, 3, generator=gen, dtype=torch.float64) * torch.linspace(2, 0.2, 20)[None, :, None]
    ks = [1, 3, 5]
    naive = []
    for k in ks:
        e = 0.0
        for i in range(8):
            others = torch.cat([X[:i], X[i + 1:]])
            m = fit_pca(others, n_components=k)
            e += float((m.project(X[i:i + 1]) - X[i:i + 1]).norm(dim=-1).mean())
        naive.append(e / 8)
    assert torch.allclose(generalization(X, ks), torch.tensor(naive, dtype=torch.float64), atol=1e-9)
    m = fit_pca(X)
    spec = specificity(m, X, [2], n_samples=10, seed=5)
    c = torch.randn(10, m.num_components, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    samples = m(c[:, :2])
    naive_s = np.mean([min(float((s - x).norm(dim=-1).mean()) for x in X) for s in samples])
    assert float(spec[0]) == pytest.approx(naive_s, rel=1e-9)


def test_model_file_round_trip(tmp_path, gen):
    m = _random_model(gen)
    m.fit_report = {"missing_fraction": 0.1}
    save_model(tmp_path / "m.pt", m, {"note": "x"})
    back = load_model(tmp_path / "m.pt")
    for k, v in m.state_dict().items():
        assert torch.equal(back.state_dict()[k], v)
    assert back.landmark_names == ("a", "b") and back.metadata == {"note": "x"}
    # the same model writes the same bytes, whatever the file's (or its temporary file's) name
    save_model(tmp_path / "other.pt", m, {"note": "x"})
    assert (tmp_path / "other.pt").read_bytes() == (tmp_path / "m.pt").read_bytes()


def test_export_meshes_writes_mean_modes_and_samples(tmp_path, gen):
    from torchmorph.io import export_meshes, load_mesh

    m = _random_model(gen)
    paths = export_meshes(tmp_path, m, n_samples=2, seed=5, modes=2, sd=2.5)
    assert [p.name for p in paths] == ["mean.ply", "mode_01_plus2.5sd.ply", "mode_01_minus2.5sd.ply",
                                       "mode_02_plus2.5sd.ply", "mode_02_minus2.5sd.ply", "sample_000.ply",
                                       "sample_001.ply"]
    got = {p.stem: load_mesh(p, dtype=torch.float64).vertices for p in paths}
    assert torch.allclose(got["mean"], m.mean, atol=1e-5)            # PLY stores float32
    for k in range(2):                       # mean +- 2.5 sd along mode k: the decoder's shape, symmetric
        c = torch.zeros(1, k + 1, dtype=m.mean.dtype)
        c[0, k] = 2.5
        plus, minus = got[f"mode_{k + 1:02d}_plus2.5sd"], got[f"mode_{k + 1:02d}_minus2.5sd"]
        assert torch.allclose(plus, m(c)[0], atol=1e-5) and torch.allclose(plus + minus, 2 * m.mean, atol=1e-4)
        moved = (plus - m.mean).norm(dim=-1)
        assert torch.allclose(moved, 2.5 * m.stddev[k] * m.components[k].norm(dim=-1), atol=1e-4)
    again = export_meshes(tmp_path / "again", m, n_samples=2, seed=5)  # the seed decides the samples
    assert torch.equal(load_mesh(again[1]).vertices, load_mesh(paths[5]).vertices)
    assert torch.allclose(got["sample_000"], m.sample(2, generator=torch.Generator().manual_seed(5))[0], atol=1e-5)
    for bad, says in ((dict(modes=9), "modes must be in"), (dict(n_samples=-1), "n_samples"),
                      (dict(sd=0.0), "sd must be"), (dict(sd=float("inf")), "sd must be")):
        with pytest.raises(ValueError, match=says):
            export_meshes(tmp_path / "bad", m, **bad)
    assert not (tmp_path / "bad").exists()                           # refused before writing


def test_model_npz_round_trip_and_plain_numpy_decoding(tmp_path, gen):
    m = _random_model(gen)
    m.fit_report = {"missing_fraction": 0.1, "history": [0.5, 0.25]}
    save_model(tmp_path / "m.npz", m, {"note": "x"})
    back = load_model(tmp_path / "m.npz")
    for k, v in m.state_dict().items():
        assert torch.equal(back.state_dict()[k], v), k
    assert back.landmark_names == ("a", "b") and back.metadata == {"note": "x"}
    assert back.fit_report == m.fit_report
    # readable without torch (no pickle), decoding as documented: mean + sum_k c_k stddev_k components_k
    z = np.load(tmp_path / "m.npz", allow_pickle=False)
    c = np.random.default_rng(0).standard_normal(m.num_components)
    x = z["mean"] + np.einsum("k,knd->nd", c * np.sqrt(z["eigenvalues"]), z["components"])
    assert np.allclose(x, m(torch.from_numpy(c)[None].to(m.mean.dtype))[0].numpy(), atol=1e-12)
    assert np.array_equal(z["stddev"] ** 2, z["eigenvalues"]) and list(z["landmark_names"]) == ["a", "b"]
    unnamed = PCAModel(m.mean, m.components, m.stddev, m.faces)
    save_model(tmp_path / "u.npz", unnamed)
    assert load_model(tmp_path / "u.npz").landmark_names is None


def test_bad_model_npz_files_name_the_file(tmp_path, gen):
    np.savez(tmp_path / "other.npz", mean=np.zeros((3, 3)), eigenvalues=np.ones(2))     # e.g. another model's npz
    with pytest.raises(ModelFileError, match="other.npz: not a torchmorph model file; the Surrey"):
        load_model(tmp_path / "other.npz")
    with pytest.raises(ModelFileError, match=r"other.npz: neither a torchmorph model file .* nor the Surrey Face "
                                             r"Model's .npz \(missing arrays \['components'"):
        load_any_model(tmp_path / "other.npz")                    # what `torchmorph fit --model` reads
    for f in (load_model, load_any_model):
        with pytest.raises(ModelFileError, match="is a folder, not a model file"):
            f(tmp_path)
    (tmp_path / "junk.npz").write_bytes(b"not a zip at all")
    with pytest.raises(ModelFileError, match="junk.npz: cannot read as .npz"):
        load_model(tmp_path / "junk.npz")
    save_model(tmp_path / "m.npz", _random_model(gen))
    z = dict(np.load(tmp_path / "m.npz"))
    np.savez(tmp_path / "cut.npz", **{k: v for k, v in z.items() if k != "components"})
    with pytest.raises(ModelFileError, match=r"cut.npz: corrupt model \(missing arrays \['components'\]\)"):
        load_model(tmp_path / "cut.npz")
    np.savez(tmp_path / "v2.npz", **dict(z, version=np.array("two")))
    with pytest.raises(ModelFileError, match="v2.npz: unsupported model file version"):
        load_model(tmp_path / "v2.npz")
    z["mean"] = z["mean"][:-1]                                        # components no longer fit the mean
    np.savez(tmp_path / "bad.npz", **z)
    with pytest.raises(ModelFileError, match="bad.npz: corrupt model"):
        load_model(tmp_path / "bad.npz")
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, **dict(z, info=np.array([{"a": 1}], dtype=object)))     # needs pickle to read
    with pytest.raises(ModelFileError, match="pickled.npz: cannot read as .npz"):
        load_model(pickled)


def _bfm_like_file(path, m, version=(1, 0), scaled=False, model_path="shape", cells_rows=False):
    """A statismo file as the Basel Face Models lay it out (the shape model under /shape, no
    torchmorph group), written with h5py directly."""
    h5py = pytest.importorskip("h5py", reason="statismo files need h5py (pip install h5py)")
    N, K = m.num_vertices, m.num_components
    basis = m.components.reshape(K, 3 * N).T.numpy()
    var = (m.stddev ** 2).numpy()
    with h5py.File(path, "w") as f:
        g = f.create_group(model_path)
        g["model/mean"] = m.mean.reshape(-1).numpy()
        g["model/pcaBasis"] = basis * np.sqrt(var) if scaled else basis
        g["model/pcaVariance"] = var
        g["model/noiseVariance"] = np.array([0.25])
        rep = g.create_group("representer")
        rep.attrs["name"], rep.attrs["datasetType"] = "itkStandardMeshRepresenter", "POLYGON_MESH"
        rep["points"] = m.mean.numpy().T
        rep["cells"] = m.faces.numpy() if cells_rows else m.faces.numpy().T
        f["version/majorVersion"], f["version/minorVersion"] = np.int32(version[0]), np.int32(version[1])


def test_statismo_files_round_trip_and_read_the_basel_layout(tmp_path, gen):
    """save_model(.h5) writes scalismo's layout (the arrays and shapes its StatismoIO reads:
    mean (3N,), an orthonormal pcaBasis (3N, K), pcaVariance, representer points (3, N) and
    cells (3, F), version 0.9) and reads it back, landmarks kept; a Basel-Face-Model-like file
    (the model under /shape, format 1.0 or the old 0.8 with the basis scaled by sqrt(variance))
    reads as the same model."""
    h5py = pytest.importorskip("h5py", reason="statismo files need h5py (pip install h5py)")
    m = _random_model(gen, dtype=torch.float32)
    m.fit_report = {"missing_fraction": 0.1}
    save_model(tmp_path / "m.h5", m, {"note": "x"})
    with h5py.File(tmp_path / "m.h5", "r") as f:
        N, K = m.num_vertices, m.num_components
        assert f["model/mean"].shape == (3 * N,) and f["model/pcaBasis"].shape == (3 * N, K)
        B = np.asarray(f["model/pcaBasis"], np.float64)
        assert np.allclose(B.T @ B, np.eye(K), atol=1e-5)                       # orthonormal columns
        assert np.allclose(f["model/pcaVariance"], (m.stddev ** 2).numpy())
        assert f["representer/points"].shape == (3, N) and np.array_equal(f["representer/cells"], m.faces.numpy().T)
        assert f["representer"].attrs["datasetType"] == "POLYGON_MESH"
        assert (int(np.asarray(f["version/majorVersion"])), int(np.asarray(f["version/minorVersion"]))) == (0, 9)
        c = np.random.default_rng(0).standard_normal(K)                    # decoding as statismo does
        x = np.asarray(f["model/mean"]) + B @ (np.sqrt(np.asarray(f["model/pcaVariance"])) * c)
        assert np.allclose(x.reshape(N, 3), m(torch.from_numpy(c).float()[None])[0].numpy(), atol=1e-4)
    for reader in (load_model, load_any_model):
        back = reader(tmp_path / "m.h5")
        assert torch.equal(back.mean, m.mean) and torch.equal(back.components, m.components)
        assert torch.allclose(back.stddev, m.stddev, rtol=1e-6) and torch.equal(back.faces, m.faces)
        assert back.landmark_names == ("a", "b") and torch.equal(back.landmark_ids, m.landmark_ids)
        assert back.fit_report == m.fit_report and back.metadata["note"] == "x"
    for kw in (dict(), dict(version=(0, 8), scaled=True), dict(cells_rows=True)):
        _bfm_like_file(tmp_path / "bfm.h5", m, **kw)
        bfm = load_any_model(tmp_path / "bfm.h5")
        assert torch.allclose(bfm.components, m.components, atol=1e-6) and torch.allclose(bfm.stddev, m.stddev)
        assert torch.equal(bfm.mean, m.mean) and torch.equal(bfm.faces, m.faces) and bfm.landmark_ids.numel() == 0
        assert bfm.metadata["statismo"]["model_path"] == "/shape" and bfm.metadata["statismo"]["noise_variance"] == 0.25


def test_check_finite_counts_nan_and_inf_and_passes_sums_that_overflow():
    """check_finite's fast path (a finite sum) never hides a NaN or inf, and finite values whose
    sum overflows (float32 near its maximum, float16) still pass."""
    from torchmorph._checks import check_finite

    big = torch.full((4, 3), 3e38)                                      # finite; the sum is inf
    assert check_finite(big, "x") is big and check_finite(torch.full((300,), 6e4, dtype=torch.float16), "h") is not None
    assert check_finite(torch.arange(5), "ints") is not None
    for bad, n in ((float("nan"), 1), (float("inf"), 1), (-float("inf"), 1)):
        x = big.clone()
        x[2, 1] = bad
        with pytest.raises(NonFiniteError, match=rf"x contains {n} NaN/inf value\(s\), first at index \(2, 1\)"):
            check_finite(x, "x")
    x = torch.zeros(6, dtype=torch.float64)
    x[1], x[4] = float("inf"), -float("inf")                            # the sum is NaN
    with pytest.raises(NonFiniteError, match=r"x contains 2 NaN/inf value\(s\), first at index \(1,\)"):
        check_finite(x, "x")


def test_statismo_basis_is_read_transposed_in_blocks(tmp_path, gen):
    """The basis is read a block of rows at a time into its transpose (one copy in memory, not
    two): any block size gives the dataset's exact transpose, contiguous, in float32."""
    h5py = pytest.importorskip("h5py", reason="statismo files need h5py (pip install h5py)")
    from torchmorph.io.statismo import _transposed

    a = np.random.default_rng(1).standard_normal((123, 9))
    with h5py.File(tmp_path / "a.h5", "w") as f:
        f["x"] = a
        for rows in (1, 7, 122, 123, 1 << 14):
            t = _transposed(f, "x", tmp_path / "a.h5", rows=rows)
            assert t.flags.c_contiguous and t.dtype == np.float32 and np.array_equal(t, a.T.astype(np.float32))


def test_bad_statismo_files_name_the_file_and_the_problem(tmp_path, gen):
    h5py = pytest.importorskip("h5py", reason="statismo files need h5py (pip install h5py)")
    m = _random_model(gen, dtype=torch.float32)
    (tmp_path / "junk.h5").write_bytes(b"not an hdf5 file")
    with pytest.raises(ModelFileError, match="junk.h5: cannot read as HDF5"):
        load_any_model(tmp_path / "junk.h5")
    with h5py.File(tmp_path / "empty.h5", "w") as f:
        f["color/model/x"] = np.zeros(3)
    with pytest.raises(ModelFileError, match=r"empty.h5: no statismo model at '/' or '/shape' .*\['color'\]"):
        load_any_model(tmp_path / "empty.h5")
    cases = {"nobasis": lambda f: f.__delitem__("shape/model/pcaBasis"),
             "wrongsize": lambda f: (f.__delitem__("shape/model/pcaVariance"),
                                     f.__setitem__("shape/model/pcaVariance", np.ones(m.num_components + 1))),
             "notunit": lambda f: f["shape/model/pcaBasis"].write_direct(2 * np.asarray(f["shape/model/pcaBasis"])),
             "vtk": lambda f: f["shape/representer"].attrs.__setitem__("name", "vtkPolyDataRepresenter"),
             "version": lambda f: f["version/majorVersion"].write_direct(np.array(7, dtype=np.int32)),
             "nan": lambda f: f["shape/model/mean"].write_direct(np.full(3 * m.num_vertices, np.nan, np.float32)),
             "text": lambda f: (f.__delitem__("shape/model/mean"), f.__setitem__("shape/model/mean", "a string")),
             "twoversions": lambda f: (f.__delitem__("version/minorVersion"),
                                       f.__setitem__("version/minorVersion", np.array([0, 9])))}
    says = {"nobasis": r"not a statismo model \(missing \['/shape/model/pcaBasis'\]\)",
            "wrongsize": r"model/pcaBasis is \(120, 8\), expected \(3N, K\) = \(120, 9\)",
            "notunit": "columns are not unit length", "vtk": "embeds a VTK file",
            "version": "unsupported statismo version 7.0", "nan": "corrupt model",
            "text": "/shape/model/mean is not an array of numbers",
            "twoversions": r"version/minorVersion must be one integer, got \[0.0, 9.0\]"}
    for name, spoil in cases.items():
        _bfm_like_file(tmp_path / f"{name}.h5", m)
        with h5py.File(tmp_path / f"{name}.h5", "r+") as f:
            spoil(f)
        with pytest.raises(ModelFileError, match=f"{name}.h5: .*{says[name]}"):
            load_any_model(tmp_path / f"{name}.h5")



def test_statismo_files_without_h5py_say_what_to_install(tmp_path, gen, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "h5py", None)                    # as if not installed
    with pytest.raises(ModelFileError, match=r"m.h5: writing statismo .h5 model files needs h5py: pip install 'torchmorph\[h5\]'"):
        save_model(tmp_path / "m.h5", _random_model(gen))
    assert not (tmp_path / "m.h5").exists()
    (tmp_path / "x.h5").write_bytes(b"\x89HDF")
    with pytest.raises(ModelFileError, match=r"x.h5: reading statismo .h5 model files needs h5py"):
        load_any_model(tmp_path / "x.h5")


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch PWNED_BY_MODEL_FILE",))


def test_tampered_model_file_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "evil.pt"
    torch.save({"format": "torchmorph.PCAModel", "version": 1, "payload": _Evil()}, path)
    with pytest.raises(ModelFileError, match="evil.pt.*refused"):
        load_model(path)
    assert not (tmp_path / "PWNED_BY_MODEL_FILE").exists()
    path.write_bytes(b"not a zip")
    with pytest.raises(ModelFileError, match="evil.pt: not a torchmorph model file.*not a PyTorch archive"):
        load_model(path)
    good = tmp_path / "good.pt"
    save_model(good, _random_model(torch.Generator().manual_seed(0)))
    good.write_bytes(good.read_bytes()[: good.stat().st_size // 2])          # truncated: still named
    with pytest.raises(ModelFileError, match="good.pt"):
        load_model(good)


def test_damaged_model_files_are_refused_not_loaded_with_wrong_numbers(tmp_path, gen):
    """One byte changed inside the mean's data (a disk or copy fault) is refused: the .pt by the
    archive's CRC-32s, which torch.load alone does not check (it loaded the wrong number), the
    .npz by np.load's. A truncated model's .pt holds its own components, not all its parent's."""
    m = _random_model(gen, dtype=torch.float32)
    for ext, says in ((".pt", "its record 'data/0' fails its checksum"), (".npz", "")):
        path = tmp_path / f"m{ext}"
        save_model(path, m)
        raw = bytearray(path.read_bytes())
        at = raw.find(m.mean.numpy().tobytes()[:16])
        assert at > 0
        raw[at + 2] ^= 0x40                                             # mean[0, 0] changes, still finite
        path.write_bytes(bytes(raw))
        with pytest.raises(ModelFileError, match=f"m{ext}: .*{says}"):
            load_model(path)
    save_model(tmp_path / "full.pt", m)
    save_model(tmp_path / "one.pt", m.truncate(1))
    saved = m.components[1:].numel() * 4                                   # the components left out
    assert (tmp_path / "full.pt").stat().st_size - (tmp_path / "one.pt").stat().st_size >= 0.9 * saved
    assert torch.equal(load_model(tmp_path / "one.pt").components, m.components[:1])


def test_module_behaviour(gen):
    m = _random_model(gen, dtype=torch.float32)
    m64 = m.to(torch.float64)
    assert m64.mean.dtype == torch.float64 and m64.faces.dtype == torch.int64
    sd = m.state_dict()
    assert set(sd) == {"mean", "components", "stddev", "faces", "landmark_ids"}
    fresh = PCAModel(torch.zeros_like(m.mean), torch.zeros_like(m.components), torch.ones_like(m.stddev),
                     torch.zeros_like(m.faces), torch.zeros_like(m.landmark_ids))
    fresh.load_state_dict(sd)
    assert torch.equal(fresh.mean, m.mean)
    compiled = torch.compile(m, backend="aot_eager", fullgraph=True)
    c = torch.randn(3, m.num_components, generator=gen)
    assert torch.allclose(compiled(c), m(c), atol=1e-5)
    c64 = torch.randn(2, 4, generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: m64(x), (c64,))
