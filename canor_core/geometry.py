"""Small, parameter-free geometry helpers shared by the encoder, voxelizer and meshing."""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial import cKDTree


def positional_encoding(p: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """γ(p): the point itself, then sin and cos of 2^k·π·p for k = 0..n_freqs-1.

    Shapes: p (..., 3) -> (..., 3 + 6·n_freqs)
    """
    freqs = (2.0 ** torch.arange(n_freqs, device=p.device, dtype=p.dtype)) * math.pi  # (L,)
    angles = p[..., None, :] * freqs[:, None]  # (..., L, 3)
    angles = angles.flatten(-2)  # (..., 3L)
    return torch.cat([p, torch.sin(angles), torch.cos(angles)], dim=-1)


def grid_points(res: int, half_extent: float, device=None, dtype=torch.float32) -> torch.Tensor:
    """Centers of the res³ cells tiling the cube [-h, h]³, in 'ij' (x-major) order.

    The one grid helper used by the voxelizer, the regularizer's ground truth and meshing
    alike, so that cell i always means the same place.

    Shapes: -> (res³, 3)
    """
    step = 2.0 * half_extent / res
    axis = -half_extent + step * (torch.arange(res, device=device, dtype=dtype) + 0.5)  # (res,)
    gx, gy, gz = torch.meshgrid(axis, axis, axis, indexing="ij")
    return torch.stack([gx, gy, gz], dim=-1).reshape(-1, 3)  # (res³, 3)


def grid_cell_samples(res: int, half_extent: float, sub: int, dtype=torch.float32) -> torch.Tensor:
    """sub³ evenly spaced points inside each cell of ``grid_points`` (same cell order), for
    the occupancy fraction of a cell (the voxel regularizer's target).

    Shapes: -> (res³, sub³, 3)
    """
    cell = 2.0 * half_extent / res
    offsets = (torch.arange(sub, dtype=dtype) + 0.5) / sub * cell - cell / 2  # (sub,)
    o = torch.stack(torch.meshgrid(offsets, offsets, offsets, indexing="ij"), -1).reshape(-1, 3)  # (sub³, 3)
    return grid_points(res, half_extent, dtype=dtype)[:, None, :] + o[None]


NEAREST_BUDGET = 2 ** 22  # floats in one chunk of query-to-point distances (off the CPU)


def nearest_indices(queries: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k nearest points of each query, nearest first (not differentiable). On
    the CPU a k-d tree per batch entry (exact, and several times faster than every distance);
    on other devices, or with non-finite coordinates, the distances, in chunks, and ``topk``.
    Both have the same batch size. Shapes: (B, Q, 3), (B, N, 3) -> (B, Q, k) int64"""
    B, Q, N = queries.shape[0], queries.shape[1], points.shape[1]
    if not 0 < k <= N:
        raise ValueError(f"{k} nearest of {N} points")
    if points.shape[0] != B:
        raise ValueError(f"queries and points have different batch sizes ({B}, {points.shape[0]})")
    if not B or not Q:
        return torch.zeros(B, Q, k, dtype=torch.int64, device=queries.device)
    if queries.device.type != "cpu" or not (torch.isfinite(queries).all() and torch.isfinite(points).all()):
        with torch.no_grad():
            return torch.cat([torch.cdist(part, points).topk(k, dim=-1, largest=False).indices
                              for part in queries.split(max(1, NEAREST_BUDGET // (B * N)), dim=1)], dim=1)
    workers = torch.get_num_threads()
    out = [cKDTree(_numpy(p)).query(_numpy(q), k, workers=workers)[1] for q, p in zip(queries, points, strict=True)]
    return torch.from_numpy(np.stack(out).reshape(B, Q, k))


def nearest_distance(queries: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Distance from each query to its nearest point (found by ``nearest_indices``), with the
    gradient of the minimum of all distances. Shapes: (Q, 3), (N, 3) -> (Q,)"""
    index = nearest_indices(queries[None], points[None], 1)[0, :, 0]
    return (queries - points.index_select(0, index)).norm(dim=-1)


def _numpy(points: torch.Tensor) -> np.ndarray:
    return points.detach().to(torch.float64).numpy()


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices of unit quaternions (w, x, y, z); q need not be normalized.

    Shapes: q (..., 4) -> (..., 3, 3)
    """
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def quaternion_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a ⊗ b (apply b, then a). Shapes: (..., 4), (..., 4) -> (..., 4)"""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], dim=-1)


def point_winding_number(queries: torch.Tensor, points: torch.Tensor, area_normals: torch.Tensor,
                         chunk: int = 1024) -> torch.Tensor:
    """Winding number of an oriented surface given as samples, at query points: the solid
    angle its area elements subtend, Σ_i (a_i n_i)·(p_i − q) / (4π |p_i − q|³) (the dipole
    sum of Barill et al. 2018, summed directly). About 1 inside a closed surface, 0 outside
    (−1 inside when its normals point in); holes and loose pieces only blur it locally.

    Shapes: queries (Q, 3), points (S, 3), area_normals (S, 3) (normal × area) -> (Q,)
    """
    out = []
    for part in queries.split(chunk):
        d = points[None] - part[:, None]  # (q, S, 3)
        r3 = d.norm(dim=-1).clamp_min(1e-9) ** 3
        out.append(((d * area_normals[None]).sum(-1) / r3).sum(-1) / (4 * math.pi))
    return torch.cat(out) if out else queries.new_zeros(0)
