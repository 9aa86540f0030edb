import math

import pytest
import torch

from canor_core.geometry import (
    grid_points,
    nearest_distance,
    nearest_indices,
    positional_encoding,
    quaternion_multiply,
    quaternion_to_matrix,
)


def test_grid_points_are_cell_centers_in_ij_order():
    g = grid_points(8, 0.75)
    assert g.shape == (512, 3)
    step = 1.5 / 8
    assert torch.allclose(g[0], torch.tensor([-0.75 + step / 2] * 3))
    assert torch.allclose(g[-1], torch.tensor([0.75 - step / 2] * 3))
    # 'ij' order: the last axis (z) varies fastest, the first (x) slowest.
    assert torch.allclose(g[1] - g[0], torch.tensor([0.0, 0.0, step]))
    assert torch.allclose(g[64] - g[0], torch.tensor([step, 0.0, 0.0]))


def test_positional_encoding_shape_and_values():
    p = torch.tensor([[0.25, -0.5, 0.0]])
    pe = positional_encoding(p, 3)
    assert pe.shape == (1, 3 + 18)
    assert torch.allclose(pe[0, :3], p[0])
    # sin(2^k·π·p) for k = 0: sin(π/4), sin(−π/2), sin(0)
    assert torch.allclose(pe[0, 3:6], torch.tensor([math.sin(math.pi / 4), -1.0, 0.0]), atol=1e-6)


def test_quaternion_matrix_is_a_rotation_and_composes():
    q = torch.nn.functional.normalize(torch.randn(10, 4), dim=-1)
    R = quaternion_to_matrix(q)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3).expand(10, 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(R), torch.ones(10), atol=1e-5)
    assert torch.allclose(quaternion_to_matrix(torch.tensor([1.0, 0, 0, 0])), torch.eye(3))
    # 90° about z maps x to y.
    qz = torch.tensor([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    assert torch.allclose(quaternion_to_matrix(qz) @ torch.tensor([1.0, 0, 0]), torch.tensor([0.0, 1, 0]), atol=1e-6)
    a, b = q[:5], q[5:]
    assert torch.allclose(quaternion_to_matrix(quaternion_multiply(a, b)), R[:5] @ R[5:], atol=1e-5)


def test_nearest_points_are_those_of_all_the_distances():
    """The k-d tree the CPU takes finds the neighbours and distances that the full distance
    matrix gives (per batch entry, nearest first)."""
    g = torch.Generator().manual_seed(0)
    points, queries = torch.rand(2, 300, 3, generator=g), torch.rand(2, 1000, 3, generator=g) * 1.4 - 0.2
    all_distances = torch.cdist(queries.double(), points.double())
    assert torch.equal(nearest_indices(queries, points, 8), all_distances.topk(8, dim=-1, largest=False).indices)
    assert nearest_indices(queries, points, 1).shape == (2, 1000, 1)
    # the distance is differentiable, as the minimum of every distance is
    q, p = queries[0].clone().requires_grad_(), points[0].clone().requires_grad_()
    near = nearest_distance(q, p)
    reference = torch.cdist(q.double(), p.double()).min(-1).values
    assert near.dtype == torch.float32 and torch.allclose(near.double(), reference, atol=1e-7)
    grads = torch.autograd.grad(near.sum(), (q, p))
    assert all(torch.allclose(a, b, atol=1e-6)
               for a, b in zip(grads, torch.autograd.grad(reference.sum(), (q, p)), strict=True))
    # other devices' path (and non-finite coordinates): the same neighbours
    with_nan = queries.clone()
    with_nan[0, 0] = float("nan")
    assert torch.equal(nearest_indices(with_nan, points, 8)[:, 1:], nearest_indices(queries, points, 8)[:, 1:])
    assert nearest_indices(queries[:, :0], points, 8).shape == (2, 0, 8)
    with pytest.raises(ValueError, match="nearest"):
        nearest_indices(queries, points, 301)
    with pytest.raises(ValueError, match="batch"):
        nearest_indices(queries, points[:1], 8)
