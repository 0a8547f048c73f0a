"""BatchNorm folding for inference: eval BatchNorms (running statistics) as affine maps.

:func:`bn_scale_shift` gives a BatchNorm's per-channel (scale, shift); :func:`fold_bn` and
:func:`fold_conv_bn` fold it into the ``nn.Linear`` / ``nn.Conv2d`` before it (the
inference classes' fast paths use them). :func:`bn_scale_shift` and :func:`fold_conv_bn` compute
in float32; :func:`fold_bn` in the dtypes of the parameters it is given.
"""
from __future__ import annotations

from typing import Tuple

import torch
from torch import nn

__all__ = ["bn_scale_shift", "fold_bn", "fold_conv_bn"]


def bn_scale_shift(bn: nn.modules.batchnorm._BatchNorm) -> Tuple[torch.Tensor, torch.Tensor]:
    """(scale, shift) float32 of an eval BatchNorm: bn(y) = y·scale + shift."""
    scale = (bn.running_var.float() + bn.eps).rsqrt()
    if bn.weight is not None:
        scale = scale * bn.weight.float()
    shift = -bn.running_mean.float() * scale
    if bn.bias is not None:
        shift = shift + bn.bias.float()
    return scale, shift


def fold_bn(lin: nn.Linear, bn: nn.BatchNorm1d) -> Tuple[torch.Tensor, torch.Tensor]:
    """Weight and bias of ``bn(lin(x))`` with the BatchNorm in eval mode (running statistics)."""
    scale = bn.running_var.add(bn.eps).rsqrt()
    if bn.weight is not None:
        scale = scale * bn.weight
    shift = -bn.running_mean * scale
    if bn.bias is not None:
        shift = shift + bn.bias
    return lin.weight * scale.unsqueeze(1), lin.bias * scale + shift


def fold_conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight and bias of ``bn(conv(x))`` with the BatchNorm in eval mode (running statistics).

    Computed in float32 and stored in the conv weight's dtype, channels-last.
    """
    scale, shift = bn_scale_shift(bn)
    dtype = conv.weight.dtype
    w = (conv.weight.float() * scale[:, None, None, None]).to(dtype)
    return w.contiguous(memory_format=torch.channels_last), shift.to(dtype)
