"""Generic building blocks of the encoders, one concept per file.

- ``attention.py``: multi-head self-attention, :class:`Attention` (fused ``qkv`` / ``proj``,
  DINOv2's names; the image encoder) and :class:`SelfAttention` (``in_proj_weight`` /
  ``in_proj_bias`` / ``out_proj``, ``nn.MultiheadAttention``'s names; the point encoder).
- ``mlp.py``: :class:`Mlp`, the feed-forward layer fc1 → exact GELU → fc2.
- ``layer_scale.py``: :class:`LayerScale`, a learnable per-channel scale ``gamma``.
- ``patch_embed.py``: :class:`PatchEmbed`, image → one token per non-overlapping patch.
- ``position.py``: :func:`sine_position_embedding` of 3-D coordinates and its module form
  :class:`SinePositionEmbedding` (no parameters).
- ``norm_folding.py``: eval BatchNorms as affine maps, :func:`bn_scale_shift`, and folded into
  the layer before them, :func:`fold_bn` (``nn.Linear``) and :func:`fold_conv_bn`
  (``nn.Conv2d``).

The transformer blocks that combine these stay with their encoder (``image_encoder.Block``,
``point_encoder.GPTBlock``, with their inference classes): each fixes one model's structure,
numerics and state-dict names. Attribute names here are state-dict names (the official DINOv2
and ProjFusion weights load strictly): do not rename them.
"""
from __future__ import annotations

from .attention import Attention, SelfAttention
from .layer_scale import LayerScale
from .mlp import Mlp
from .norm_folding import bn_scale_shift, fold_bn, fold_conv_bn
from .patch_embed import PatchEmbed
from .position import sine_position_embedding, SinePositionEmbedding

__all__ = [
    "Attention",
    "SelfAttention",
    "LayerScale",
    "Mlp",
    "bn_scale_shift",
    "fold_bn",
    "fold_conv_bn",
    "PatchEmbed",
    "sine_position_embedding",
    "SinePositionEmbedding",
]
