"""PointTransformer point features (Zhao et al., ICCV 2021), pure PyTorch.

Vector self-attention over each point's k nearest neighbours. Neighbours are chosen from
distances first (topk) and gathered by flat index, so no N×N×C tensor is ever built and
no gather reads from an ``expand``ed tensor (whose backward would materialize it).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def knn(points: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k nearest neighbours of every point (itself included, first).

    Shapes: points (B, N, 3) -> (B, N, k) int64
    """
    B, N, _ = points.shape
    if k > N:
        raise ValueError(f"k={k} neighbours requested from only {N} points")
    sq = (points * points).sum(-1)  # (B, N)
    d2 = sq[:, :, None] + sq[:, None, :] - 2.0 * points @ points.transpose(1, 2)  # (B, N, N)
    # The point itself must come first whatever the rounding of the expansion above.
    d2.diagonal(dim1=1, dim2=2).fill_(-1.0)
    return d2.topk(k, dim=-1, largest=False, sorted=True).indices  # (B, N, k)


def gather_neighbours(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """values[b, idx[b, n, j]] by one flat index_select.

    Shapes: values (B, N, C), idx (B, N, k) -> (B, N, k, C)
    """
    B, N, C = values.shape
    k = idx.shape[-1]
    offset = (torch.arange(B, device=idx.device) * N).view(B, 1, 1)  # (B, 1, 1)
    flat = (idx + offset).reshape(-1)  # (B·N·k,)
    return values.reshape(B * N, C).index_select(0, flat).view(B, N, k, C)


class PointTransformerLayer(nn.Module):
    """y_i = Σ_j softmax_j(γ(φ(x_i) − ψ(x_j) + δ_ij)) ⊙ (α(x_j) + δ_ij), δ_ij = θ(p_i − p_j).

    As in the reference implementation, the attention MLP γ emits C / share weights, each
    shared by ``share`` channels (grouped vector attention), and θ has a narrow hidden
    layer: the per-neighbour MLPs dominate the cost, and this cuts them by about share².
    """

    def __init__(self, dim: int, share: int = 8, pos_hidden: int = 16):
        super().__init__()
        if dim % share:
            raise ValueError(f"dim {dim} must be divisible by share {share}")
        self.share = share
        self.to_qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.pos = nn.Sequential(nn.Linear(3, pos_hidden), nn.ReLU(inplace=True), nn.Linear(pos_hidden, dim))
        self.attn = nn.Sequential(nn.Linear(dim, dim // share), nn.ReLU(inplace=True),
                                  nn.Linear(dim // share, dim // share))

    def forward(self, feats: torch.Tensor, points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """Shapes: feats (B, N, C), points (B, N, 3), idx (B, N, k) -> (B, N, C)"""
        q, k, v = self.to_qkv(feats).chunk(3, dim=-1)  # (B, N, C) each
        B, N, C = q.shape
        rel = points[:, :, None, :] - gather_neighbours(points, idx)  # (B, N, k, 3)
        hidden = self.pos[1](self.pos[0](rel))  # (B, N, k, H), θ's narrow hidden layer
        delta = self.pos[2](hidden)  # (B, N, k, C)
        # γ's first layer is linear, so W1(q_i − k_j + δ_ij) = W1 q_i − W1 k_j + (W1 θ2) h_ij:
        # the same logits, computed in C / share channels instead of C.
        first, last = self.attn[0], self.attn[2]
        pos_w = first.weight @ self.pos[2].weight  # (C/share, H)
        pos_b = first.weight @ self.pos[2].bias + first.bias  # (C/share,)
        qa = F.linear(q, first.weight)  # (B, N, C/share)
        ka = gather_neighbours(F.linear(k, first.weight), idx)  # (B, N, k, C/share)
        pre = qa[:, :, None, :] - ka + F.linear(hidden, pos_w, pos_b)  # (B, N, k, C/share)
        weights = last(torch.relu(pre)).softmax(dim=2)  # per channel group, over the k neighbours
        values = (gather_neighbours(v, idx) + delta).view(B, N, -1, self.share, C // self.share)
        return (weights[:, :, :, None, :] * values).sum(dim=2).reshape(B, N, C)  # (B, N, C)


class PointTransformerBlock(nn.Module):
    """Pre-norm residual block: linear -> vector attention -> linear, then an MLP."""

    def __init__(self, dim: int, mlp_ratio: int = 2):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = PointTransformerLayer(dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_ratio * dim), nn.GELU(), nn.Linear(mlp_ratio * dim, dim))

    def forward(self, feats: torch.Tensor, points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        feats = feats + self.proj(self.attn(self.norm1(feats), points, idx))
        return feats + self.mlp(self.norm2(feats))


class PointTransformer(nn.Module):
    """Per-point features F from a point cloud, at full resolution (no down-sampling)."""

    def __init__(self, dim: int, n_blocks: int, k: int, pe_dim: int, mlp_ratio: int = 2):
        super().__init__()
        self.k = k
        self.embed = nn.Sequential(nn.Linear(pe_dim, dim), nn.GELU(), nn.Linear(dim, dim))
        self.blocks = nn.ModuleList(PointTransformerBlock(dim, mlp_ratio) for _ in range(n_blocks))
        self.norm = nn.LayerNorm(dim)

    def forward(self, points: torch.Tensor, points_pe: torch.Tensor) -> torch.Tensor:
        """Shapes: points (B, N, 3), points_pe (B, N, E) -> F (B, N, C)"""
        idx = knn(points, self.k)  # (B, N, k), shared by every block: the points do not move
        feats = self.embed(points_pe)  # (B, N, C)
        for block in self.blocks:
            feats = block(feats, points, idx)
        return self.norm(feats)
