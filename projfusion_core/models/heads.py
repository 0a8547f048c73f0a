"""MLP heads that turn an aggregated feature into a 3-vector (ω in rad, or v in m)."""
from __future__ import annotations

import torch
from torch import nn


class MLPHead(nn.Module):
    """Linear–SiLU stack; the last layer has no bias. Paper: 768 → 128 → 128 → 3."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...] = (128, 128), out_dim: int = 3) -> None:
        super().__init__()
        dims = [in_dim, *hidden]
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.act = nn.SiLU()
        self.out = nn.Linear(dims[-1], out_dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.hidden:
            x = self.act(layer(x))
        return self.out(x)
