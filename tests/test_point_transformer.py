import numpy as np
import torch

from canor_core.point_transformer import PointTransformer, gather_neighbours, knn

from .conftest import brute_force_knn


def test_knn_equals_brute_force():
    gen = torch.Generator().manual_seed(1)
    points = torch.rand(2, 300, 3, generator=gen)
    idx = knn(points, 10)
    assert idx.shape == (2, 300, 10)
    for b in range(2):
        expected = brute_force_knn(points[b].double().numpy(), 10)
        assert np.array_equal(idx[b].numpy(), expected)
        assert np.array_equal(idx[b, :, 0].numpy(), np.arange(300))  # each point is its own nearest


def test_gather_neighbours_matches_indexing():
    values = torch.randn(2, 50, 7)
    idx = torch.randint(0, 50, (2, 50, 5))
    out = gather_neighbours(values, idx)
    assert out.shape == (2, 50, 5, 7)
    assert torch.equal(out[1, 3, 2], values[1, idx[1, 3, 2]])


def test_point_transformer_shapes_gradients_and_locality():
    torch.manual_seed(0)
    net = PointTransformer(dim=32, n_blocks=2, k=8, pe_dim=3)
    points = torch.rand(2, 128, 3, requires_grad=True)
    feats = net(points, points)
    assert feats.shape == (2, 128, 32)
    feats.sum().backward()
    assert points.grad is not None and torch.isfinite(points.grad).all()
    # Batch entries do not leak into each other.
    other = points.detach().clone()
    other[1] += 0.3
    with torch.no_grad():
        assert torch.allclose(net(other, other)[0], net(points, points)[0], atol=1e-6)
