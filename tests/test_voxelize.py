import torch

from canor_core.geometry import grid_points
from canor_core.voxelize import blob_local_coords, voxelize


def _blobs(B=1, K=3, C=4, S=1, dtype=torch.float64, seed=0):
    gen = torch.Generator().manual_seed(seed)
    x = (torch.rand(B, K, 3, generator=gen, dtype=dtype) - 0.5)
    r = torch.nn.functional.normalize(torch.randn(B, K, 4, generator=gen, dtype=dtype), dim=-1)
    s = 0.2 + 0.2 * torch.rand(B, K, S, generator=gen, dtype=dtype)
    o = 0.2 + 0.6 * torch.rand(B, K, generator=gen, dtype=dtype)
    f = torch.randn(B, K, C, generator=gen, dtype=dtype)
    return x, r, s, o, f


def test_voxelize_passes_gradcheck_float64():
    torch.manual_seed(0)
    grid = grid_points(3, 0.75, dtype=torch.float64)
    aug = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Tanh()).double()
    for S in (1, 3):
        inputs = [t.requires_grad_() for t in _blobs(S=S)]
        bw = torch.tensor(0.05, dtype=torch.float64, requires_grad=True)
        bf = torch.randn(4, dtype=torch.float64, requires_grad=True)

        def fn(x, r, s, o, f, bw, bf):
            feats, weights = voxelize(grid, x, r, s, o, f, bw, bf, augment=aug)
            return feats, weights

        assert torch.autograd.gradcheck(fn, (*inputs, bw, bf), eps=1e-6, atol=1e-5)


def test_blob_on_grid_point_gives_its_feature():
    grid = grid_points(8, 0.75)
    g = grid[100]
    x = torch.stack([g, torch.tensor([5.0, 5.0, 5.0])])[None]  # second blob far away
    r = torch.tensor([[[1.0, 0, 0, 0], [1.0, 0, 0, 0]]])
    s = torch.full((1, 2, 1), 0.1)
    o = torch.tensor([[1.0, 1.0]])
    f = torch.randn(1, 2, 6)
    feats, weights = voxelize(grid, x, r, s, o, f, torch.tensor(0.0), torch.zeros(6))
    assert feats.shape == (1, 512, 6) and weights.shape == (1, 512)
    assert torch.allclose(feats[0, 100], f[0, 0], atol=1e-5)
    assert torch.allclose(weights[0, 100], torch.tensor(1.0), atol=1e-6)


def test_weights_follow_rotation_and_per_axis_radii():
    # A blob elongated along its local x, rotated 90° about z, reaches along world y.
    q = torch.tensor([[[0.7071068, 0, 0, 0.7071068]]])
    s = torch.tensor([[[0.4, 0.05, 0.05]]])
    pts = torch.tensor([[0.0, 0.3, 0.0], [0.3, 0.0, 0.0]])
    local = blob_local_coords(pts, torch.zeros(1, 1, 3), q, s)  # (1, 2, 1, 3)
    assert torch.allclose(local[0, 0, 0], torch.tensor([0.75, 0.0, 0.0]), atol=1e-5)
    assert local[0, 1, 0].norm() > 5  # across the thin axis the point is far away


def test_moving_one_blob_changes_only_cells_its_kernel_reaches():
    grid = grid_points(8, 0.75)
    x, r, s, o, f = (t.float() for t in _blobs(K=3, C=8))
    x = torch.tensor([[[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5]]])
    s = torch.full((1, 3, 1), 0.08)
    bw, bf = torch.tensor(0.05), torch.randn(8)
    aug = torch.nn.Linear(3, 8)
    before, _ = voxelize(grid, x, r, s, o, f, bw, bf, augment=aug)
    moved = x.clone()
    moved[0, 0] += torch.tensor([0.15, 0.0, 0.0])
    after, _ = voxelize(grid, moved, r, s, o, f, bw, bf, augment=aug)
    change = (after - before).norm(dim=-1)[0]  # (G,)
    reach = torch.minimum((grid - x[0, 0]).norm(dim=-1), (grid - moved[0, 0]).norm(dim=-1))
    far = reach > 6 * 0.08  # exp(-36): out of the kernel's reach
    assert change[~far].max() > 1e-2
    assert change[far].max() < 1e-6
    assert far.sum() > 400
