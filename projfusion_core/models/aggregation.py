"""Aggregation of the attended patch grid: two residual basic blocks, pooling, SiLU."""
from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F

from . import fast
from .layers import fold_conv_bn


class BasicBlock(nn.Module):
    """3×3 conv–BN–SiLU–3×3 conv–BN plus a 1×1 conv–BN shortcut (always, as the reference), SiLU.

    Inference uses :class:`InferenceBasicBlock` (BatchNorms folded).
    """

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


class InferenceBasicBlock(BasicBlock):
    """:class:`BasicBlock` for inference (``models.inference``), same parameters and state dict.

    In eval mode without autograd (``fast.active``): the BatchNorms folded into the
    convolutions (:meth:`folded`; weights cached until a parameter or statistic changes, which
    removes three normalisation passes), oneDNN pre-packed bf16 weights (the "onednn_conv"
    path), Winograd for wide float32 3×3 ones (the "winograd" path), the SiLU fused; each path
    where ``fast.path_on``. Otherwise :class:`BasicBlock`'s computation.
    """

    def _pairs(self):
        return ((self.conv1, self.bn1), (self.conv2, self.bn2),
                (self.shortcut[0], self.shortcut[1]))

    def folded(self, x: torch.Tensor | None = None) -> tuple:
        """Return the BN-folded eval convolutions (cached).

        ((w1, b1, p1, u1), (w2, b2, p2, u2), (ws, bs, ps, us)), with oneDNN pre-packed forms
        ``p*`` for bf16 weights and Winograd forms ``u*`` for wide float32 3×3 ones (None
        otherwise).
        """
        sources = tuple(t for conv, bn in self._pairs()
                        for t in (conv.weight, bn.weight, bn.bias, bn.running_mean, bn.running_var))

        def build():
            out = []
            for (conv, bn), pad in zip(self._pairs(), (1, 1, 0)):
                w, b = fold_conv_bn(conv, bn)
                shape = [x.shape[0] if x is not None else 1, w.shape[1],
                         *(x.shape[-2:] if x is not None else (16, 32))]
                out.append((w, b, fast.pack_conv2d(w, pad, shape), fast.winograd_weight(w)))
            return tuple(out)

        # oneDNN packs for one input shape: a batch-1 packing used at batch 8 was 4x slower.
        shape = (tuple(x.shape) if x is not None and self.conv1.weight.dtype == torch.bfloat16
                 else ())
        return fast.cached(self, f"folded{shape}", sources, build)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not fast.active(self):
            return super().forward(x)
        (w1, b1, p1, u1), (w2, b2, p2, u2), (ws, bs, ps, _) = self.folded(x)
        if not fast.path_on(self, "winograd"):
            u1 = u2 = None
        if not fast.path_on(self, "onednn_conv"):
            p1 = p2 = ps = None
        y = fast.conv2d(x, w1, p1, b1, 1, silu=True, winograd=u1)
        y = fast.conv2d(y, w2, p2, b2, 1, winograd=u2)
        return F.silu(y + fast.conv2d(x, ws, ps, bs, 0))


class Aggregation(nn.Module):
    """(B, H_p·W_p, C) tokens → (B, planes·pool_h·pool_w) feature vector.

    Args:
        in_channels: attention output width (384 in the paper).
        planes: output channels of the second block (96 in the paper).
        pool: adaptive average pool size (2, 4 in the paper).

    The row-major token sequence is viewed as a channels-last (B, C, H_p, W_p) image (no copy).
    """

    def __init__(self, in_channels: int, planes: int = 96, pool: tuple[int, int] = (2, 4)) -> None:
        super().__init__()
        self.blocks = nn.Sequential(BasicBlock(in_channels, in_channels),
                                    BasicBlock(in_channels, planes))
        self.pool = nn.AdaptiveAvgPool2d(tuple(pool))
        self.act = nn.SiLU()
        self.out_dim = planes * pool[0] * pool[1]

    def forward(self, tokens: torch.Tensor, grid_hw: tuple[int, int]) -> torch.Tensor:
        b, n, c = tokens.shape
        x = tokens.reshape(b, grid_hw[0], grid_hw[1], c).permute(0, 3, 1, 2)
        return self.act(self.pool(self.blocks(x)).flatten(1))
