"""CanorModel: the encoder and decoder together, with the paper's training forward pass."""

from __future__ import annotations

import torch
from torch import nn

from .blobs import Blobs
from .config import CanorConfig
from .decoder import Decoder
from .encoder import Encoder
from .voxelize import blob_local_coords, blob_weights


class CanorModel(nn.Module):
    """``encode(points)`` -> blobs + features; ``decode(blobs, features)`` -> grid tokens;
    ``occupancy(tokens, queries)`` -> logits. Training and meshing share this one path."""

    def __init__(self, cfg: CanorConfig | None = None):
        super().__init__()
        self.cfg = cfg or CanorConfig()
        self.encoder = Encoder(self.cfg)
        self.decoder = Decoder(self.cfg)

    def encode(self, points: torch.Tensor) -> dict:
        """Shapes: points (B, N, P) -> {"blobs": Blobs (B, K), "features": (B, N, C), "attention": (B, K, N)};
        P = cfg.point_channels: xyz, then the unit normal when cfg.point_normals."""
        P = self.cfg.point_channels
        if points.dim() != 3 or points.shape[-1] != P:
            what = "xyz and unit normal" if self.cfg.point_normals else "xyz"
            raise ValueError(f"points must have shape (B, N, {P}) ({what}), got {tuple(points.shape)}")
        return self.encoder(points)

    def decode(self, blobs: Blobs, features: torch.Tensor | None,
               source: tuple[torch.Tensor, Blobs] | None = None) -> dict:
        """Shapes: blobs (B, K), features (B, N, C), source (points (B, N, P), their blobs (B, K))
            -> {"tokens": (B, G, C), "grid_weights": (B, G), "local": context or None}"""
        return self.decoder(blobs, features, source)

    def occupancy(self, tokens: torch.Tensor, queries: torch.Tensor, chunk: int = 65536,
                  local=None) -> torch.Tensor:
        return self.decoder.occupancy(tokens, queries, chunk, local)

    def forward(self, source: torch.Tensor, target: torch.Tensor, queries: torch.Tensor) -> dict:
        """The training tuple: identity (s, o, f) and point features from the source frame M,
        pose (x, r) from the target frame M'; occupancy of M' at the queries.

        Shapes: source (B, N, P), target (B, N, P) (P = cfg.point_channels), queries (B, Q, 3)
            -> logits (B, Q), grid_weights (B, G), blobs (B, K), source/target encodings
        """
        src = self.encode(source)
        tgt = src if target is source else self.encode(target)
        blobs = Blobs.combine(pose_of=tgt["blobs"], identity_of=src["blobs"])
        decoded = self.decode(blobs, src["features"], source=(source, src["blobs"]))
        logits = self.occupancy(decoded["tokens"], queries, local=decoded["local"])
        return {"logits": logits, "grid_weights": decoded["grid_weights"], "blobs": blobs,
                "query_weights": self.blob_weight_sum(blobs, queries), "source": src, "target": tgt}

    def blob_weight_sum(self, blobs: Blobs, points: torch.Tensor) -> torch.Tensor:
        """Σ_j w_j(p), the summed blob kernels at arbitrary points (W_G of the grid, anywhere).

        Shapes: blobs (B, K), points (B, P, 3) -> (B, P)"""
        local = blob_local_coords(points, blobs.x, blobs.r, blobs.s)
        return blob_weights(local, blobs.o, self.cfg.kernel_c).sum(-1)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
