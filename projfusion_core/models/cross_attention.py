"""Extrinsic-aware, scale-free cross-attention (queries: image patches; keys/values: point groups)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ExtrinsicCrossAttention(nn.Module):
    """Multi-head cross-attention with RMS-normalised queries and keys and softmax scale 1.

    Args:
        query_dim: image token width + harmonic embedding width.
        key_dim: point token width + harmonic embedding width.
        num_heads, head_dim: heads × head_dim is the inner width and the output width.

    Only the query side is LayerNorm-ed. q and k are L2-normalised per head and multiplied by
    √head_dim and a learnable per-head gain (``q_gain``/``k_gain``, shape (heads, 1, head_dim)).
    No residual, no FFN.
    """

    def __init__(self, query_dim: int, key_dim: int, num_heads: int = 6, head_dim: int = 64) -> None:
        super().__init__()
        inner = num_heads * head_dim
        self.num_heads = num_heads
        self.head_dim = head_dim
        self.query_norm = nn.LayerNorm(query_dim, eps=1e-5)
        self.q_proj = nn.Linear(query_dim, inner, bias=False)
        self.kv_proj = nn.Linear(key_dim, 2 * inner, bias=False)
        self.q_gain = nn.Parameter(torch.ones(num_heads, 1, head_dim))
        self.k_gain = nn.Parameter(torch.ones(num_heads, 1, head_dim))
        self.out_proj = nn.Linear(inner, inner, bias=False)

    @property
    def out_dim(self) -> int:
        return self.num_heads * self.head_dim

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        return x.view(b, n, self.num_heads, self.head_dim).transpose(1, 2)

    def forward(self, queries: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
        """queries (B, Nq, query_dim), keys (B, Nk, key_dim) → (B, Nq, heads·head_dim)."""
        q = self._heads(self.q_proj(self.query_norm(queries)))
        k, v = self.kv_proj(keys).chunk(2, dim=-1)
        k, v = self._heads(k), self._heads(v)
        scale = self.head_dim ** 0.5
        q = F.normalize(q, dim=-1, eps=1e-12) * (scale * self.q_gain)
        k = F.normalize(k, dim=-1, eps=1e-12) * (scale * self.k_gain)
        out = F.scaled_dot_product_attention(q, k, v, scale=1.0)
        b, _, n, _ = out.shape
        return self.out_proj(out.transpose(1, 2).reshape(b, n, -1))
