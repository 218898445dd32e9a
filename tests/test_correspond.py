import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from torchmorph import Landmarks, Mesh
from torchmorph.align import SimilarityTransform, fit_tps, procrustes
from torchmorph.correspond import (RefineConfig, check_reference, closest_point_on_mesh, correspond, correspond_batch,
                                   nearest_neighbors, select_reference)
from torchmorph.data import procedural_faces
from torchmorph.errors import (DegenerateError, LandmarkError, MeshError, MirroredLandmarksError, NonFiniteError,
                               ShapeError)
from torchmorph.evaluate.correspondence import held_out_landmark_error, region_means, score_held_out
from torchmorph.ops import PointIndex, SurfaceIndex
from torchmorph.structures import compute_vertex_normals

from conftest import assert_moves_every_tensor, random_rotation, tensors_of


@pytest.mark.parametrize("backend, M", [("kdtree", 200), ("torch", 200), ("grid", 200), ("auto", 40)])   # auto, 40: few
def test_nearest_neighbors_match_brute_force_and_ckdtree(gen, backend, M):
    B, N = 3, 500
    q = torch.randn(B, M, 3, generator=gen, dtype=torch.float64) * 100 + 1e5   # far from the origin
    p = torch.randn(B, N, 3, generator=gen, dtype=torch.float64) * 100 + 1e5
    ql = torch.tensor([M, M // 4, 0])
    pl = torch.tensor([500, 10, 300])
    nn = nearest_neighbors(q, p, query_lengths=ql, point_lengths=pl, backend=backend)
    for b in range(B):
        m, n = int(ql[b]), int(pl[b])
        assert bool((nn.indices[b, m:] == -1).all()) and bool(torch.isinf(nn.distances[b, m:]).all())
        if m == 0:
            continue
        brute = torch.cdist(q[b, :m], p[b, :n], compute_mode="donot_use_mm_for_euclid_dist").argmin(-1)
        d, i = cKDTree(p[b, :n].numpy()).query(q[b, :m].numpy())
        assert torch.equal(nn.indices[b, :m], brute)
        assert np.array_equal(nn.indices[b, :m].numpy(), i)
        assert np.allclose(nn.distances[b, :m].numpy(), d, rtol=1e-12)


def test_nearest_neighbors_max_distance_and_empty(gen):
    q = torch.randn(100, 3, generator=gen)
    p = torch.randn(50, 3, generator=gen)
    nn = nearest_neighbors(q, p, max_distance=0.3)
    full = nearest_neighbors(q, p)
    assert torch.equal(nn.found, full.distances <= 0.3)
    assert bool((nn.indices[~nn.found] == -1).all())
    empty = nearest_neighbors(q[None], p[None], point_lengths=torch.tensor([0]))
    assert not bool(empty.found.any())
    for backend in ("kdtree", "grid", "torch"):          # max_distance 0: coincident points still match
        same = nearest_neighbors(p[:10], p, max_distance=0.0, backend=backend)
        assert torch.equal(same.indices, torch.arange(10)) and bool((same.distances == 0).all()), backend


@pytest.mark.parametrize("dim", [1, 6])
def test_nearest_neighbors_in_other_dimensions_and_point_index(gen, dim):
    q = torch.randn(300, dim, generator=gen, dtype=torch.float64)
    p = torch.randn(700, dim, generator=gen, dtype=torch.float64)
    brute = torch.cdist(q, p, compute_mode="donot_use_mm_for_euclid_dist")
    d_ref, i_ref = cKDTree(p.numpy()).query(q.numpy())
    index = PointIndex(p)
    grid = [nearest_neighbors(q, p, backend="grid"), PointIndex(p, backend="grid").query(q)] if dim >= 3 else []
    for nn in (nearest_neighbors(q, p), nearest_neighbors(q, p, backend="torch"), index.query(q), index.query(q), *grid):
        assert torch.equal(nn.indices, brute.argmin(-1)) and np.array_equal(nn.indices.numpy(), i_ref)
        assert np.allclose(nn.distances.numpy(), d_ref, rtol=1e-12)
    near = index.query(q, max_distance=0.5)
    assert torch.equal(near.found, brute.min(-1).values <= 0.5)
    assert bool((near.indices[~near.found] == -1).all()) and bool(torch.isinf(near.distances[~near.found]).all())
    assert index.query(q[:0]).indices.shape == (0,)
    assert not bool(PointIndex(p[:0]).query(q).found.any())
    with pytest.raises(ShapeError):
        nearest_neighbors(q, torch.randn(10, dim + 1, dtype=torch.float64))
    with pytest.raises(ShapeError):
        index.query(torch.randn(10, dim + 1, dtype=torch.float64))


def _sheet(gen, n, sets=1):
    """A wavy sheet of ``n`` points per set (a scan-like surface), far from the origin."""
    uv = torch.rand(sets, n, 2, generator=gen, dtype=torch.float64) * 50
    return torch.stack([uv[..., 0], uv[..., 1], 4 * torch.sin(uv[..., 0] / 6)], -1) + 1e4


@pytest.mark.parametrize("k, coarse", [(1, False), (5, False), (40, False), (1, True), (5, True)])
def test_point_grid_knn_matches_ckdtree(gen, k, coarse, monkeypatch):
    import torchmorph.ops.grid as grid_module
    from torchmorph.ops.grid import PointGrid

    if coarse:                          # queries without a candidate ask the grid of every 16th point
        monkeypatch.setattr(grid_module, "COARSE_MIN_POINTS", 8)
        calls = []
        monkeypatch.setattr(PointGrid, "_coarse", lambda self, f=PointGrid._coarse: calls.append(1) or f(self))

    p = _sheet(gen, 4000, sets=3)                                        # 3 sets, sizes 4000 / 3 / 0
    sizes = [4000, 3, 0]
    pts = torch.cat([p[b, :n] for b, n in enumerate(sizes)])
    sets = torch.cat([torch.full((n,), b) for b, n in enumerate(sizes)])
    # queries on, near and far off each sheet (up to 30 cell widths, and one 1e6 away)
    q = p[:, torch.randperm(4000, generator=gen)[:600]] + \
        torch.randn(3, 600, 3, generator=gen, dtype=torch.float64) * torch.tensor([0.0, 0.3, 3.0, 30.0]).repeat(150)[:, None]
    q[:, 0] = 1e6
    grid = PointGrid(pts, sets, 3)
    for max_distance in (None, 2.0):
        idx, dist = grid.knn(q.reshape(-1, 3), k, torch.arange(3).repeat_interleave(600), max_distance)
        idx, dist = idx.reshape(3, 600, k), dist.reshape(3, 600, k)
        for b, n in enumerate(sizes):
            if n == 0:
                assert bool((idx[b] == -1).all()) and bool(torch.isinf(dist[b]).all())
                continue
            ub = np.inf if max_distance is None else max_distance
            d, i = cKDTree(p[b, :n].numpy()).query(q[b].numpy(), k=k, distance_upper_bound=ub)
            d, i = d.reshape(600, k), i.reshape(600, k)
            found = np.isfinite(d)
            assert np.array_equal(idx[b].numpy() >= 0, found)
            assert np.allclose(dist[b].numpy()[found], d[found], rtol=1e-12, atol=1e-9)
            start = sum(sizes[:b])
            assert np.array_equal(idx[b].numpy()[found] - start, i[found])   # random data: no ties
    if coarse:
        assert calls
    same = PointGrid(torch.zeros(50, 3, dtype=torch.float64) + 7.0)         # every point in one place
    i, d = same.knn(torch.tensor([[7.0, 7.0, 8.0]], dtype=torch.float64), 3)
    assert torch.equal(i, torch.tensor([[0, 1, 2]])) and torch.allclose(d, torch.ones(1, 3, dtype=torch.float64))


@pytest.mark.parametrize("r, balls", [(1, False), (2, False), (3, True), (6, True)])
def test_point_grid_blocks_hold_every_point_within_their_margin(gen, r, balls):
    """What a pass searches (a block, or the block's cells that meet a ball) holds every point
    nearer than the margin it reports, so a k-th candidate within the margin is exact."""
    from torchmorph.ops.grid import PointGrid, expand_ranges

    assert expand_ranges(torch.tensor([5, 0, 9]), torch.tensor([2, 0, 3]))[0].tolist() == [5, 6, 9, 10, 11]

    p = _sheet(gen, 4000)[0]
    grid = PointGrid(p)
    lo, hi = p.min(0).values, p.max(0).values
    q = lo - 5 + (hi - lo + 10) * torch.rand(800, 3, generator=gen, dtype=torch.float64)   # around and beyond
    ball = 3 * torch.rand(800, generator=gen, dtype=torch.float64) * grid.h[0] if balls else None
    start, count, margin = grid._ranges(q, torch.zeros(800, dtype=torch.int64), r, ball)
    qc, pc = grid._cells(q, torch.zeros(800, dtype=torch.int64)), grid._cells(p, torch.zeros(4000, dtype=torch.int64))
    inside = ((pc[None] - qc[:, None]).abs() <= r).all(-1)                  # (800, 4000) in the query's block
    if not balls:
        assert torch.equal(count.sum(1), inside.sum(1))
    else:                                                                     # fewer: only cells that meet the ball
        assert bool((count.sum(1) <= inside.sum(1)).all()) and int(count.sum()) < int(inside.sum())
    counted = torch.zeros(800, 4000, dtype=torch.bool)                      # the points in the counted ranges
    pos, run = expand_ranges(start.reshape(-1), count.reshape(-1))
    counted[run // count.shape[1], grid.order[pos]] = True
    d = torch.cdist(q, p)
    assert not bool(((d <= margin[:, None]) & ~counted).any())               # every point within the margin counted
    outside = d.masked_fill(inside, float("inf")).min(1).values              # nearest point outside the block
    assert bool((outside >= margin).all())


@pytest.mark.parametrize("backend", ["kdtree", "torch", "grid"])
def test_nearest_neighbor_distance_gradients_match_finite_differences(gen, backend):
    """Nearest-neighbour distances are differentiable in queries and points (the neighbour held
    fixed, exact wherever it is unique): autograd equals central differences of the search."""
    q = torch.randn(1, 25, 3, generator=gen, dtype=torch.float64).requires_grad_(True)
    p = torch.randn(1, 60, 3, generator=gen, dtype=torch.float64).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: nearest_neighbors(a, b, backend=backend).distances, (q, p), eps=1e-7,
                                    atol=1e-5)


def test_nearest_neighbors_grid_ragged_and_differentiable(gen):
    p = _sheet(gen, 3000, sets=2).float()
    q = (p[:, :500] + torch.randn(2, 500, 3, generator=gen)).requires_grad_(True)
    ql, pl = torch.tensor([500, 120]), torch.tensor([3000, 40])
    grid = nearest_neighbors(q, p, query_lengths=ql, point_lengths=pl, backend="grid")
    tree = nearest_neighbors(q.detach(), p, query_lengths=ql, point_lengths=pl, backend="kdtree")
    assert torch.equal(grid.indices, tree.indices)
    assert torch.allclose(grid.distances.detach(), tree.distances, rtol=1e-6)
    grid.distances[grid.found].sum().backward()
    assert q.grad is not None and bool(torch.isfinite(q.grad).all()) and float(q.grad[1, 120:].abs().sum()) == 0.0
    index = PointIndex(p[0].double(), backend="grid")
    i5, d5 = index.knn(q[0].detach().double(), 5)
    d_ref, i_ref = cKDTree(p[0].double().numpy()).query(q[0].detach().double().numpy(), k=5)
    assert np.array_equal(i5.numpy(), i_ref) and np.allclose(d5.numpy(), d_ref, rtol=1e-12)
    with pytest.raises(ValueError, match="at least 3"):
        PointIndex(torch.randn(10, 2), backend="grid")


def _random_mesh(gen, subdivisions=2):
    import trimesh

    tm = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = torch.as_tensor(tm.vertices) + 0.05 * torch.randn(len(tm.vertices), 3, generator=gen, dtype=torch.float64)
    f = torch.as_tensor(tm.faces)
    keep = v[f].mean(1)[:, 2] < 0.6                  # an open surface, with a border
    return Mesh(v, f[keep])


@pytest.mark.parametrize("backend", ["rings", "aabb", "sites", "sites-grid"])
def test_closest_point_matches_trimesh_brute_force(gen, backend):
    import trimesh

    m = _random_mesh(gen)
    q = torch.randn(300, 3, generator=gen, dtype=torch.float64) * 0.8
    if backend == "sites-grid":                   # the CUDA site search (a grid, not a k-d tree), here on the CPU
        sp = SurfaceIndex(m.vertices, m.faces, backend="sites", site_search="grid").query(q)
    else:
        sp = closest_point_on_mesh(q, m.vertices, m.faces, backend=backend)
    tri = m.vertices[m.faces].numpy()
    best = np.full(len(q), np.inf)
    for i in range(len(q)):
        cp = trimesh.triangles.closest_point(tri, np.repeat(q[i:i + 1].numpy(), len(tri), 0))
        best[i] = np.linalg.norm(cp - q[i].numpy(), axis=1).min()
    assert np.allclose(sp.distances.numpy(), best, atol=1e-12)
    rebuilt = (sp.barycentric[:, :, None] * m.vertices[m.faces[sp.face_index]]).sum(1)
    assert torch.allclose(rebuilt, sp.points, atol=1e-12)
    assert bool((sp.barycentric >= 0).all())


@pytest.mark.parametrize("backend", ["rings", "aabb", "sites"])
def test_closest_point_distance_gradients_match_finite_differences(gen, backend):
    """The distance to the surface is differentiable in the queries and the vertices: its
    gradient (the face and barycentric choice held fixed, which the envelope theorem makes
    exact for a unique closest point) equals central differences of the whole search."""
    m = _random_mesh(gen, subdivisions=1)
    q = (torch.randn(30, 3, generator=gen, dtype=torch.float64) * 0.8).requires_grad_(True)
    v = m.vertices.clone().requires_grad_(True)

    def dist(qq, vv):
        return closest_point_on_mesh(qq, vv, m.faces, backend=backend).distances

    assert torch.autograd.gradcheck(dist, (q, v), eps=1e-7, atol=1e-5)


@pytest.mark.parametrize("backend", ["rings", "aabb", "sites"])
def test_closest_point_boundary_flag(backend):
    # unit square in z = 0, two triangles
    v = torch.tensor([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=torch.float64)
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    q = torch.tensor([[0.5, 0.5, 1.0],      # above the interior
                      [0.4, 0.6, -0.2],     # below the interior, near the shared (interior) edge
                      [1.5, 0.5, 0.0],      # beyond the right border
                      [-1.0, -1.0, 0.3]], dtype=torch.float64)  # beyond a corner
    sp = closest_point_on_mesh(q, v, f, backend=backend)
    assert sp.on_boundary.tolist() == [False, False, True, True]
    assert torch.allclose(sp.points[2], torch.tensor([1.0, 0.5, 0.0], dtype=torch.float64))


def test_boundary_flags_of_some_vertices_equal_the_whole_boundary(gen):
    from torchmorph.ops import boundary_edges, boundary_vertex_flags

    tet = torch.tensor([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])          # closed: no boundary
    assert not boundary_edges(tet, 4)[1].any()
    square = torch.tensor([[0, 1, 2], [0, 2, 3]])                          # open: the diagonal is inner
    eb, vb = boundary_edges(square, 4)
    assert eb.tolist() == [[True, True, False], [False, True, True]] and vb.all()
    face = procedural_faces(1, seed=2, resolution=40).mesh(0)
    keep = torch.rand(face.num_faces, generator=gen) > 0.05                # holes: 5% of the faces gone
    f = face.faces[keep]
    whole = boundary_edges(f, face.num_vertices)[1]
    ids = torch.randint(0, face.num_vertices, (700,), generator=gen)        # repeats included
    assert torch.equal(boundary_vertex_flags(f, face.num_vertices, ids), whole[ids])
    assert 0.05 < float(whole[ids].float().mean()) < 0.95


@pytest.mark.parametrize("backend", ["rings", "aabb", "sites"])
def test_closest_point_handles_slivers(gen, backend):
    # a long sliver among small triangles must not break exactness
    m = _random_mesh(gen)
    v = torch.cat([m.vertices, torch.tensor([[3.0, 0, 0], [3.0, 0.01, 0]], dtype=torch.float64)])
    f = torch.cat([m.faces, torch.tensor([[0, len(v) - 2, len(v) - 1]])])
    q = torch.tensor([[2.0, 0.3, 0.0], [0.1, 0.1, 0.1]], dtype=torch.float64)
    sp = closest_point_on_mesh(q, v, f, backend=backend)
    import trimesh
    tri = v[f].numpy()
    for i in range(2):
        cp = trimesh.triangles.closest_point(tri, np.repeat(q[i:i + 1].numpy(), len(tri), 0))
        assert abs(float(sp.distances[i]) - np.linalg.norm(cp - q[i].numpy(), axis=1).min()) < 1e-12


def _wavy_sheet(gen, n=48, holes=0.03):
    """A wavy height field on a jittered grid, with holes, a few spikes (long triangles) and
    an isolated vertex: what a range scan looks like."""
    u = torch.linspace(0, 1, n, dtype=torch.float64)
    x, y = torch.meshgrid(u, u, indexing="ij")
    v = torch.stack([x, y, 0.1 * torch.sin(6 * x) * torch.cos(4 * y)], -1).reshape(-1, 3)
    v = v + 0.003 * torch.randn(v.shape, generator=gen, dtype=torch.float64)
    i = torch.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].reshape(-1), i[1:, :-1].reshape(-1), i[1:, 1:].reshape(-1), i[:-1, 1:].reshape(-1)
    f = torch.cat([torch.stack([a, b, c], 1), torch.stack([a, c, d], 1)])
    f = f[torch.rand(len(f), generator=gen, dtype=torch.float64) > holes]
    spikes = torch.randint(0, n * n, (6,), generator=gen)
    v[spikes, 2] += 0.5                                       # their triangles become long
    v = torch.cat([v, torch.tensor([[0.5, 0.5, 2.0]], dtype=torch.float64)])   # in no face
    return v, f


@pytest.mark.parametrize("whole", [True, False])              # False: far queries searched by rings too
@pytest.mark.parametrize("stages", [None, (4,)])             # (4,): most queries take the ball fallback
def test_rings_search_equals_aabb_tree_and_brute_force(gen, monkeypatch, stages, whole):
    """The default CPU search (triangles around the nearby vertices, long ones in their own
    tree; the queries far from the mesh in a tree of the whole mesh when they are many) against
    libigl's AABB tree over every triangle and trimesh's brute force: the same distances near the
    surface, above holes, far away and under ``max_distance``."""
    import trimesh

    import torchmorph.ops.closest_point as cp

    if stages is not None:
        monkeypatch.setattr(cp, "RING_STAGES", stages)
    if not whole:
        monkeypatch.setattr(cp, "RINGS_FAR_FACES_PER_QUERY", 1e-9)   # never enough of them
    v, f = _wavy_sheet(gen)
    q = torch.cat([torch.rand(600, 3, generator=gen, dtype=torch.float64) * torch.tensor([1.0, 1.0, 0.2]) - 0.1,
                   torch.randn(100, 3, generator=gen, dtype=torch.float64)])      # near, and far
    idx = SurfaceIndex(v, f, backend="rings")
    rings, aabb = idx.query(q), SurfaceIndex(v, f, backend="aabb").query(q)
    assert idx._rings.long_ids.numel() > 0                   # the spikes' triangles
    assert (idx._rings.whole is not None) == whole
    if whole:                                                # only far queries: the rest is never built
        far_only = 0.3 * torch.randn(200, 3, generator=gen, dtype=torch.float64) + torch.tensor([0.5, 0.5, 3.0])
        fresh = SurfaceIndex(v, f, backend="rings")
        got = fresh.query(far_only)
        assert fresh._rings.whole is not None and not fresh._rings.short_done and not fresh._rings.long_done
        want = SurfaceIndex(v, f, backend="aabb").query(far_only)
        assert torch.allclose(got.distances, want.distances, atol=1e-12, rtol=0)
    assert torch.allclose(rings.distances, aabb.distances, atol=1e-12, rtol=0)
    assert torch.allclose(rings.points, barycentric_point(v, f, rings), atol=1e-12)
    tri = v[f].numpy()
    for i in range(0, len(q), 35):
        cp_ = trimesh.triangles.closest_point(tri, np.repeat(q[i:i + 1].numpy(), len(tri), 0))
        assert abs(float(rings.distances[i]) - np.linalg.norm(cp_ - q[i].numpy(), axis=1).min()) < 1e-12
    # max_distance: exact within it; beyond it, a surface point that is beyond it too
    far = SurfaceIndex(v, f, backend="rings").query(q, max_distance=0.05)
    near = aabb.distances <= 0.05
    assert near.sum() > 100 and (~near).sum() > 100
    assert torch.allclose(far.distances[near], aabb.distances[near], atol=1e-12, rtol=0)
    assert bool((far.distances[~near] > 0.05).all())
    assert torch.allclose(far.points, barycentric_point(v, f, far), atol=1e-12)
    # float32 meshes: the same triangles' distances to float32 precision
    r32 = SurfaceIndex(v.float(), f, backend="rings").query(q.float())
    assert torch.allclose(r32.distances.double(), aabb.distances, atol=1e-5, rtol=0)
    # "auto" on CPU: rings for a few queries near a big mesh; the AABB tree for many, or far
    n = len(f) // cp.RINGS_FACES_PER_QUERY
    near_q = v[:n] + 0.002 * torch.randn(n, 3, generator=gen, dtype=torch.float64)
    choice = []
    for queries in (near_q, q, near_q + torch.tensor([0, 0, 0.3], dtype=torch.float64)):
        index = SurfaceIndex(v, f)
        index.query(queries)
        choice.append(index.backend)
    assert choice == ["rings", "aabb", "aabb"]


def test_closest_point_without_libigl(gen, monkeypatch):
    """Without libigl, "auto" on CPU takes the rings search, its long triangles the sites search:
    the same distances as libigl's tree."""
    import torchmorph.ops.closest_point as cp

    v, f = _wavy_sheet(gen)
    q = torch.rand(400, 3, generator=gen, dtype=torch.float64) * torch.tensor([1.0, 1.0, 0.2]) - 0.1
    aabb = SurfaceIndex(v, f, backend="aabb").query(q)
    monkeypatch.setattr(cp, "_IGL", None)
    idx = SurfaceIndex(v, f)
    r = idx.query(q)
    assert idx.backend == "rings" and idx._rings.long.backend == "sites"
    assert torch.allclose(r.distances, aabb.distances, atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="libigl"):
        SurfaceIndex(v, f, backend="aabb")


def test_rings_search_finds_a_triangle_whose_corners_are_farther_than_other_vertices(monkeypatch):
    """The certificate at work: a query 0.01 above a grid triangle whose corners are farther
    from it than the 9 vertices of a small fan of triangles 0.2 above it. Searching only the
    nearest vertices' triangles (no certificate) would report the fan."""
    import torchmorph.ops.closest_point as cp

    monkeypatch.setattr(cp, "RING_STAGES", (4,))
    g = torch.arange(5, dtype=torch.float64)
    x, y = torch.meshgrid(g, g, indexing="ij")
    grid = torch.stack([x, y, torch.zeros_like(x)], -1).reshape(-1, 3)              # spacing 1, z = 0
    i = torch.arange(25).reshape(5, 5)
    a_, b_, c_, d_ = i[:-1, :-1].reshape(-1), i[1:, :-1].reshape(-1), i[1:, 1:].reshape(-1), i[:-1, 1:].reshape(-1)
    base = torch.cat([torch.stack([a_, b_, c_], 1), torch.stack([a_, c_, d_], 1)])
    target = int(((base == 6) .any(1) & (base == 11).any(1) & (base == 12).any(1)).nonzero())   # (1,1) (2,1) (2,2)
    q = grid[[6, 11, 12]].mean(0, keepdim=True) + torch.tensor([[0, 0, 0.01]], dtype=torch.float64)
    ang = torch.linspace(0, 2 * torch.pi, 9, dtype=torch.float64)[:-1]
    hub = q + torch.tensor([[0, 0, 0.2]], dtype=torch.float64)
    rim = hub + 0.25 * torch.stack([ang.cos(), ang.sin(), torch.full_like(ang, 0.1)], -1)
    v = torch.cat([grid, hub, rim])
    fan = torch.stack([torch.full((8,), 25), 26 + torch.arange(8), 26 + (torch.arange(8) + 1) % 8], 1)
    f = torch.cat([base, fan])
    nearest_corner = float(torch.cdist(q, grid[[6, 11, 12]]).min())
    assert int((torch.cdist(q, v[25:]) < nearest_corner).sum()) == 9                  # the whole fan is nearer
    r = SurfaceIndex(v, f, backend="rings").query(q)
    assert r.face_index.tolist() == [target] and float(r.distances[0]) == pytest.approx(0.01, abs=1e-12)


def test_hit_normals_agree_on_a_shared_edge():
    """A hit on the edge two triangles share gets the same normal from either triangle, between
    their face normals (a folded square); an interior hit of a lone triangle its face normal."""
    from torchmorph.correspond.dense import hit_normals

    v = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1]], dtype=torch.float64)
    f = torch.tensor([[0, 1, 2], [1, 3, 2]])                                 # shared edge 1-2
    mid_a = torch.tensor([[0.0, 0.5, 0.5]], dtype=torch.float64)            # on edge 1-2 in face 0
    mid_b = torch.tensor([[0.5, 0.0, 0.5]], dtype=torch.float64)            # the same point in face 1
    na = hit_normals(v, f, torch.tensor([0]), mid_a)
    nb = hit_normals(v, f, torch.tensor([1]), mid_b)
    assert torch.allclose(na, nb, atol=1e-12)
    from torchmorph.structures import compute_face_normals
    fn = compute_face_normals(v, f)
    # in the plane of the two face normals, on the arc between them
    assert abs(float(torch.linalg.det(torch.stack([na[0], fn[0], fn[1]])))) < 1e-12
    cos = fn @ na[0]
    assert bool((cos > 0).all()) and float(cos.min()) > float(fn[0] @ fn[1])
    flat = hit_normals(v[:3], f[:1], torch.tensor([0]), torch.full((1, 3), 1 / 3, dtype=torch.float64))
    assert torch.allclose(flat[0], fn[0], atol=1e-12)


def barycentric_point(v, f, sp):
    return (sp.barycentric[:, :, None].to(v.dtype) * v[f[sp.face_index]]).sum(1)


@pytest.fixture(scope="module")
def face():
    pop = procedural_faces(2, seed=4, resolution=64, dtype=torch.float64)
    return pop


def _similar(mesh, lm, seed):
    g = torch.Generator().manual_seed(seed)
    T = SimilarityTransform(torch.tensor([0.001], dtype=torch.float64), random_rotation(1, g),
                            torch.tensor([[0.3, -0.2, 1.0]], dtype=torch.float64))
    return Mesh(T.apply(mesh.vertices), mesh.faces), T.apply(lm.points)


@pytest.mark.parametrize("kw", [dict(target="vertex", localize="inverse_tps"),
                                dict(target="vertex", localize="barycentric"),
                                dict(target="surface", localize="barycentric"),
                                dict(refine="tps")])
def test_similarity_copy_has_zero_error(face, kw):
    ref, lm = face.mesh(0), face.landmarks(0)
    scan, scan_lm = _similar(ref, lm, seed=1)              # metres, rotated: same face
    c = correspond(ref, lm, scan, scan_lm, **kw)
    assert c.coverage == 1.0
    assert float((c.points - scan.vertices).norm(dim=-1).max()) < 1e-9
    assert float(c.transform.scale[0]) == pytest.approx(1000.0, rel=1e-9)


def test_a_threshold_in_other_units_than_the_reference_warns(face):
    """A finite threshold over half the reference's size (mm given to a reference in metres)
    accepts about everything: UnitsWarning; inf, the default and a face-sized one do not warn."""
    import warnings

    from torchmorph.errors import UnitsWarning

    ref, lm = face.mesh(0), face.landmarks(0)
    metres = Mesh(ref.vertices / 1000, ref.faces)
    scan, scan_lm = _similar(ref, lm, seed=1)                     # in metres
    with pytest.warns(UnitsWarning, match=r"threshold 5 is .* times the reference's size .* inf accepts every match"):
        correspond(metres, lm.points / 1000, scan, scan_lm, threshold=5.0)
    with pytest.warns(UnitsWarning, match="threshold 5 is"):
        correspond_batch(metres, lm.points / 1000, [scan], [scan_lm], threshold=5.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnitsWarning)
        for t in (None, float("inf"), 0.005):
            correspond(metres, lm.points / 1000, scan, scan_lm, threshold=t)


@pytest.mark.parametrize("kw", [dict(refine="tps"), dict(target="vertex", max_normal_angle=45.0),
                                dict(target="surface", max_normal_angle=45.0)])
def test_scan_wound_the_other_way_is_corresponded_the_same(face, kw):
    """Reversed winding (normals inward, as some scanners export) changes nothing: the normal
    tests compare the scan's normals with the reference's after matching their orientation."""
    from torchmorph.structures import orientation_sign

    ref, lm, scan, slm = face.mesh(0), face.landmarks(0), face.mesh(1), face.landmarks(1)
    flipped = Mesh(scan.vertices, scan.faces[:, [0, 2, 1]])
    assert orientation_sign(scan.vertices, scan.faces) == 1.0 == -orientation_sign(flipped.vertices, flipped.faces)
    a = correspond(ref, lm, scan, slm, **kw)
    b = correspond(ref, lm, flipped, slm, **kw)
    assert b.diagnostics["scan_orientation"] == "reversed" and a.diagnostics["scan_orientation"] == "same"
    # (a hit on an edge may name either triangle: a borderline normal test can go either way)
    assert int((a.valid != b.valid).sum()) <= 2 and a.coverage > 0.9
    both = a.valid & b.valid
    assert float((a.points - b.points)[both].norm(dim=-1).max()) < 1e-6
    if "refine" in kw:
        assert b.diagnostics["refine_history"][-1]["pairs"] == a.diagnostics["refine_history"][-1]["pairs"] > 1000


def test_tps_warped_copy_has_zero_error(face):
    ref, lm = face.mesh(0), face.landmarks(0)
    g = torch.Generator().manual_seed(3)
    scan_lm = lm.points + 0.7 * torch.randn(lm.points.shape, generator=g, dtype=torch.float64)
    warp = fit_tps(scan_lm[None], lm.points[None])            # scan -> reference, as the pipeline fits it
    inv = warp.invert(ref.vertices[None])
    assert inv.converged
    scan = Mesh(inv.points[0], ref.faces)                     # the scan that this TPS maps onto the reference
    c = correspond(ref, lm, scan, scan_lm)                    # the landmark TPS undoes the warp
    assert c.coverage == 1.0
    assert float((c.points - scan.vertices).norm(dim=-1).max()) < 1e-6
    # the paper's inverse-TPS localisation agrees with the exact one to the inversion residual
    ci = correspond(ref, lm, scan, scan_lm, localize="inverse_tps")
    W = c.tps(c.transform.apply(scan.vertices[None]))[0]
    resid = (c.transform.inverse().apply(c.tps.inverse()(W[None]))[0] - scan.vertices).norm(dim=-1)
    gap = (ci.points - c.points).norm(dim=-1)
    assert float(gap.max()) <= float(resid.max()) + 1e-9
    assert float(gap.max()) > 0                                # the inverse TPS is not exact


def test_threshold_boundary_and_normal_rejections(face):
    ref, lm = face.mesh(0), face.landmarks(0)
    v = ref.vertices
    # scan: the reference with its right half (x < -20) removed
    keep_f = (v[ref.faces][:, :, 0] > -20).all(1)
    scan = Mesh(v, ref.faces[keep_f])
    used = torch.unique(scan.faces)
    c = correspond(ref, lm, scan, lm.points, target="surface")
    removed = torch.ones(len(v), dtype=torch.bool)
    removed[used] = False
    far = removed & (v[:, 0] < -25)
    assert not bool(c.valid[far].any())                      # they project onto the cut: boundary
    c_nob = correspond(ref, lm, scan, lm.points, target="surface", reject_boundary=False,
                       threshold=float("inf"))
    assert bool(c_nob.valid[far].all())                      # accepted when the rejection is off
    # threshold: a small bump of 4 mm on the scan; threshold 2 mm rejects the bump's vertices
    bump = v.clone()
    idx = torch.nonzero((v[:, :2] - v[face.topology.nose_tip_id, :2]).norm(dim=-1) < 8).reshape(-1)
    bump[idx, 2] += 4.0
    c_thr = correspond(ref, lm, Mesh(bump, ref.faces), lm.points, threshold=2.0, target="vertex")
    assert not bool(c_thr.valid[idx].any()) and float(c_thr.valid.float().mean()) > 0.9
    # normals: a patch of the scan wound the other way (its normals opposite the rest's) is
    # rejected; the whole scan wound the other way is only another orientation: all accepted
    patch = v[ref.faces].mean(1)[:, 0] > 25
    mixed = Mesh(v, torch.where(patch[:, None], ref.faces.flip(1), ref.faces))
    c_n = correspond(ref, lm, mixed, lm.points, target="surface", max_normal_angle=60.0)
    in_patch = torch.zeros(len(v), dtype=torch.bool)
    in_patch[torch.unique(ref.faces[patch])] = True
    inner = torch.zeros(len(v), dtype=torch.bool)                      # not on the patch's rim either
    inner[torch.unique(ref.faces[~patch])] = True
    assert c_n.diagnostics["scan_orientation"] == "same" and 0.05 < float(in_patch.float().mean()) < 0.3
    assert not bool(c_n.valid[in_patch & ~inner].any()) and bool(c_n.valid[inner & ~in_patch].all())
    assert correspond(ref, lm, mixed, lm.points, target="surface").coverage == 1.0
    flipped = Mesh(v, ref.faces.flip(1))
    c_f = correspond(ref, lm, flipped, lm.points, target="surface", max_normal_angle=60.0)
    assert c_f.diagnostics["scan_orientation"] == "reversed" and c_f.coverage == 1.0


@pytest.mark.parametrize("normal_weight, density", [(RefineConfig().normal_weight, None),   # (x, w n) pairs
                                                     (RefineConfig().normal_weight, 0.5),    # a subsampled scan index
                                                     (0.0, None)])                           # position alone
def test_refinement_beats_landmark_tps_on_a_different_face(face, normal_weight, density, monkeypatch):
    if density is not None:              # index only half as many scan vertices as the reference has
        monkeypatch.setattr("torchmorph.correspond.refine.PAIRING_DENSITY", density)
    ref, lm = face.mesh(0), face.landmarks(0)
    other, other_lm = face.mesh(1), face.landmarks(1)
    g = torch.Generator().manual_seed(0)
    noisy = other_lm.points + 1.0 * torch.randn(other_lm.points.shape, generator=g, dtype=torch.float64)
    truth = other.vertices                                    # same topology: vertex i <-> vertex i
    errs = {}
    for name, kw in {"paper": dict(target="surface"),
                     "refined": dict(refine=RefineConfig(normal_weight=normal_weight))}.items():
        c = correspond(ref, lm, other, noisy, **kw)
        errs[name] = float((c.points - truth).norm(dim=-1)[c.valid].mean())
        assert c.coverage > 0.85
    assert errs["refined"] < 0.8 * errs["paper"]


def test_bad_input_raises(face):
    ref, lm = face.mesh(0), face.landmarks(0)
    with pytest.raises(LandmarkError, match="counts differ"):
        correspond(ref, lm, ref, lm.points[:-1])
    bad = lm.points.clone()
    bad[2, 1] = float("nan")
    with pytest.raises(NonFiniteError, match="scan landmarks"):
        correspond(ref, lm, ref, bad)
    with pytest.raises(MeshError, match="no faces"):
        correspond(ref, lm, Mesh(ref.vertices, torch.zeros(0, 3, dtype=torch.long)), lm.points)
    with pytest.raises(LandmarkError, match="at least 5"):
        correspond(ref, lm.points[:4], ref, lm.points[:4])
    with pytest.raises(ValueError, match="target"):
        correspond(ref, lm, ref, lm.points, target="edges")
    for kw, says in ((dict(threshold=0.0), "threshold must be positive"),      # would accept nothing
                     (dict(relative_threshold=-0.1), "relative_threshold must be a positive number"),
                     (dict(max_normal_angle=-5.0), r"max_normal_angle must be in \(0, 180\]")):
        with pytest.raises(ValueError, match=says):
            correspond(ref, lm, ref, lm.points, **kw)
        with pytest.raises(ValueError, match=says):
            correspond_batch(ref, lm, [ref], [lm.points], **kw)
    with pytest.raises(ValueError, match="localize='inverse_tps' is the paper's path"):    # not silently ignored
        correspond(ref, lm, ref, lm.points, refine="tps", localize="inverse_tps")
    same = lm.points[:1].expand_as(lm.points).clone()
    with pytest.raises(DegenerateError, match="scan landmarks: all .* points coincide"):
        correspond(ref, lm, ref, same)
    line = lm.points[:1] + torch.arange(lm.points.shape[0], dtype=lm.points.dtype)[:, None] * torch.tensor([1.0, 2.0, 0.5])
    with pytest.raises(DegenerateError, match="reference landmarks: .* lie on a line"):
        correspond(ref, line, ref, lm.points)
    metres = Mesh(ref.vertices / 1000, ref.faces)                 # the scan in metres, its landmarks in mm
    with pytest.raises(LandmarkError, match="scan landmarks: landmark .* units from the mesh.*other units"):
        correspond(ref, lm, metres, lm.points)
    correspond(ref, lm, metres, lm.points / 1000)                   # both in metres: fine
    with pytest.raises(LandmarkError, match="reference landmarks: landmark"):
        correspond(ref, lm.points + 500.0, ref, lm.points)          # another frame
    # landmarks in metres on a scan in mm whose origin is on its surface (at a landmark): every
    # landmark lies on the mesh, yet the alignment would blow the scan up 1000 times
    tip = lm.points[:1]
    with pytest.raises(LandmarkError, match="scan's landmarks span .* times as much; landmarks in other units"):
        correspond(ref, lm, ref, tip + (lm.points - tip) / 1000)
    # in cm on a scan in mm: their extent passes (face landmarks on a whole body span as little
    # of it), but most lie off the surface
    with pytest.raises(LandmarkError, match="scan landmarks lie off their mesh's surface: the median one .*cm or m against mm"):
        correspond(ref, lm, ref, tip + (lm.points - tip) / 10)
    holes = lm.points.clone()
    near = torch.cdist(lm.points[:5], ref.vertices).argmin(1)
    holes[:5] += 8.0 * compute_vertex_normals(ref.vertices, ref.faces)[near]     # a few 8 mm off (in holes): fine
    correspond(ref, lm, ref, holes)
    with pytest.raises(LandmarkError, match="at least 5 reference landmarks"):
        check_reference(ref, lm.points[:4])
    check_reference(ref, lm)                                       # a usable reference passes
    flat = ref.faces.clone()
    flat[:, 2] = flat[:, 1]                                       # every triangle has zero area
    with pytest.raises(MeshError, match="no triangle of non-zero area"):
        correspond(ref, lm, Mesh(ref.vertices, flat), lm.points, refine="tps")


def test_select_reference(face):
    meshes = [face.mesh(0), Mesh(face.mesh(0).vertices[:-10], face.mesh(0).faces[:0]), face.mesh(1)]
    assert select_reference(meshes) == 1
    assert select_reference(meshes, 2) == 2
    lms = [face.landmarks(0).points, face.landmarks(0).points * 1.01, face.landmarks(1).points * 3 + 7]
    assert select_reference(meshes, "medoid", landmarks=lms) in (0, 1)
    with pytest.raises(ValueError):
        select_reference(meshes, "medoid")
    assert select_reference(meshes, among=[0, 2]) == min((0, 2), key=lambda i: meshes[i].num_vertices)
    assert select_reference(meshes, "medoid", landmarks=lms, among=[2]) == 2
    for bad in ([], [3]):
        with pytest.raises(ValueError, match="among"):
            select_reference(meshes, among=bad)


def test_medoid_reference_of_landmark_files_that_lack_some():
    """Named landmark sets that differ: the medoid is the scan with the least mean Procrustes
    distance to the others, each pair compared on the names both have (a per-pair loop here)."""
    from torchmorph.align import procrustes
    from torchmorph.data import procedural_faces

    pop = procedural_faces(7, seed=4, resolution=30)
    meshes = [pop.mesh(i) for i in range(7)]
    full = [pop.landmarks(i) for i in range(7)]
    names = full[0].names
    assert select_reference(meshes, "medoid", landmarks=full) == select_reference(
        meshes, "medoid", landmarks=[lm.points for lm in full])                # named alike: as the arrays
    g = torch.Generator().manual_seed(0)
    sets = [lm.select([n for n in names if torch.rand(1, generator=g) > 0.3]) for lm in full]
    sets[5] = Landmarks(sets[5].points[:3], ("x", "y", "z"))                  # comparable with none

    def distance(a, b):                                                        # on the rows both have
        both = [n for n in a.names if n in b.names]
        if len(both) < 3:
            return float("nan")
        x, y = (lm.select(both).points.double() for lm in (a, b))
        x, y = ((p - p.mean(0)) / (p - p.mean(0)).norm() for p in (x, y))
        return float((procrustes(x, y, scaling=False).apply(x[None])[0] - y).square().sum() / len(both))

    from torchmorph.correspond.dense import _landmark_table, _pairwise_landmark_distances

    loop = np.array([[distance(a, b) if b is not a else np.nan for b in sets] for a in sets])
    for block_bytes in (1, 4000, 1 << 26):                         # one row, a few rows, all in one block
        d = _pairwise_landmark_distances(*_landmark_table(sets), block_bytes=block_bytes).numpy()
        np.testing.assert_allclose(d, loop, rtol=1e-9, atol=1e-12)    # NaN where the loop has NaN
    far = [Landmarks(lm.points.double() + 1e6, lm.names) for lm in sets]    # far from the origin: as exact
    np.testing.assert_allclose(_pairwise_landmark_distances(*_landmark_table(far)).numpy(), loop, rtol=1e-9)
    pairs = [[d for d in (distance(a, b) for b in sets if b is not a) if not np.isnan(d)] for a in sets]
    score = [sum(d) / len(d) if d else float("nan") for d in pairs]
    want = int(np.nanargmin(score))
    assert np.isnan(score[5]) and select_reference(meshes, "medoid", landmarks=sets) == want
    sets[want] = sets[want].with_points(torch.zeros(len(sets[want]), 3))      # all at one point: not comparable
    assert select_reference(meshes, "medoid", landmarks=sets) != want
    with pytest.raises(ValueError, match="no two scans have 3 landmarks in common"):
        select_reference(meshes, "medoid", landmarks=[Landmarks(torch.randn(3, 3), (f"a{i}", f"b{i}", f"c{i}"))
                                                      for i in range(7)])


def test_correspondence_to_another_device_and_back(face):
    c = correspond(face.mesh(0), face.landmarks(0), face.mesh(1), face.landmarks(1), refine="tps")
    before = tensors_of(c)
    assert {"points", "tps.weights", "deformation.affine", "transform.rotation"} <= set(before)
    assert_moves_every_tensor(c)
    moved = c.to("cpu").to(torch.device("cpu"))                        # nothing swapped or changed on the way
    for k, t in tensors_of(moved).items():
        assert torch.equal(t.nan_to_num(), before[k].nan_to_num()), k
    x = face.mesh(1).vertices[None]
    assert torch.equal(moved.tps(x), c.tps(x)) and torch.equal(moved.deformation(x), c.deformation(x))


def test_correspond_batch_equals_single(face):
    ref, lm = face.mesh(0), face.landmarks(0)
    scans = [face.mesh(1), face.mesh(0)]
    lms = [face.landmarks(1).points, face.landmarks(0).points]
    batch = correspond_batch(ref, lm, scans, lms, refine="tps")
    single = correspond(ref, lm, scans[0], lms[0], refine="tps")
    assert torch.allclose(batch[0].points[batch[0].valid], single.points[single.valid])


@pytest.mark.parametrize("options", [{}, dict(localize="inverse_tps", threshold=3.0),
                                     dict(max_normal_angle=45, reject_boundary=False)])
def test_correspond_batch_batched_equals_one_by_one(options):
    from torchmorph.data import simulate_scan

    pop = procedural_faces(4, seed=11, resolution=40)
    ref, rlm = pop.mesh(0), pop.landmarks(0)
    scans = [simulate_scan(pop.mesh(i), n_angles=60 + 30 * i, n_heights=80, seed=i).mesh for i in (1, 2, 3)]  # ragged
    lms = [pop.landmarks(i) for i in (1, 2, 3)]
    batch = correspond_batch(ref, rlm, scans, lms, batched=True, **options)
    for b, (scan, lm) in enumerate(zip(scans, lms)):
        one = correspond(ref, rlm, scan, lm, **options)
        got = batch[b]
        assert torch.equal(got.valid, one.valid) and torch.equal(got.face_index, one.face_index)
        assert torch.allclose(got.points[got.valid], one.points[one.valid], atol=1e-3)
        assert torch.allclose(got.distances, one.distances, atol=1e-3)          # float32 warps, batched or not
        assert torch.allclose(got.tps(lm.points[None]), one.tps(lm.points[None]), atol=1e-4)
        assert got.diagnostics["batch_size"] == 3 and got.diagnostics.keys() >= one.diagnostics.keys() - {"timings"}
    with pytest.raises(LandmarkError, match="scan 1: "):
        correspond_batch(ref, rlm, scans, [lms[0], lms[1].points[:4], lms[2]], batched=True)
    with pytest.raises(ValueError, match="paper's method only"):
        correspond_batch(ref, rlm, scans, lms, batched=True, refine="tps")


def test_held_out_landmark_scoring(face):
    ref, lm = face.mesh(0), face.landmarks(0)
    scan, scan_lm = _similar(ref, lm, seed=2)
    L = lm.points.shape[0]
    control = list(range(0, L, 2))
    r = held_out_landmark_error(ref, lm.points, scan, scan_lm, control)     # the same face, moved: exact
    assert r["held_out"] == L - len(control) and r["found"] == r["held_out"]
    assert r["mean"] < 1e-6 and r["max"] < 1e-6
    # a registration that lands every vertex 2 units off, scored against the true landmarks
    off = torch.tensor([0.0, 2.0, 0.0], dtype=torch.float64)
    s = score_held_out(ref, lm.points, lm.points, control, ref.vertices + off)
    assert s["errors"] == pytest.approx([2.0] * s["held_out"], abs=1e-9)
    # a held-out landmark whose triangle has an unfound vertex is not scored
    sp = SurfaceIndex(ref.vertices, ref.faces).query(lm.points[1:2])
    valid = torch.ones(ref.num_vertices, dtype=torch.bool)
    valid[ref.faces[sp.face_index[0], 0]] = False
    assert score_held_out(ref, lm.points, lm.points, control, ref.vertices, valid)["found"] == s["held_out"] - 1
    # control rows are scored apart, and all rows together: only the held-out landmarks moved
    moved = lm.points.clone()
    held = [i for i in range(L) if i not in control]
    moved[held] += off
    c = score_held_out(ref, lm.points, moved, control, ref.vertices)
    assert c["control_mean"] < 1e-9 and c["mean"] == pytest.approx(2.0, abs=1e-9)
    assert c["all_mean"] == pytest.approx(2.0 * len(held) / L, abs=1e-9)


def test_region_means_split_the_scored_errors_by_reference_vertex():
    # two scans: errors of reference vertices 0, 1, 3 and 1, 2 (vertex 4 never scored)
    rows = [{"err": np.array([1.0, 2.0, 4.0]), "ids": np.array([0, 1, 3])},
            {"err": np.array([6.0, 8.0]), "ids": np.array([1, 2])}]
    upper = np.array([True, True, False, False, True])
    r = region_means(rows, {"upper": upper, "lower": ~upper})
    assert r["upper"]["mean"] == pytest.approx((1 + 2 + 6) / 3) and r["upper"]["share"] == pytest.approx(3 / 5)
    assert r["lower"]["mean"] == pytest.approx((4 + 8) / 2) and r["lower"]["share"] == pytest.approx(2 / 5)
    assert np.isnan(region_means(rows, {"none": np.zeros(5, dtype=bool)})["none"]["mean"])


def test_named_landmarks_are_matched_by_name(face):
    """Named landmarks in another order (and with one more) give what the same order gives;
    a scan lacking one of the reference's names is an error naming it."""
    from torchmorph import Landmarks

    ref, lm, scan, slm = face.mesh(0), face.landmarks(0), face.mesh(1), face.landmarks(1)
    shuffled = slm.select(list(reversed(slm.names)))
    extra = Landmarks(torch.cat([shuffled.points, shuffled.points[:1] + 1.0]), shuffled.names + ("extra",))
    a = correspond(ref, lm, scan, slm)
    b = correspond(ref, lm, scan, extra)
    assert torch.equal(a.valid, b.valid) and torch.allclose(a.points[a.valid], b.points[b.valid], atol=1e-9)
    with pytest.raises(LandmarkError, match=repr(slm.names[0])):
        correspond(ref, lm, scan, slm.select(list(slm.names[1:])))


def test_a_prepared_reference_serves_scans_with_some_of_its_landmarks(face):
    """A reference prepared once (with all its landmarks) and reused for a scan corresponded with
    some of them refines as a reference prepared with those alone (it used the prepared set: a
    shape error)."""
    from torchmorph.correspond import RefineConfig, prepare_reference

    ref, lm, scan, slm = face.mesh(0), face.landmarks(0), face.mesh(1), face.landmarks(1)
    some = list(slm.names[1:-2])
    prepared = prepare_reference(ref.vertices, ref.faces, lm.points, RefineConfig())
    a = correspond(ref, lm.select(some), scan, slm.select(some), refine="tps", prepared=prepared)
    b = correspond(ref, lm.select(some), scan, slm.select(some), refine="tps")
    assert torch.equal(a.valid, b.valid) and torch.equal(a.points.nan_to_num(), b.points.nan_to_num())
    assert a.coverage > 0.9


def test_a_reference_wound_incoherently_is_warned_about(face):
    import warnings

    from torchmorph.correspond import prepare_reference
    from torchmorph.errors import DegenerateWarning

    ref, lm = face.mesh(0), face.landmarks(0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")                        # a coherent reference: no warning
        prepare_reference(ref.vertices, ref.faces, lm.points, RefineConfig())
    f = ref.faces.clone()
    f[: len(f) // 3] = f[: len(f) // 3][:, [0, 2, 1]]
    with pytest.warns(DegenerateWarning, match="not wound coherently"):
        prepare_reference(ref.vertices, f, lm.points, RefineConfig())


def test_a_triangle_soup_is_warned_about(face):
    """A scan whose triangles share no vertex (as an STL written per face and read without
    merging) has every edge on its border: correspond says so instead of silently losing matches."""
    import warnings

    from torchmorph.errors import DegenerateWarning

    ref, lm, scan, slm = face.mesh(0), face.landmarks(0), face.mesh(1), face.landmarks(1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")                        # connected meshes: no warning
        correspond(ref, lm, scan, slm)
    soup = Mesh(scan.vertices[scan.faces].reshape(-1, 3), torch.arange(3 * scan.num_faces).reshape(-1, 3))
    with pytest.warns(DegenerateWarning, match="triangle soup"):
        correspond(ref, lm, soup, slm)


def test_a_vertex_match_names_the_first_face_of_its_vertex(gen):
    """The paper's vertex target names one face per matched vertex: its first (deterministic;
    an indexed write of repeated indices keeps any of them), with that vertex's corner, and -1
    for a vertex in no face."""
    from torchmorph.correspond.dense import _vertex_incident_face

    faces = torch.randint(0, 3000, (200_000, 3), generator=gen)
    faces[:, 1] = (faces[:, 0] + 1 + faces[:, 1] % 2000) % 3000           # three distinct corners
    faces[:, 2] = (faces[:, 1] + 1 + faces[:, 2] % 500) % 3000
    faces = faces[(faces[:, 2] != faces[:, 0])]
    faces[faces == 7] = 8                                                   # vertex 7: in no face
    face, corner = _vertex_incident_face(faces, 3000)
    first = {}
    for i, row in enumerate(faces.tolist()):
        for c, v in enumerate(row):
            first.setdefault(v, (i, c))
    assert face[7] == -1
    assert all((int(face[v]), int(corner[v])) == fc for v, fc in first.items())


@pytest.mark.parametrize("site_search", ["kdtree", "grid"])
def test_site_search_under_max_distance(gen, site_search):
    """The site search looks only for sites within max_distance (+ their radius): exact within
    it, beyond it a surface point that lies beyond it too, also where no site is near at all."""
    v, f = _wavy_sheet(gen)
    q = torch.cat([torch.rand(600, 3, generator=gen, dtype=torch.float64) * torch.tensor([1.0, 1.0, 0.2]) - 0.1,
                   torch.randn(200, 3, generator=gen, dtype=torch.float64) * 2])      # near, and far
    aabb = SurfaceIndex(v, f, backend="aabb").query(q)
    for md in (0.01, 0.05, 0.5):
        got = SurfaceIndex(v, f, backend="sites", site_search=site_search).query(q, max_distance=md)
        near = aabb.distances <= md
        assert near.sum() > 50 and (~near).sum() > 50
        assert torch.allclose(got.distances[near], aabb.distances[near], atol=1e-12, rtol=0)
        assert bool((got.distances[~near] > md).all())
        assert torch.allclose(got.points, barycentric_point(v, f, got), atol=1e-12)


def test_point_grid_ball_query_equals_brute_force(gen):
    from torchmorph.ops.grid import PointGrid

    p = _sheet(gen, 3000)[0]
    q = p[:400] + torch.randn(400, 3, generator=gen, dtype=torch.float64) * torch.tensor([0.2, 2.0, 8.0]).repeat(134)[:400, None]
    radius = torch.rand(400, generator=gen, dtype=torch.float64) * torch.tensor([0.5, 3.0, 40.0, 0.0, 500.0]).repeat(80)
    qid, pid = PointGrid(p).within(q, radius)
    want = torch.nonzero(torch.cdist(q, p) <= radius[:, None])               # (query, point), row-major
    assert torch.equal(torch.stack([qid, pid], 1)[torch.argsort(qid * 3000 + pid)], want)
    assert bool((qid[1:] >= qid[:-1]).all())                                  # grouped by query


@pytest.mark.parametrize("site_search", ["kdtree", "grid"])
def test_site_search_exact_fallback(gen, site_search, monkeypatch):
    """Queries the nearest sites cannot certify go to the ball search (the grid's on CUDA)."""
    import torchmorph.ops.closest_point as cp

    monkeypatch.setattr(cp, "CANDIDATE_STAGES", (2,))
    v, f = _wavy_sheet(gen)
    q = torch.cat([torch.rand(400, 3, generator=gen, dtype=torch.float64) * torch.tensor([1.0, 1.0, 0.3]) - 0.1,
                   torch.randn(50, 3, generator=gen, dtype=torch.float64)])
    index = SurfaceIndex(v, f, candidates=2, backend="sites", site_search=site_search)
    calls = []
    monkeypatch.setattr(index, "_resolve_exact", lambda qn, r, f=index._resolve_exact: calls.append(len(qn)) or f(qn, r))
    got, want = index.query(q), SurfaceIndex(v, f, backend="aabb").query(q)
    assert calls and calls[0] > 100
    assert torch.allclose(got.distances, want.distances, atol=1e-12, rtol=0)


def test_correspond_through_the_cuda_searches_equals_the_cpu_searches(monkeypatch):
    """The searches that CUDA takes (the grid for nearest points, the site search over a grid
    for closest surface points), forced here on the CPU, give the k-d tree / libigl results."""
    import torchmorph.ops.knn as knn
    from torchmorph.data import simulate_scan

    pop = procedural_faces(2, seed=5, resolution=40)
    ref, rlm = pop.mesh(0), pop.landmarks(0)
    scan, lm = simulate_scan(pop.mesh(1), n_angles=120, n_heights=120, seed=3).mesh, pop.landmarks(1)
    variants = {"paper": {}, "surface": dict(target="surface", max_normal_angle=60), "refined": dict(refine="tps")}
    want = {name: correspond(ref, rlm, scan, lm, **kw) for name, kw in variants.items()}
    point_index, surface_index = PointIndex.__init__, SurfaceIndex.__init__
    monkeypatch.setattr(knn, "_use_grid", lambda backend, q, dim, n: dim >= 3)
    monkeypatch.setattr(PointIndex, "__init__", lambda self, points, backend="auto": point_index(
        self, points, "grid" if points.shape[-1] >= 3 else backend))
    from torchmorph.ops.closest_point import DEFAULT_CANDIDATES

    monkeypatch.setattr(SurfaceIndex, "__init__", lambda self, v, f, candidates=DEFAULT_CANDIDATES, backend="auto",
                        boundary=None, site_search="auto": surface_index(self, v, f, candidates, "sites", boundary,
                                                                         "grid"))
    for name, kw in variants.items():
        got = correspond(ref, rlm, scan, lm, **kw)
        assert torch.equal(got.valid, want[name].valid), name
        v = got.valid
        if got.face_index is None:
            assert torch.allclose(got.points[v], want[name].points[v], atol=1e-4), name
            continue
        # the distance is unique; the point too, but for a query about as close (to float32
        # rounding) to two triangles across an edge: either is right, a few um apart (1 of 1,075)
        assert torch.allclose(got.distances[v], want[name].distances[v], atol=1e-5), name
        off = (got.points[v] - want[name].points[v]).abs().amax(-1) > 1e-4
        assert int(off.sum()) <= 0.005 * int(v.sum()), name
        assert bool((got.face_index[v][off] != want[name].face_index[v][off]).all()), name
        assert float((got.points[v] - want[name].points[v]).abs().max()) < 0.01, name


def test_swapped_or_misplaced_landmarks_are_reported(face):
    """A swapped left / right pair, or one landmark clicked 80 mm off, is named in a
    LandmarkWarning and in the diagnostics; so is the nose tip 25 mm beside its place, which the
    similarity alignment alone leaves within what faces do (0.52 of the landmarks' size) and the
    other rows' spline puts far off; correctly placed landmarks are not (nor one 10 mm off)."""
    import warnings

    from torchmorph.align import aligned_residuals, landmark_size
    from torchmorph.correspond import suspect_landmarks
    from torchmorph.errors import LandmarkWarning
    from torchmorph.structures import Landmarks

    ref, rl = face.mesh(0), face.landmarks(0)
    scan, sl = face.mesh(1), face.landmarks(1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", LandmarkWarning)
        c = correspond(ref, rl, scan, sl)
    assert c.diagnostics["suspect_landmarks"] == [] and len(c.diagnostics["landmark_residuals"]) == len(rl.names)
    i, j = rl.names.index("right_eye_outer"), rl.names.index("left_eye_outer")
    swapped = sl.points.clone()
    swapped[[i, j]] = swapped[[j, i]]
    off = sl.points.clone()
    k = rl.names.index("nose_tip")
    off[k] += torch.tensor([80.0, 0.0, 0.0], dtype=off.dtype)
    for pts, rows, pairs in ((swapped, [i, j], [[i, j]]), (off, [k], [])):
        with pytest.warns(LandmarkWarning, match=f"row {rows[0]} \\({rl.names[rows[0]]}\\) 1"):
            c = correspond(ref, rl, scan, Landmarks(pts, sl.names))
        assert c.diagnostics["suspect_landmarks"] == rows and c.diagnostics["swapped_landmarks"] == pairs
    with pytest.warns(LandmarkWarning, match=f"rows {i} \\({rl.names[i]}\\) and {j} \\({rl.names[j]}\\) fit once"):
        correspond(ref, rl, scan, swapped)
    near = sl.points.clone()
    near[k] += torch.tensor([10.0, 0.0, 0.0], dtype=near.dtype)
    with warnings.catch_warnings():
        warnings.simplefilter("error", LandmarkWarning)
        assert correspond(ref, rl, scan, near).diagnostics["suspect_landmarks"] == []
    beside = sl.points.clone()
    beside[k] += torch.tensor([25.0, 0.0, 0.0], dtype=beside.dtype)
    assert suspect_landmarks(aligned_residuals(beside, rl.points), landmark_size(rl.points)).numel() == 0
    with pytest.warns(LandmarkWarning, match=f"row {k} \\(nose_tip\\) 0.52 \\| 0.56 "):
        c = correspond(ref, rl, scan, Landmarks(beside, sl.names))
    assert c.diagnostics["suspect_landmarks"] == [k]
    with pytest.warns(LandmarkWarning, match="scan 1: scan landmarks: 2 lie far"):   # the batched path names the scan
        cs = correspond_batch(ref, rl, [scan, scan], [sl.points, swapped], batched=True)
    assert [x.diagnostics["suspect_landmarks"] for x in cs] == [[], [i, j]]
    r = torch.ones(7, dtype=torch.float64)
    r[0] = 100.0
    assert suspect_landmarks(r, 50.0).numel() == 0                 # too few landmarks for a median to say much
    r8 = torch.cat([r, torch.ones(1, dtype=torch.float64)])
    assert suspect_landmarks(r8, 50.0).tolist() == [0]
    assert suspect_landmarks(r8, 200.0).numel() == 0               # within what faces of that size do
    far = torch.full((8,), 60.0, dtype=torch.float64)
    far[0] = 100.0
    assert suspect_landmarks(far, 50.0).numel() == 0               # all far: another face, not a wrong row


def test_landmarks_of_real_faces_are_not_reported(data):
    """No false alarms: 40 SFM faces with 1 mm picking noise (the 23 control points, and the 11
    of a half face) against the SFM mean, and the template against james (all 68 iBUG landmarks,
    and the 23 control rows), by the similarity residuals alone and by the full check."""
    from torchmorph.align import landmark_size, landmark_suspects, procrustes, swapped_pairs
    from torchmorph.correspond import suspect_landmarks
    from torchmorph.data import load_sfm
    from torchmorph.data.sfm import IBUG_CONTROL_23

    def suspects(lm, ref):
        return suspect_landmarks((procrustes(lm, ref).apply(lm) - ref).norm(dim=-1), landmark_size(ref))

    sfm = load_sfm(data / "sfm" / "sfm_shape_3448.npz")
    ref = sfm.control_landmarks(sfm.model().mean).points.double()
    half = ref[:, 0] < 0
    g = torch.Generator().manual_seed(5)
    for s in range(40):
        lm = sfm.control_landmarks(sfm.sample(1, seed=900 + s)[0]).points.double()
        noisy = lm + torch.randn(lm.shape, generator=g, dtype=torch.float64)
        assert suspects(lm, ref).numel() == 0 and suspects(noisy, ref).numel() == 0
        assert landmark_suspects(noisy, ref).numel() == 0 and landmark_suspects(noisy[half], ref[half]).numel() == 0
    a = torch.from_numpy(np.load(data / "menpo3d" / "template_landmarks_ibug68.npy")).double()
    b = torch.from_numpy(np.load(data / "menpo3d" / "james_landmarks_ibug68.npy")).double()
    assert suspects(b, a).numel() == 0 and landmark_suspects(b, a).numel() == 0
    rows = list(IBUG_CONTROL_23)
    assert landmark_suspects(b[rows], a[rows]).numel() == 0
    swapped = b.clone()
    swapped[[36, 45]] = swapped[[45, 36]]                                # the outer eye corners
    assert suspects(swapped, a).tolist() == [36, 45] and landmark_suspects(swapped, a).tolist() == [36, 45]
    assert swapped_pairs(swapped, a, [36, 45]) == [[36, 45]]
    off = b.clone()
    r = landmark_size(b)
    off[[36, 45]] += torch.tensor([[0.0, r, 0.0], [0.0, -r, 0.0]], dtype=off.dtype)   # both far off, not swapped
    assert suspects(off, a).tolist() == [36, 45] and swapped_pairs(off, a, [36, 45]) == []


def test_prediction_residuals_equal_leave_one_out_splines():
    """The closed form (one inverse) equals refitting the linear-kernel TPS without each row and
    evaluating it there, after the same similarity alignment; invariant to a similarity of the
    landmarks."""
    from torchmorph.align import prediction_residuals

    g = torch.Generator().manual_seed(3)
    ref = torch.randn(15, 3, generator=g, dtype=torch.float64) * 40
    lm = ref + torch.randn(15, 3, generator=g, dtype=torch.float64) * 3
    y = procrustes(lm, ref).apply(lm)
    want = []
    for i in range(15):
        m = torch.arange(15) != i
        s = fit_tps(ref[m], y[m], kernel="linear")
        want.append(float((s(ref[i][None])[0] - y[i]).norm()))
    got = prediction_residuals(lm, ref)
    assert torch.allclose(got, torch.tensor(want, dtype=torch.float64), rtol=1e-6, atol=1e-9)   # two conditionings
    T = SimilarityTransform(torch.tensor([2.5], dtype=torch.float64), random_rotation(1, g),
                            torch.tensor([[10.0, -4.0, 7.0]], dtype=torch.float64))
    assert torch.allclose(prediction_residuals(T.apply(lm[None])[0], ref), got, rtol=1e-6, atol=1e-9)


def test_landmark_checks_reject_bad_input():
    """Counts that differ, NaN rows or a wrong shape raise typed errors naming the set."""
    from torchmorph.align import aligned_residuals, landmark_suspects, mispredicted_landmarks, prediction_residuals

    g = torch.Generator().manual_seed(0)
    ref = torch.randn(12, 3, generator=g, dtype=torch.float64)
    lm = ref + 0.01 * torch.randn(12, 3, generator=g, dtype=torch.float64)
    rows_out = {aligned_residuals: 12, prediction_residuals: 12, mispredicted_landmarks: 0, landmark_suspects: 0}
    for f in (aligned_residuals, prediction_residuals, mispredicted_landmarks, landmark_suspects):
        with pytest.raises(ShapeError, match="landmarks"):
            f(lm[:11], ref)
        with pytest.raises(ShapeError, match="reference landmarks has the wrong shape"):
            f(lm, ref[:, :2])
        bad = lm.clone()
        bad[4, 1] = float("nan")
        with pytest.raises(NonFiniteError, match="landmarks"):
            f(bad, ref)
        assert f(lm, ref).shape[0] in (0, 12) and f(lm, ref).shape[0] == rows_out[f]   # a near copy: none suspect


def _mirror_names(names):
    return tuple(n.replace("left", "@").replace("right", "left").replace("@", "right") for n in names)


def test_mirrored_scans_are_refused_and_a_relabelled_mirror_is_not(gen):
    """A scan mirrored with its landmarks (an axis flipped on export), or with its left and right
    labels exchanged, fits a mirror image of the reference's landmarks better than any rotation:
    correspond, correspond_batch and fit_scan refuse it naming both causes. The same mirror with
    its labels exchanged back (a symmetric augmentation done right) is a face like any other:
    corresponded, its ratio 1. A rotated, scaled copy has ratio 1; a plane of landmarks too
    (a reflection through it changes nothing)."""
    from torchmorph.align import mirror_ratio
    from torchmorph.fit import fit_scan
    from torchmorph.model import fit_pca

    pop = procedural_faces(8, seed=3)
    ref, rlm = pop.mesh(0), pop.landmarks(0)
    scan, slm = pop.mesh(1), pop.landmarks(1)
    flip = torch.tensor([-1.0, 1.0, 1.0])
    mirrored = Mesh(scan.vertices * flip, scan.faces.flip(-1))
    mlm = Landmarks(slm.points * flip, slm.names)
    swapped = Landmarks(slm.points, _mirror_names(slm.names)).matched_to(slm.names, "")
    says = r"fit a mirror image of the reference's landmarks far better .* the scan is mirrored .* left and right"
    for m, lm in ((mirrored, mlm), (scan, swapped)):
        assert mirror_ratio(lm.matched_to(rlm.names, "").points, rlm.points) < 0.5
        with pytest.raises(LandmarkError, match=says) as e:
            correspond(ref, rlm, m, lm)
        assert isinstance(e.value, MirroredLandmarksError)                     # its own type, for the commands
        with pytest.raises(LandmarkError, match=says) as e:
            correspond_batch(ref, rlm, [scan, m], [slm, lm])
        assert isinstance(e.value, MirroredLandmarksError)
    relabelled = Landmarks(mlm.points, _mirror_names(mlm.names))
    assert mirror_ratio(relabelled.matched_to(rlm.names, "").points, rlm.points) == 1.0
    assert correspond(ref, rlm, mirrored, relabelled, refine="tps").valid.float().mean() > 0.9
    T = SimilarityTransform(torch.tensor([3.0]), random_rotation(1, gen).float(), torch.tensor([[5.0, 1.0, -2.0]]))
    assert mirror_ratio(T.apply(rlm.points[None])[0], rlm.points) == 1.0
    plane = torch.randn(10, 3, generator=gen, dtype=torch.float64) * torch.tensor([1.0, 1.0, 0.0])
    assert mirror_ratio(plane + 0.01 * torch.randn(10, 3, generator=gen, dtype=torch.float64), plane) == \
        pytest.approx(1.0, abs=0.05)
    model = fit_pca(pop.vertices[2:], faces=pop.topology.faces, landmark_ids=pop.topology.landmark_ids,
                    landmark_names=pop.topology.landmark_names)
    with pytest.raises(LandmarkError, match=r"fit a mirror image of the model's landmarks"):
        fit_scan(model, mirrored, mlm)


def test_misplaced_landmarks_named_by_the_other_rows(data):
    """One SFM control point moved 40 mm across the face, which the similarity alignment alone
    leaves within what faces do, is named, and no other row (the jaw-contour row beside a moved
    brow end is first set aside, then cleared); two rows moved 40 mm are both named."""
    from torchmorph.align import aligned_residuals, landmark_size, landmark_suspects, suspect_landmarks
    from torchmorph.data import load_sfm

    sfm = load_sfm(data / "sfm" / "sfm_shape_3448.npz")
    ref = sfm.control_landmarks(sfm.model().mean).points.double()
    g = torch.Generator().manual_seed(8)
    unseen = 0
    for s in range(23):
        lm = sfm.control_landmarks(sfm.sample(1, seed=700 + s)[0]).points.double()
        lm = lm + torch.randn(lm.shape, generator=g, dtype=torch.float64)
        u = torch.randn(3, generator=g, dtype=torch.float64)
        u[2] = 0
        lm[s] += 40 * u / u.norm()
        unseen += suspect_landmarks(aligned_residuals(lm, ref), landmark_size(ref)).numel() == 0
        assert landmark_suspects(lm, ref).tolist() == [s], s
        j = (s + 9) % 23
        lm[j] -= 40 * u / u.norm()
        assert landmark_suspects(lm, ref).tolist() == sorted([s, j]), (s, j)
    assert unseen >= 15                         # most of them only the other rows' spline finds
