import torch

from torchmorph import Mesh
from torchmorph.align import SimilarityTransform
from torchmorph.fit import coefficient_posterior, fit_scan
from torchmorph.io import load_sfm_model

from conftest import random_rotation


def _scan_of_model_face(data, k=20, seed=0):
    m = load_sfm_model(data / "sfm" / "sfm_shape_3448.npz").truncate(k)
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(1, k, generator=g)
    x = m(c)[0]
    T = SimilarityTransform(torch.tensor([0.001]), random_rotation(1, g).float(), torch.tensor([[0.1, 0.2, 0.3]]))
    return m, x, T, c[0]


def test_coefficient_posterior_with_vertex_observations_matches_model_posterior(data):
    m = load_sfm_model(data / "sfm" / "sfm_shape_3448.npz").truncate(10).double()
    ids = torch.tensor([3, 100, 2000, 3000])
    y = m.mean[ids] + 3.0
    mu, _ = coefficient_posterior(m, torch.tensor([[1.0, 0.0, 0.0]]).expand(4, 3).double(),
                                  ids[:, None].expand(4, 3), y, noise_variance=0.5)
    post = m.posterior(ids, y, 0.5)
    assert torch.allclose(m(mu[None])[0], post.mean, atol=1e-8)


def test_fit_complete_and_half_scans(data):
    m, x, T, c = _scan_of_model_face(data)
    scan = Mesh(T.apply(x[None])[0], m.faces)
    lm = T.apply(x[m.landmark_ids][None])[0]
    r = fit_scan(m, scan, lm, noise_std=0.1, max_iter=20)
    err = (r.reconstruction - scan.vertices).norm(dim=-1) / 0.001           # mm
    assert float(err.mean()) < 1.0
    assert r.reconstruction_stddev.shape == (m.num_vertices,)
    # half scan (subject's left removed): the missing half is reconstructed better than the mean
    keep = (x[m.faces][:, :, 0] < 0).all(1)
    half = Mesh(scan.vertices, m.faces[keep])
    r2 = fit_scan(m, half, lm, noise_std=0.5, max_iter=20)
    miss = x[:, 0] > 10
    e_fit = ((r2.reconstruction - scan.vertices).norm(dim=-1) / 0.001)[miss].mean()
    mean_shape = r2.transform.apply(m.mean[None])[0]
    e_mean = ((mean_shape - scan.vertices).norm(dim=-1) / 0.001)[miss].mean()
    assert float(e_fit) < 0.5 * float(e_mean)
