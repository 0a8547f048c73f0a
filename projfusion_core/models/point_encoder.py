"""Point encoder: PointGPT-style grouping, mini-PointNet group tokens and a GPT-block transformer.

Pipeline (numerics as ``../shared/fixtures/README.md`` section 2):

1. Grouping (``grouping.py``): ``farthest_point_sample`` picks G centres, ``knn_indices``
   takes each centre's k nearest input points, ``chain_order`` orders the groups by a greedy
   nearest-neighbour chain; neighbourhood = neighbour xyz − centre xyz (the centre is the FPS
   seed point).
2. :class:`MiniPointNet` turns each (k, 3) neighbourhood into one token.
3. :func:`~.layers.sine_position_embedding` of the centres (``layers/position.py``) is re-added
   before every :class:`GPTBlock` (its attention: ``layers/attention.py``'s
   :class:`~.layers.SelfAttention`); a final LayerNorm ``ln_f`` gives the features.

**Units.** The encoder works in whatever units it is given. ProjFusion divides metric points by
the maximum depth (50 m) *before* calling it, so the returned centres are in 1/50 m; the
encoder itself never rescales.

State-dict names of :class:`PointEncoder` (ours; :func:`convert_reference_point_encoder_state_dict`
maps the reference PointGPT names onto them)::

    mini_pointnet.conv1.{weight [128, 3], bias}
    mini_pointnet.bn1.{weight, bias, running_mean, running_var, num_batches_tracked}
    mini_pointnet.conv2.{weight [256, 128], bias}      mini_pointnet.conv3.{weight [512, 512], bias}
    mini_pointnet.bn2.{...}                            mini_pointnet.conv4.{weight [E, 512], bias}
    blocks.{i}.ln_1.{weight, bias}
    blocks.{i}.attn.in_proj_weight [3C, C], blocks.{i}.attn.in_proj_bias [3C]
    blocks.{i}.attn.out_proj.{weight, bias}            blocks.{i}.ln_2.{weight, bias}
    blocks.{i}.mlp.0.{weight [4C, C], bias}            blocks.{i}.mlp.2.{weight [C, 4C], bias}
    ln_f.{weight, bias}
    (token_proj.{weight, bias} only when encoder_dims != width; not in the reference)
"""

from __future__ import annotations

import re
from typing import Dict, List, Mapping, Optional, Tuple

import torch
from torch import nn
import torch.nn.functional as F

from . import fast
from .grouping import group_points
from .layers import bn_scale_shift, fold_bn, SelfAttention, SinePositionEmbedding

__all__ = [
    "MiniPointNet",
    "GPTBlock",
    "PointEncoder",
    "pointgpt_tiny",
    "point_encoder_cpu",
    "convert_reference_point_encoder_state_dict",
    "infer_point_encoder_config",
    "REFERENCE_POINT_ENCODER_PREFIX",
    "MAX_DEPTH_M",
]

#: Prefix of the point encoder's keys inside a reference ProjFusion checkpoint.
REFERENCE_POINT_ENCODER_PREFIX = "encoder.fnet_3d.module."
#: Metric points are divided by this (metres) before the encoder, by the caller.
MAX_DEPTH_M = 50.0


# ============================================================================ tokens
class MiniPointNet(nn.Module):
    """Per-group PointNet: (B, G, k, 3) → (B, G, out_dim).

    conv1 3→128, bn1, ReLU, conv2 128→256, max over points → g; [g broadcast | per-point]
    (global first, 512) → conv3 512→512, bn2, ReLU, conv4 512→out_dim, max over points.
    The 1×1 convolutions are ``nn.Linear`` on channels-last (M, C) rows; conv3's product with
    the broadcast global half is computed once per group.
    """

    def __init__(self, out_dim: int):
        super().__init__()
        self.out_dim = out_dim
        self.conv1 = nn.Linear(3, 128)
        self.bn1 = nn.BatchNorm1d(128)
        self.conv2 = nn.Linear(128, 256)
        self.conv3 = nn.Linear(512, 512)
        self.bn2 = nn.BatchNorm1d(512)
        self.conv4 = nn.Linear(512, out_dim)

    def forward(self, neighborhood: torch.Tensor) -> torch.Tensor:
        B, G, k, _ = neighborhood.shape
        x = neighborhood.reshape(B * G * k, 3)
        f = self.conv2(F.relu(self.bn1(self.conv1(x))))
        f = f.view(B * G, k, 256)
        g = f.amax(dim=1)  # (BG, 256)
        w_g, w_f = self.conv3.weight[:, :256], self.conv3.weight[:, 256:]
        y = F.linear(f, w_f) + F.linear(g, w_g, self.conv3.bias).unsqueeze(1)  # (BG, k, 512)
        y = F.relu(self.bn2(y.view(B * G * k, 512)))
        y = self.conv4(y).view(B * G, k, self.out_dim).amax(dim=1)
        return y.view(B, G, self.out_dim)


class InferenceMiniPointNet(MiniPointNet):
    """:class:`MiniPointNet` for inference (``models.inference``), same parameters and state dict.

    In eval mode without autograd (``fast.active``) with the "folded_pointnet" path on
    (``fast.path_on``): bn1 and bn2 (running statistics) folded
    into conv1 and conv3 (bn2's fold moves the tokens by ~2e-6 and saves a pass over the
    (B·G·k, 512) activations), conv3 as one GEMM on the per-point half plus the per-group global
    half, conv4's bias added after the max (exact: rounding is monotonic); with bf16 weights,
    oneDNN packed products with the ReLUs fused. Otherwise :class:`MiniPointNet`'s computation.
    """

    def forward(self, neighborhood: torch.Tensor) -> torch.Tensor:
        if not (fast.active(self) and fast.path_on(self, "folded_pointnet")):
            return super().forward(neighborhood)
        B, G, k, _ = neighborhood.shape
        x = neighborhood.reshape(B * G * k, 3)
        if self.conv2.weight.dtype == torch.bfloat16:
            return self._forward_bf16(x, B, G, k)
        w1, b1, w3f, w3g, b3 = self._folded_fp32()
        f = self.conv2(F.linear(x, w1, b1).relu_()).view(B * G, k, 256)
        g = f.amax(dim=1)
        # (A batched GEMM against the expanded weight materialised a (BG, 256, 512) copy of it.)
        y = F.linear(f, w3f).add_(F.linear(g, w3g, b3).unsqueeze(1)).view(B * G * k, 512)
        y = y.relu_()
        y = (F.linear(y, self.conv4.weight).view(B * G, k, self.out_dim).amax(dim=1)
             + self.conv4.bias)
        return y.view(B, G, self.out_dim)

    def _fold_norms(self) -> tuple:
        """Fold the BatchNorms: the eval fast paths' weights.

        Returns (w1, b1, conv3's per-point and global halves, conv3's bias) with bn1 folded into
        conv1 and bn2 into conv3 (conv3's terms in float32).
        """
        w1, b1 = fold_bn(self.conv1, self.bn1)
        s2, t2 = bn_scale_shift(self.bn2)
        w3 = self.conv3.weight.float() * s2[:, None]
        return w1, b1, w3[:, 256:], w3[:, :256], self.conv3.bias.float() * s2 + t2

    def _folded_fp32(self) -> tuple:
        """:meth:`_fold_norms` with contiguous conv3 halves, cached on the module."""
        sources = tuple(t for m in (self.conv1, self.bn1, self.conv3, self.bn2)
                        for t in m.parameters(recurse=False)) + \
            (self.bn1.running_mean, self.bn1.running_var, self.bn2.running_mean,
             self.bn2.running_var)

        def build():
            w1, b1, w3f, w3g, b3 = self._fold_norms()
            return w1, b1, w3f.contiguous(), w3g.contiguous(), b3

        return fast.cached(self, "fp32", sources, build)

    def _forward_bf16(self, x: torch.Tensor, B: int, G: int, k: int) -> torch.Tensor:
        """Eval with bf16 weights (no autograd).

        Both BatchNorms folded (bn2 into both halves of conv3), oneDNN packed products with the
        ReLUs fused where they follow a product; conv1 in its own weight's dtype (float32 where
        ``cast_for_inference`` kept it so), autocast or not (``fast.run_linear``).
        """
        rows = B * G * k
        sources = tuple(t for m in (self.conv1, self.bn1, self.conv2, self.conv3, self.bn2,
                                    self.conv4)
                        for t in m.parameters(recurse=False)) + \
            (self.bn1.running_mean, self.bn1.running_var, self.bn2.running_mean,
             self.bn2.running_var)

        def build():
            dt = self.conv2.weight.dtype
            w1, b1, w3f, w3g, b3 = self._fold_norms()
            # conv1 reads the coordinates themselves: it stays in its own dtype (float32 where
            # cast_for_inference kept it so; bf16 rounds a 50 m-scaled offset by ~0.4 %).
            return {"c1": fast.prepack_linear(w1.to(self.conv1.weight.dtype), b1, rows),
                    "c2": fast.prepack_linear(self.conv2.weight, self.conv2.bias, rows),
                    "c3f": fast.prepack_linear(w3f.to(dt), None, rows),
                    "c3g": fast.prepack_linear(w3g.to(dt), b3, B * G),
                    "c4": fast.prepack_linear(self.conv4.weight, None, rows)}

        P = fast.cached(self, "bf16", sources, build)
        f = fast.run_linear(fast.run_linear(x, P["c1"], "relu"), P["c2"]).view(B * G, k, 256)
        y = fast.run_linear(f.reshape(rows, 256), P["c3f"]).view(B * G, k, 512)
        y = y.add_(fast.run_linear(f.amax(dim=1), P["c3g"]).unsqueeze(1)).relu_()
        y = fast.run_linear(y.view(rows, 512), P["c4"]).view(B * G, k, self.out_dim).amax(dim=1)
        return (y + self.conv4.bias.to(y.dtype)).view(B, G, self.out_dim)


# ============================================================================ transformer
class GPTBlock(nn.Module):
    """PointGPT block: x = ln_1(h + pos); x = x + attn(x); h = x + mlp(ln_2(x)).

    Note the attention residual is added to the *normalised* x (as the reference).
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.ln_1 = nn.LayerNorm(dim, eps=1e-5)
        self.attn = SelfAttention(dim, num_heads)
        self.ln_2 = nn.LayerNorm(dim, eps=1e-5)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, h: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        x = self.ln_1(h + pos)
        x = x + self.attn(x)
        return x + self.mlp(self.ln_2(x))


class InferenceGPTBlock(GPTBlock):
    """:class:`GPTBlock` for inference (``models.inference``), same parameters and state dict.

    In eval mode without autograd (``fast.active``) where the "fused_blocks" path is on
    (``fast.path_on``; before measurement: with bf16 weights only): packed products, bias and
    GELU fused. Otherwise :class:`GPTBlock`'s computation.
    """

    def forward(self, h: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        if not (fast.active(self) and fast.path_on(
                self, "fused_blocks", self.attn.in_proj_weight.dtype == torch.bfloat16)):
            return super().forward(h, pos)
        x = self.ln_1(h + pos)
        a, fc1, fc2 = self.attn, self.mlp[0], self.mlp[2]
        B, L, C = x.shape
        qkv = fast.linear(x, a, "in_proj", a.in_proj_weight, a.in_proj_bias)
        qkv = qkv.view(B, L, 3, a.num_heads, C // a.num_heads).permute(2, 0, 3, 1, 4)
        o = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2]).transpose(1, 2).reshape(B, L, C)
        x = x + fast.linear(o, a, "out_proj", a.out_proj.weight, a.out_proj.bias)
        hid = fast.linear(self.ln_2(x), self, "fc1_gelu", fc1.weight, fc1.bias, gelu=True)
        return x + fast.linear(hid, self, "fc2", fc2.weight, fc2.bias)


class PointEncoder(nn.Module):
    """PointGPT-style point-cloud encoder.

    Args:
        num_groups: G, number of FPS centres / groups.
        group_size: k, neighbours per group (any input with N ≥ k points is accepted).
        width: transformer width C (the reference's trans_dim); divisible by num_heads
            (and best by 6, else the position embedding leaves ``width % 6`` channels zero).
        depth: number of GPT blocks.
        num_heads: attention heads.
        mlp_ratio: GPT MLP hidden width / C.
        encoder_dims: mini-PointNet output width (None → width; if different, a Linear
            ``token_proj`` maps it to width — the reference always has them equal).
        pos_temperature: temperature of the sine position embedding (1.0 as the reference).

    ``forward(points)`` takes (B, N, 3) points already in model units (metric / 50 for
    ProjFusion; the caller divides) and returns ``(features (B, G, C), centers (B, G, 3))``,
    both in chain order; centres are FPS input points.
    """

    def __init__(
        self,
        num_groups: int = 128,
        group_size: int = 64,
        width: int = 384,
        depth: int = 6,
        num_heads: int = 6,
        mlp_ratio: float = 4.0,
        encoder_dims: Optional[int] = None,
        pos_temperature: float = 1.0,
    ):
        super().__init__()
        encoder_dims = width if encoder_dims is None else encoder_dims
        self.num_groups = num_groups
        self.group_size = group_size
        self.width = width
        self.num_heads = num_heads
        self.mini_pointnet = MiniPointNet(encoder_dims)
        self.token_proj = nn.Linear(encoder_dims, width) if encoder_dims != width else None
        self.pos_embed = SinePositionEmbedding(width, pos_temperature)
        self.blocks = nn.ModuleList(GPTBlock(width, num_heads, mlp_ratio) for _ in range(depth))
        self.ln_f = nn.LayerNorm(width, eps=1e-5)

    def group(self, points: torch.Tensor):
        """(neighborhood, centers, fps_idx, knn_idx, order); see :func:`group_points`."""
        return group_points(points, self.num_groups, self.group_size)

    def embed(self, neighborhood: torch.Tensor) -> torch.Tensor:
        """Group tokens (B, G, C) from neighbourhoods (B, G, k, 3)."""
        tokens = self.mini_pointnet(neighborhood)
        return tokens if self.token_proj is None else self.token_proj(tokens)

    def transform(self, tokens: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
        """GPT blocks with the centres' position embedding re-added each layer, then ln_f."""
        pos = self.pos_embed(centers)
        h = tokens
        for blk in self.blocks:
            h = blk(h, pos)
        return self.ln_f(h)

    def forward(self, points: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        neighborhood, centers, _, _, _ = self.group(points)
        return self.transform(self.embed(neighborhood), centers), centers


def pointgpt_tiny(**kwargs) -> PointEncoder:
    """Build the paper's PointGPT-tiny: G 128, k 64, width 384, depth 6, 6 heads."""
    cfg = {"num_groups": 128, "group_size": 64, "width": 384, "depth": 6, "num_heads": 6}
    cfg.update(kwargs)
    return PointEncoder(**cfg)


def point_encoder_cpu(num_groups: int = 64, group_size: int = 32, width: int = 128, depth: int = 2,
                      num_heads: int = 4, **kwargs) -> PointEncoder:
    """Build a small point encoder for CPU training.

    Width 128: the position embedding uses 126 channels, 42 per coordinate, and leaves the last 2
    zero.
    """
    return PointEncoder(num_groups=num_groups, group_size=group_size, width=width, depth=depth,
                        num_heads=num_heads, **kwargs)


# ============================================================================ conversion
_UNUSED_RE = re.compile(
    r"^(cls_token|cls_pos|sos_pos|norm\.(weight|bias)|blocks\.sos|blocks\.increase_dim\..*"
    r"|generator_blocks\..*)$"
)
_PN_MAP = {
    "encoder.first_conv.0": "mini_pointnet.conv1",
    "encoder.first_conv.1": "mini_pointnet.bn1",
    "encoder.first_conv.3": "mini_pointnet.conv2",
    "encoder.second_conv.0": "mini_pointnet.conv3",
    "encoder.second_conv.1": "mini_pointnet.bn2",
    "encoder.second_conv.3": "mini_pointnet.conv4",
}
_PN_RE = re.compile(r"^(encoder\.(?:first|second)_conv\.\d)\.(weight|bias|running_mean|running_var"
                    r"|num_batches_tracked)$")
_BLOCK_RE = re.compile(r"^blocks\.layers\.(\d+)\.(ln_1\.(?:weight|bias)|ln_2\.(?:weight|bias)"
                       r"|attn\.in_proj_weight|attn\.in_proj_bias|attn\.out_proj\.(?:weight|bias)"
                       r"|mlp\.[02]\.(?:weight|bias))$")
_LNF_RE = re.compile(r"^blocks\.ln_f\.(weight|bias)$")


def _map_reference_key(key: str) -> Optional[str]:
    m = _PN_RE.match(key)
    if m and m.group(1) in _PN_MAP:
        return f"{_PN_MAP[m.group(1)]}.{m.group(2)}"
    m = _BLOCK_RE.match(key)
    if m:
        return f"blocks.{m.group(1)}.{m.group(2)}"
    m = _LNF_RE.match(key)
    if m:
        return f"ln_f.{m.group(1)}"
    return None


def convert_reference_point_encoder_state_dict(
    sd: Mapping[str, torch.Tensor],
) -> Tuple[Dict[str, torch.Tensor], List[str]]:
    """Convert a reference PointGPT ``PointTransformer`` state dict to ours.

    Prefix ``encoder.fnet_3d.module.`` already stripped → (our :class:`PointEncoder` state dict,
    unused reference keys).

    Conv1d weights [C_out, C_in, 1] become Linear weights [C_out, C_in]; floating tensors become
    float32; ``num_batches_tracked`` stays int64. Keys that inference never uses (cls_token,
    cls_pos, sos_pos, norm.*, blocks.sos, blocks.increase_dim.*, generator_blocks.*) are
    returned in the second list; any other unknown key raises ``KeyError`` naming it.
    """
    ours: Dict[str, torch.Tensor] = {}
    unused: List[str] = []
    unknown: List[str] = []
    for key, value in sd.items():
        new = _map_reference_key(key)
        if new is None:
            (unused if _UNUSED_RE.match(key) else unknown).append(key)
            continue
        v = value.detach()
        if v.is_floating_point():
            v = v.to(torch.float32)
        if new.startswith("mini_pointnet.conv") and new.endswith(".weight"):
            if v.dim() != 3 or v.shape[-1] != 1:
                raise ValueError(f"{key}: expected a Conv1d kernel-1 weight, got {tuple(v.shape)}")
            v = v.squeeze(-1)
        ours[new] = v
    if unknown:
        raise KeyError("unrecognised point-encoder keys "
                       f"(strip '{REFERENCE_POINT_ENCODER_PREFIX}'?): {unknown[:10]}")
    return ours, unused


def infer_point_encoder_config(sd: Mapping[str, torch.Tensor], num_heads: Optional[int] = None,
                               num_groups: int = 128, group_size: int = 64) -> dict:
    """Infer PointEncoder constructor arguments from a reference (or converted) state dict.

    From the state dict's shapes: depth = number of ``blocks.layers.i`` (or ``blocks.i``); width
    from ``ln_f``; encoder_dims from the last mini-PointNet conv; mlp_ratio from the first MLP
    layer. Heads and the grouping sizes are not in the shapes: num_heads defaults to 6 for width
    384, else width // 64 (at least 1); num_groups / group_size default to the paper's 128 / 64.
    """
    converted = any(k.startswith("mini_pointnet.") for k in sd)
    if not converted:
        sd, _ = convert_reference_point_encoder_state_dict(sd)
    if "ln_f.weight" not in sd:
        raise KeyError("no ln_f weight (blocks.ln_f.weight) in the state dict")
    width = int(sd["ln_f.weight"].shape[0])
    layers = {int(m.group(1)) for k in sd for m in [re.match(r"^blocks\.(\d+)\.", k)] if m}
    depth = len(layers)
    if layers != set(range(depth)):
        raise ValueError(f"block indices are not contiguous: {sorted(layers)}")
    encoder_dims = int(sd["mini_pointnet.conv4.weight"].shape[0])
    mlp_ratio = float(sd["blocks.0.mlp.0.weight"].shape[0]) / width if depth else 4.0
    if num_heads is None:
        num_heads = 6 if width == 384 else max(1, width // 64)
    return {"num_groups": num_groups, "group_size": group_size, "width": width, "depth": depth,
            "num_heads": num_heads, "mlp_ratio": mlp_ratio, "encoder_dims": encoder_dims}
