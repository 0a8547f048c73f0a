"""Parameter-free sine position embedding of 3-D coordinates."""
from __future__ import annotations

import math

import torch
from torch import nn
import torch.nn.functional as F

__all__ = ["sine_position_embedding", "SinePositionEmbedding"]


def sine_position_embedding(xyz: torch.Tensor, dim: int, temperature: float = 1.0) -> torch.Tensor:
    """Sine embedding of 3-D coordinates: (..., 3) → (..., dim), no parameters.

    With p = 2·floor(dim/6) channels per coordinate, coordinate c fills channels
    [c·p, (c+1)·p): channel c·p + 2j is sin(2π·x_c / T^(2j/p)) and c·p + 2j + 1 the cos of the
    same argument (T = temperature; with T = 1 every pair is [sin(2πx), cos(2πx)]). 2π·x is
    one float32 multiply. For dim divisible by 6 (the reference: 384 → 128 per coordinate)
    that is every channel; otherwise the last dim − 3p channels are zero (e.g. 2 of 128).
    """
    if dim < 6:
        raise ValueError(f"dim must be at least 6, got {dim}")
    per = 2 * (dim // 6)
    x = xyz.to(torch.float32) * (2 * math.pi)  # (..., 3)
    if temperature != 1.0:
        j = torch.arange(per // 2, dtype=torch.float32, device=xyz.device)
        x = x.unsqueeze(-1) / (temperature ** (2 * j / per))  # (..., 3, per/2)
    else:
        x = x.unsqueeze(-1).expand(*x.shape, per // 2)
    emb = torch.stack([x.sin(), x.cos()], dim=-1).reshape(*xyz.shape[:-1], 3 * per)
    if 3 * per != dim:
        emb = F.pad(emb, (0, dim - 3 * per))
    return emb


class SinePositionEmbedding(nn.Module):
    """Module form of :func:`sine_position_embedding` (no parameters)."""

    def __init__(self, dim: int, temperature: float = 1.0):
        super().__init__()
        if dim < 6:
            raise ValueError(f"dim must be at least 6, got {dim}")
        self.dim = dim
        self.temperature = temperature

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        return sine_position_embedding(xyz, self.dim, self.temperature)
