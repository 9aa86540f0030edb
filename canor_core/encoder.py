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
        # The points' embedding reads γ(p), and each point's unit normal when cfg.point_normals.
        self.features = PointTransformer(d, cfg.encoder_blocks, cfg.knn, e + cfg.point_channels - 3, cfg.mlp_ratio)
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

    def _features(self, samples: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Shapes: samples (B, N, cfg.point_channels) -> xyz (B, N, 3), γ(xyz) (B, N, E), F (B, N, C)"""
        points = samples[..., :3]
        pe = positional_encoding(points, self.cfg.pe_freqs)  # (B, N, E)
        embedded = torch.cat([pe, samples[..., 3:]], dim=-1) if self.cfg.point_normals else pe
        return points, pe, self.features(points, embedded)

    def point_features(self, samples: torch.Tensor) -> torch.Tensor:
        """Shapes: samples (B, N, cfg.point_channels) -> F (B, N, C)"""
        return self._features(samples)[2]

    def forward(self, samples: torch.Tensor) -> dict[str, torch.Tensor | Blobs]:
        """Shapes: samples (B, N, cfg.point_channels): xyz, then the unit normal when
        cfg.point_normals -> blobs (K per batch), features F (B, N, C), attention W (B, K, N)"""
        cfg = self.cfg
        points, pe, feats = self._features(samples)  # (B, N, 3), (B, N, E), (B, N, C)
        logits = torch.einsum("kc,bnc->bkn", self.codebook, feats) / math.sqrt(cfg.dim)  # (B, K, N)
        W = logits.softmax(dim=-1)  # (B, K, N): each token's distribution over the points
        f_pose = W @ pe  # (B, K, E)
        f_id = W @ self.phi(torch.cat([feats, pe], dim=-1))  # (B, K, C)

        centroid = W @ points  # (B, K, 3)
        x = centroid + cfg.init_radius * torch.tanh(self.head_x(f_pose))  # (B, K, 3)
        f_rot = f_pose
        if cfg.relative_rotation:  # γ of the attended points about the centroid, (B, K, E)
            f_rot = torch.einsum("bkn,bkne->bke", W,
                                 positional_encoding(points[:, None] - centroid[:, :, None], cfg.pe_freqs))
        r = F.normalize(self.head_r(f_rot) + self.identity_q, dim=-1)  # (B, K, 4)
        s = cfg.init_radius * torch.exp(3.0 * torch.tanh(self.head_s(f_id) / 3.0))  # (B, K, S)
        o = torch.sigmoid(self.head_o(f_id)).squeeze(-1)  # (B, K)
        f = self.head_f(f_id)  # (B, K, C)
        return {"blobs": Blobs(x=x, r=r, s=s, o=o, f=f), "features": feats, "attention": W}
