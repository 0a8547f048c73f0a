"""Multi-head self-attention, in the two parameter layouts the encoders' weights use.

:class:`Attention`: a fused ``qkv`` ``nn.Linear`` and ``proj`` (DINOv2's names, the image
encoder); :class:`SelfAttention`: ``in_proj_weight`` / ``in_proj_bias`` and ``out_proj``
(``nn.MultiheadAttention``'s names, the point encoder; PointGPT's weights use them). Both:
no mask, no dropout, softmax scale 1/sqrt(head_dim), batch first.
"""
from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F

__all__ = ["Attention", "SelfAttention"]


class Attention(nn.Module):
    """Multi-head self-attention with a fused qkv projection (q | k | v, each head-major)."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"embed_dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        qkv = self.qkv(x).view(B, N, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])  # scale 1/sqrt(head_dim)
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class SelfAttention(nn.Module):
    """nn.MultiheadAttention-compatible self-attention (batch first, no mask, no dropout).

    ``in_proj_weight`` rows [0:C] → q, [C:2C] → k, [2C:3C] → v; heads are head-major channel
    slices; softmax scale 1/sqrt(C / num_heads); ``out_proj`` with bias.
    """

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"width {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * dim, dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * dim))
        self.out_proj = nn.Linear(dim, dim)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, L, C = x.shape
        qkv = F.linear(x, self.in_proj_weight, self.in_proj_bias)
        qkv = qkv.view(B, L, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        return self.out_proj(out.transpose(1, 2).reshape(B, L, C))
