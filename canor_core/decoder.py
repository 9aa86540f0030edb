"""Decoder D: blobs -> 8³ feature volume -> attention -> occupancy at any query point (3.3)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .attention import MLP, Attention
from .blobs import Blobs
from .config import CanorConfig
from .deform import carry_normals, carry_points, skinning_weights
from .geometry import grid_points, nearest_indices, positional_encoding
from .voxelize import voxelize

# Floats per (chunk, k, C) tensor of the local path. A chunk also holds at most this / N queries: the bound the
# (chunk, N) distances needed before nearest_indices, kept for the chunk's other tensors (without it the
# characters field at 100,000 points peaked at 1,022 MB of RSS instead of 854).
LOCAL_BUDGET = 2 ** 24

# Carried source points (B, N, P): xyz, then their unit normals when cfg.point_normals; their features (B, N, C).
LocalContext = tuple[torch.Tensor, torch.Tensor]


class LocalDetail(nn.Module):
    """Attention of each query to its k nearest carried source points (a deviation from the
    paper, ``CanorConfig.local_k``): keys and values are the points' features plus an
    embedding of the query-to-point offset, so a query near the surface reads the local
    geometry directly. With ``normals`` the embedding also reads the point's unit normal and
    the query's signed distance to its tangent plane. Neighbours are chosen by distance, then
    gathered by flat index."""

    def __init__(self, dim: int, k: int, scale: float, normals: bool = False):
        super().__init__()
        self.k, self.scale, self.normals = k, scale, normals
        self.norm_q = nn.LayerNorm(dim)
        self.to_q = nn.Linear(dim, dim, bias=False)
        self.norm_context = nn.LayerNorm(dim)
        self.to_kv = nn.Linear(dim, 2 * dim, bias=False)
        self.offset = MLP(8 if normals else 4, dim, dim)
        self.out = nn.Linear(dim, dim)

    def context_kv(self, context: LocalContext) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Shapes: -> points (B, N, P), keys (B, N, C), values (B, N, C)"""
        points, features = context
        k, v = self.to_kv(self.norm_context(features)).chunk(2, dim=-1)
        return points, k, v

    def forward(self, h: torch.Tensor, queries: torch.Tensor,
                kv: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """Shapes: h (B, Q, C), queries (B, Q, 3) -> (B, Q, C)"""
        points, keys, values = kv
        B, Q, C = h.shape
        N, P = points.shape[1:]
        idx = nearest_indices(queries, points[..., :3], self.k)  # (B, Q, k)
        flat = (idx + torch.arange(B, device=idx.device)[:, None, None] * N).reshape(-1)  # (B·Q·k,)
        near = points.reshape(B * N, P).index_select(0, flat).view(B, Q, self.k, P)  # faster than [flat] on CPUs
        rel = (queries[:, :, None, :] - near[..., :3]) / self.scale  # (B, Q, k, 3)
        parts = [rel, rel.norm(dim=-1, keepdim=True)]
        if self.normals:
            normal = near[..., 3:6]
            parts += [normal, (rel * normal).sum(-1, keepdim=True)]  # signed distance to the tangent plane
        pos = self.offset(torch.cat(parts, dim=-1))  # (B, Q, k, C)
        k = keys.reshape(B * N, C).index_select(0, flat).view(B, Q, self.k, C) + pos
        v = values.reshape(B * N, C).index_select(0, flat).view(B, Q, self.k, C) + pos
        q = self.to_q(self.norm_q(h))  # (B, Q, C)
        att = torch.einsum("bqc,bqkc->bqk", q, k).div(math.sqrt(C)).softmax(-1)  # (B, Q, k)
        return self.out(torch.einsum("bqk,bqkc->bqc", att, v))  # (B, Q, C)


class DecoderLayer(nn.Module):
    """Self-attention over grid tokens, cross-attention to the point features, an MLP."""

    def __init__(self, dim: int, n_heads: int, mlp_ratio: int, cross: bool):
        super().__init__()
        self.norm_self = nn.LayerNorm(dim)
        self.self_attn = Attention(dim, n_heads)
        self.cross = cross
        if cross:
            self.norm_cross = nn.LayerNorm(dim)
            self.norm_context = nn.LayerNorm(dim)
            self.cross_attn = Attention(dim, n_heads)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = MLP(dim, mlp_ratio * dim)

    def residual_outputs(self) -> list[nn.Linear]:
        """The last projection of each residual branch: with these zero the layer is the identity."""
        return [self.self_attn.out, self.mlp[-1]] + ([self.cross_attn.out] if self.cross else [])

    def forward(self, tokens: torch.Tensor, context: torch.Tensor | None) -> torch.Tensor:
        """Shapes: tokens (B, G, C), context (B, N, C) -> (B, G, C)"""
        tokens = tokens + self.self_attn(self.norm_self(tokens))
        if self.cross:
            tokens = tokens + self.cross_attn(self.norm_cross(tokens), self.norm_context(context))
        return tokens + self.mlp(self.norm_mlp(tokens))


class Decoder(nn.Module):
    def __init__(self, cfg: CanorConfig):
        super().__init__()
        self.cfg = cfg
        d, e = cfg.dim, cfg.pe_dim
        self.register_buffer("grid", grid_points(cfg.grid_res, cfg.half_extent), persistent=False)
        # Background blob j = 0: a learned weight (kept positive) and feature, shared by all inputs.
        self.background_weight_raw = nn.Parameter(torch.tensor(math.log(math.expm1(0.05))))
        # A distinct (not zero) feature, so empty space reads differently from any blob at once.
        self.background_feature = nn.Parameter(torch.randn(d))
        self.augment = MLP(3 + 6 * cfg.augment_octaves, d, d)  # W_θ of the augmented blob features
        # Splatted features are a weight-normalized blend whose scale varies over orders of
        # magnitude between cells; normalizing each cell keeps the blobs' signal on par with
        # the grid's positional encoding, or the decoder learns to ignore the blobs.
        self.norm_grid = nn.LayerNorm(d)
        self.token_in = nn.Linear(d, d)
        self.grid_pe = nn.Linear(e, d)
        self.layers = nn.ModuleList(DecoderLayer(d, cfg.n_heads, cfg.mlp_ratio, cfg.identity_conditioning)
                                    for _ in range(cfg.decoder_layers))
        self.norm_tokens = nn.LayerNorm(d)
        self.query_embed = MLP(e, d, d)
        self.query_attn = Attention(d, cfg.n_heads)
        self.norm_query = nn.LayerNorm(d)
        self.occupancy_head = MLP(d, cfg.mlp_ratio * d, 1)
        self.local = LocalDetail(d, cfg.local_k, cfg.local_scale, cfg.point_normals) if cfg.local_k else None

    @property
    def background_weight(self) -> torch.Tensor:
        return F.softplus(self.background_weight_raw)

    def voxelize(self, blobs: Blobs) -> tuple[torch.Tensor, torch.Tensor]:
        """Shapes: blobs (B, K) -> features F̃_G (B, G, C), summed weights W_G (B, G)"""
        cfg = self.cfg
        return voxelize(self.grid, blobs.x, blobs.r, blobs.s, blobs.o, blobs.f,
                        self.background_weight, self.background_feature,
                        augment=lambda local: self.augment(positional_encoding(local, cfg.augment_octaves)),
                        c=cfg.kernel_c)

    def forward(self, blobs: Blobs, features: torch.Tensor | None,
                source: tuple[torch.Tensor, Blobs] | None = None) -> dict:
        """Decode blobs (conditioned on the source's point features) into grid tokens.

        ``source``: the source's points and the blobs they were encoded with, which the local
        path (``cfg.local_k``) carries to ``blobs``' pose; ignored by the paper's decoder.

        Shapes: blobs (B, K), features F (B, N, C), source ((B, N, P), (B, K))
            -> tokens (B, G, C), grid_weights (B, G), local (carried points (B, N, P), F) or None
        """
        if self.cfg.identity_conditioning and features is None:
            raise ValueError("this model is identity-conditioned: pass the source's point features")
        local = None
        if self.local is not None:
            if source is None or features is None:
                raise ValueError("this model has a local path: pass the source's points, blobs and features")
            samples, rest = source
            if samples.shape[-1] != self.cfg.point_channels:
                raise ValueError(f"the source's points must have {self.cfg.point_channels} channels "
                                 f"(point_normals={self.cfg.point_normals}), got {samples.shape[-1]}")
            points = samples[..., :3]
            weights = skinning_weights(points, rest, self.cfg.kernel_c)  # (B, N, K)
            carried = carry_points(points, weights, rest, blobs)
            if self.cfg.point_normals:
                carried = torch.cat([carried, carry_normals(samples[..., 3:6], weights, rest, blobs)], dim=-1)
            local = (carried, features)
        grid_feats, grid_weights = self.voxelize(blobs)  # (B, G, C), (B, G)
        grid_pe = self.grid_pe(positional_encoding(self.grid, self.cfg.pe_freqs))  # (G, C)
        tokens = self.token_in(self.norm_grid(grid_feats)) + grid_pe  # (B, G, C)
        for layer in self.layers:
            tokens = layer(tokens, features)  # (B, G, C)
        return {"tokens": self.norm_tokens(tokens), "grid_weights": grid_weights, "local": local}

    def token_volume(self, tokens: torch.Tensor) -> torch.Tensor:
        """Grid tokens as a volume for trilinear sampling. Shapes: (B, G, C) -> (B, C, R, R, R)"""
        B, G, C = tokens.shape
        R = self.cfg.grid_res
        return tokens.transpose(1, 2).reshape(B, C, R, R, R)  # 'ij' order: dims are (x, y, z)

    def sample_volume(self, volume: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Trilinear interpolation of the token volume at points (normalized space).

        Shapes: volume (B, C, R, R, R), points (B, Q, 3) -> (B, Q, C)
        """
        B, Q, _ = points.shape
        # grid_sample wants (x, y, z) = (W, H, D) indices, the reverse of our 'ij' (x, y, z) dims.
        coords = (points / self.cfg.half_extent).flip(-1).view(B, Q, 1, 1, 3)
        sampled = F.grid_sample(volume, coords, mode="bilinear", padding_mode="border", align_corners=False)
        return sampled.view(B, -1, Q).transpose(1, 2)  # (B, Q, C)

    def occupancy(self, tokens: torch.Tensor, queries: torch.Tensor, chunk: int = 65536,
                  local: LocalContext | None = None) -> torch.Tensor:
        """Occupancy logits at arbitrary points, in chunks of at most ``chunk`` queries.
        ``local``: what ``forward`` returned under "local" (needed when ``cfg.local_k`` > 0).

        Shapes: tokens (B, G, C), queries (B, Q, 3) -> logits (B, Q)
        """
        if self.local is not None and local is None:
            raise ValueError("this model has a local path: pass the decoded 'local' context")
        kv = self.query_attn.context_kv(tokens)  # shared by every chunk
        local_kv = self.local.context_kv(local) if self.local is not None else None
        if local_kv is not None:
            per_query = queries.shape[0] * max(self.cfg.local_k * self.cfg.dim, local_kv[0].shape[1])
            chunk = min(chunk, max(256, LOCAL_BUDGET // per_query))
        volume = self.token_volume(tokens)  # (B, C, R, R, R)
        out = []
        for start in range(0, queries.shape[1], chunk):
            x = queries[:, start:start + chunk]  # (B, q, 3)
            q = self.query_embed(positional_encoding(x, self.cfg.pe_freqs)) + self.sample_volume(volume, x)
            if local_kv is not None:
                q = q + self.local(q, x, local_kv)
            h = q + self.query_attn(q, kv=kv)  # (B, q, C)
            out.append(self.occupancy_head(self.norm_query(h)).squeeze(-1))  # (B, q)
        return torch.cat(out, dim=1)
