"""Aggregation of the attended patch grid: two residual basic blocks, pooling, SiLU."""
from __future__ import annotations

import torch
from torch import nn


class BasicBlock(nn.Module):
    """3×3 conv–BN–SiLU–3×3 conv–BN plus a 1×1 conv–BN shortcut (always, as the reference), SiLU."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.shortcut = nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, bias=False),
                                      nn.BatchNorm2d(out_channels))
        self.act = nn.SiLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.act(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.act(y + self.shortcut(x))


class Aggregation(nn.Module):
    """(B, H_p·W_p, C) tokens → (B, planes·pool_h·pool_w) feature vector.

    Args:
        in_channels: attention output width (384 in the paper).
        planes: output channels of the second block (96 in the paper).
        pool: adaptive average pool size (2, 4 in the paper).
    """

    def __init__(self, in_channels: int, planes: int = 96, pool: tuple[int, int] = (2, 4)) -> None:
        super().__init__()
        self.blocks = nn.Sequential(BasicBlock(in_channels, in_channels), BasicBlock(in_channels, planes))
        self.pool = nn.AdaptiveAvgPool2d(tuple(pool))
        self.act = nn.SiLU()
        self.out_dim = planes * pool[0] * pool[1]

    def forward(self, tokens: torch.Tensor, grid_hw: tuple[int, int]) -> torch.Tensor:
        b, n, c = tokens.shape
        x = tokens.transpose(1, 2).reshape(b, c, grid_hw[0], grid_hw[1])
        return self.act(self.pool(self.blocks(x)).flatten(1))
