"""Differentiable voxelization of blobs into a feature grid (paper eq. 6-9).

Pure functions of tensors: every learnable piece (background weight and feature, the
augmentation MLP) is passed in, so the voxelizer can be checked with ``gradcheck``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from .geometry import quaternion_to_matrix

EPS = 1e-6


def blob_local_coords(points: torch.Tensor, x: torch.Tensor, r: torch.Tensor,
                      s: torch.Tensor) -> torch.Tensor:
    """Coordinates of points in each blob's rotated, scaled frame: R(r)ᵀ (g − x) / s.

    Shapes: points (G, 3) or (B, G, 3), x (B, K, 3), r (B, K, 4), s (B, K, 1|3) -> (B, G, K, 3)
    """
    if points.dim() == 2:
        points = points.unsqueeze(0)  # (1, G, 3), broadcast over the batch
    R = quaternion_to_matrix(r)  # (B, K, 3, 3), columns = blob axes in normalized space
    offset = points[:, :, None, :] - x[:, None, :, :]  # (B, G, K, 3)
    local = torch.einsum("bkij,bgki->bgkj", R, offset)  # (B, G, K, 3) = Rᵀ·offset
    return local / s[:, None, :, :]  # (B, G, K, 3)


def blob_weights(local: torch.Tensor, o: torch.Tensor, c: float = 1.0) -> torch.Tensor:
    """Kernel weights w_ij = o_j · exp(−c |local_ij|²).

    Shapes: local (B, G, K, 3), o (B, K) -> (B, G, K)
    """
    return o[:, None, :] * torch.exp(-c * (local * local).sum(-1))


def voxelize(grid: torch.Tensor, x: torch.Tensor, r: torch.Tensor, s: torch.Tensor,
             o: torch.Tensor, f: torch.Tensor, background_weight: torch.Tensor,
             background_feature: torch.Tensor,
             augment: Callable[[torch.Tensor], torch.Tensor] | None = None,
             c: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Blob features splatted onto grid points, normalized by the total kernel weight.

    F_G[i] = (Σ_j w_ij f̃_ij + w_0 f_0) / (Σ_j w_ij + w_0 + ε), with the augmented feature
    f̃_ij = f_j + augment(local_ij) (the paper's W_θ(γ(·)); plain f_j when augment is None)
    and the background blob j = 0 of constant weight w_0 and feature f_0.

    Shapes:
        grid (G, 3), x (B, K, 3), r (B, K, 4), s (B, K, 1|3), o (B, K), f (B, K, C),
        background_weight (), background_feature (C,)
        -> features (B, G, C), summed blob weights W_G = Σ_{j≥1} w_ij (B, G)
    """
    local = blob_local_coords(grid, x, r, s)  # (B, G, K, 3)
    w = blob_weights(local, o, c)  # (B, G, K)
    if augment is None:
        splat = torch.einsum("bgk,bkc->bgc", w, f)  # (B, G, C)
    else:
        feats = f[:, None, :, :] + augment(local)  # (B, G, K, C)
        splat = torch.einsum("bgk,bgkc->bgc", w, feats)  # (B, G, C)
    weight_sum = w.sum(-1)  # (B, G)
    numer = splat + background_weight * background_feature  # (B, G, C)
    denom = weight_sum + background_weight + EPS  # (B, G)
    return numer / denom[..., None], weight_sum
