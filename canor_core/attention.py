"""One attention block for self- and cross-attention, on scaled_dot_product_attention."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class Attention(nn.Module):
    """Multi-head attention from queries (B, Q, C) to a context (B, T, Cc) (itself by default).

    Uses ``F.scaled_dot_product_attention``, which picks a fused, memory-efficient kernel
    (flash / memory-efficient on GPU, a fused CPU kernel otherwise), as the paper does.
    """

    def __init__(self, dim: int, n_heads: int, context_dim: int | None = None):
        super().__init__()
        context_dim = context_dim or dim
        self.n_heads = n_heads
        self.to_q = nn.Linear(dim, dim, bias=False)
        self.to_kv = nn.Linear(context_dim, 2 * dim, bias=False)
        self.out = nn.Linear(dim, dim)

    def split_heads(self, t: torch.Tensor) -> torch.Tensor:
        B, T, C = t.shape
        return t.view(B, T, self.n_heads, C // self.n_heads).transpose(1, 2)  # (B, nh, T, hs)

    def context_kv(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values of a context, computed once when many query chunks share it."""
        k, v = self.to_kv(context).chunk(2, dim=-1)  # (B, T, C) each
        return self.split_heads(k), self.split_heads(v)  # (B, nh, T, hs) each

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None,
                kv: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """Shapes: x (B, Q, C), context (B, T, Cc) -> (B, Q, C)"""
        B, Q, C = x.shape
        if kv is None:
            kv = self.context_kv(x if context is None else context)
        q = self.split_heads(self.to_q(x))  # (B, nh, Q, hs)
        y = F.scaled_dot_product_attention(q, *kv)  # (B, nh, Q, hs)
        return self.out(y.transpose(1, 2).reshape(B, Q, C))  # (B, Q, C)


class MLP(nn.Sequential):
    def __init__(self, dim: int, hidden: int, out: int | None = None):
        super().__init__(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, out or dim))
