"""The network's inference form: modules swapped for their fast inference classes.

Training modules (``Block``, ``GPTBlock``, ``MiniPointNet``, ``BasicBlock``) have one numeric
path, the plain one. Each has an inference subclass beside it (``InferenceBlock``, ...: the way
dinov2 offers ``MemEffAttention(Attention)``) with the same parameters and state-dict names,
whose ``forward`` uses folded / pre-packed weights (``models/fast.py``) in eval mode without
autograd and its base class's computation otherwise. :func:`inference_modules` swaps them in;
:func:`cast_for_inference` also stores the matrix-product weights in a reduced precision.
"""
from __future__ import annotations

import copy
from typing import Sequence

import torch
from torch import nn

from .aggregation import BasicBlock, InferenceBasicBlock
from .heads import MLPHead
from .image_encoder import Block, InferenceBlock
from .point_encoder import GPTBlock, InferenceGPTBlock, InferenceMiniPointNet, MiniPointNet

__all__ = ["INFERENCE_CLASSES", "PARTS", "inference_modules", "cast_for_inference"]

#: training class → its inference class (a subclass with the same parameters)
INFERENCE_CLASSES: dict[type, type] = {
    Block: InferenceBlock,
    GPTBlock: InferenceGPTBlock,
    MiniPointNet: InferenceMiniPointNet,
    BasicBlock: InferenceBasicBlock,
}

#: parts of the network a precision may reduce ("step": everything outside the two encoders)
PARTS = ("image_encoder", "point_encoder", "step")


def inference_modules(model: nn.Module) -> nn.Module:
    """Swap every module of ``model`` that has an inference class for it, in place.

    Parameters, buffers, state-dict names and hooks stay; in training mode or with autograd on
    the inference classes compute as their base classes, so the model still trains. Returns
    ``model``.
    """
    for module in model.modules():
        cls = INFERENCE_CLASSES.get(type(module))
        if cls is not None:
            module.__class__ = cls
    return model


def cast_for_inference(model: nn.Module, dtype: torch.dtype,
                       parts: Sequence[str] = PARTS,
                       fp32_modules: Sequence[str] = ()) -> nn.Module:
    """Return a copy of ``model`` for reduced-precision inference (inference modules swapped in).

    Its matrix-product weights (``nn.Linear``/``nn.Conv*`` weights and biases, attention
    ``in_proj_*``) in ``parts`` (of :data:`PARTS`; "step" = everything outside the two encoders)
    are stored in ``dtype``.

    Under autocast these weights are then used as they are instead of being converted on every
    call (those conversions were the largest cost of bf16 autocast inference). Norms, the
    position tables, the attention gains and the MLP heads (which produce ξ) stay float32;
    the geometry (projection, harmonic embedding, the embedding part of the key projection and
    the attention itself) runs in float32 regardless (see the model modules). State-dict key
    names are unchanged; only the dtypes of those tensors differ. ``model`` is not modified.
    ``fp32_modules``: names of modules (``model.get_submodule`` paths) whose weights stay float32
    inside the reduced parts — only where their inference code then computes in float32 (the
    mini-PointNet's ``point_encoder.mini_pointnet.conv1``, which reads the coordinates).
    """
    unknown = set(parts) - set(PARTS)
    if unknown:
        raise ValueError(f"cast_for_inference: unknown parts {sorted(unknown)}; "
                         f"expected some of {PARTS}")
    out = copy.deepcopy(model)
    keep = {id(p) for m in out.modules() if isinstance(m, MLPHead) for p in m.parameters()}
    encoders = {"image_encoder": out.image_encoder, "point_encoder": out.point_encoder}
    for name, module in encoders.items():
        if name not in parts:
            keep |= {id(p) for p in module.parameters()}
    for name in fp32_modules:
        keep |= {id(p) for p in out.get_submodule(name).parameters()}
    if "step" not in parts:
        inside = {id(p) for module in encoders.values() for p in module.parameters()}
        keep |= {id(p) for p in out.parameters() if id(p) not in inside}
    for m in out.modules():
        if isinstance(m, (nn.Linear, nn.Conv1d, nn.Conv2d, nn.Conv3d)):
            names = ("weight", "bias")
        else:
            names = ("in_proj_weight", "in_proj_bias")
        for name in names:
            p = getattr(m, name, None)
            if isinstance(p, nn.Parameter) and p.is_floating_point() and id(p) not in keep:
                p.data = p.data.to(dtype)
    return inference_modules(out)
