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
        # Tiny and it produces the update itself: float32 even under reduced-precision autocast
        # (a bfloat16 ξ would round 0.1 rad by 0.02°).
        with torch.autocast(device_type=x.device.type, enabled=False):
            x = x.to(self.out.weight.dtype)
            for layer in self.hidden:
                x = self.act(layer(x))
            return self.out(x)
