"""Encoder E: point cloud -> point features F and blobs (paper section 3.2)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .attention import MLP
from .blobs import Blobs
from .config import CanorConfig
from .geometry import positional_encoding
from .point_transformer import PointTransformer

IDENTITY_QUATERNION = (1.0, 0.0, 0.0, 0.0)


class Encoder(nn.Module):
    """PointTransformer features, codebook cross-attention W, then five shallow heads.

    W (K × N, softmax over points) aggregates γ(P) into the pose features F_P and
    φ(F ⊕ γ(P)) into the identity features F_I. The center of each blob is grounded on its
    part: it is the W-weighted mean of the points plus a bounded learned offset, so a
    blob always sits where its token attends.
    """

    def __init__(self, cfg: CanorConfig):
        super().__init__()
        self.cfg = cfg
        d, e = cfg.dim, cfg.pe_dim
        self.features = PointTransformer(d, cfg.encoder_blocks, cfg.knn, e, cfg.mlp_ratio)
        self.codebook = nn.Parameter(torch.randn(cfg.n_blobs, d))  # Q, one token per blob
        self.phi = MLP(d + e, d, d)
        self.head_x = MLP(e, d, 3)
        self.head_r = MLP(e, d, 4)
        self.head_s = MLP(d, d, cfg.radius_dims)
        self.head_o = MLP(d, d, 1)
        self.head_f = MLP(d, d, d)
        # Start every blob at its attention centroid, unrotated, at the initial radius.
        for head in (self.head_x, self.head_r, self.head_s):
            nn.init.zeros_(head[-1].weight)
            nn.init.zeros_(head[-1].bias)
        self.register_buffer("identity_q", torch.tensor(IDENTITY_QUATERNION), persistent=False)

    def point_features(self, points: torch.Tensor) -> torch.Tensor:
        """Shapes: points (B, N, 3) -> F (B, N, C)"""
        return self.features(points, positional_encoding(points, self.cfg.pe_freqs))

    def forward(self, points: torch.Tensor) -> dict[str, torch.Tensor | Blobs]:
        """Shapes: points (B, N, 3) -> blobs (K per batch), features F (B, N, C), attention W (B, K, N)"""
        B, N, _ = points.shape
        cfg = self.cfg
        pe = positional_encoding(points, cfg.pe_freqs)  # (B, N, E)
        feats = self.features(points, pe)  # (B, N, C)
        logits = torch.einsum("kc,bnc->bkn", self.codebook, feats) / math.sqrt(cfg.dim)  # (B, K, N)
        W = logits.softmax(dim=-1)  # (B, K, N): each token's distribution over the points
        f_pose = W @ pe  # (B, K, E)
        f_id = W @ self.phi(torch.cat([feats, pe], dim=-1))  # (B, K, C)

        centroid = W @ points  # (B, K, 3)
        x = centroid + cfg.init_radius * torch.tanh(self.head_x(f_pose))  # (B, K, 3)
        r = F.normalize(self.head_r(f_pose) + self.identity_q, dim=-1)  # (B, K, 4)
        s = cfg.init_radius * torch.exp(3.0 * torch.tanh(self.head_s(f_id) / 3.0))  # (B, K, S)
        o = torch.sigmoid(self.head_o(f_id)).squeeze(-1)  # (B, K)
        f = self.head_f(f_id)  # (B, K, C)
        return {"blobs": Blobs(x=x, r=r, s=s, o=o, f=f), "features": feats, "attention": W}
