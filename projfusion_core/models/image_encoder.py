"""Image encoder: a DINOv2-style Vision Transformer that returns patch tokens.

The module's ``state_dict`` uses exactly the key names and shapes of the official
``dinov2_vits14_pretrain.pth`` (``cls_token``, ``pos_embed``, ``mask_token``,
``patch_embed.proj.*``, ``blocks.{i}.{norm1, attn.qkv, attn.proj, ls1.gamma, norm2, mlp.fc1,
mlp.fc2, ls2.gamma}``, ``norm.*``), so that file loads with ``strict=True``.

Numerics follow ``../shared/fixtures/README.md`` section 1: pre-norm blocks, LayerNorm eps 1e-6,
exact GELU, softmax scale 1/sqrt(head_dim), and a position embedding that is bicubically
resized from its stored square grid with the explicit scale factors ``(h + 0.1) / 37`` and
``(w + 0.1) / 37`` (DINOv2's ``interpolate_offset``).

Inputs of :meth:`DinoVisionTransformer.forward` are ImageNet-normalised images; use
:func:`normalize_image` / :class:`ImageNormalizer` / :meth:`DinoVisionTransformer.preprocess`
to go from uint8 (or [0, 1] float) images to that.

The generic layers the blocks are made of (:class:`~.layers.PatchEmbed`,
:class:`~.layers.Attention`, :class:`~.layers.Mlp`, :class:`~.layers.LayerScale`) are in
``layers/``; the DINOv2 block (:class:`Block`, :class:`InferenceBlock`) and the ViT are here.
"""

from __future__ import annotations

import re
from typing import Dict, Mapping, Optional, Tuple

import torch
from torch import nn
import torch.nn.functional as F

from . import fast
from .layers import Attention, LayerScale, Mlp, PatchEmbed

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "normalize_image",
    "ImageNormalizer",
    "Block",
    "DinoVisionTransformer",
    "build_image_encoder",
    "vit_small",
    "vit_tiny_cpu",
    "convert_reference_image_encoder_state_dict",
    "REFERENCE_IMAGE_ENCODER_PREFIX",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

#: Prefix of the image encoder's keys inside a reference ProjFusion checkpoint.
REFERENCE_IMAGE_ENCODER_PREFIX = "encoder.fnet_2d.module._net."

_LN_EPS = 1e-6


def normalize_image(images: torch.Tensor, channels_last: Optional[bool] = None) -> torch.Tensor:
    """Convert images to the ImageNet-normalised (B, 3, H, W) float32 tensor the ViT expects.

    ``images`` is uint8 with values 0..255, or floating with values in [0, 1]; 3-D (one image)
    or 4-D (a batch). ``channels_last`` says whether the channel axis is last (H, W, 3); when
    None it defaults to True for uint8 input and False for floating input. The result is
    ``(x / 255 - mean) / std`` (uint8) or ``(x - mean) / std`` (float) per channel, i.e.
    torchvision's ToTensor followed by Normalize.
    """
    if images.dim() not in (3, 4):
        raise ValueError(f"expected a 3-D or 4-D image tensor, got shape {tuple(images.shape)}")
    is_uint8 = images.dtype == torch.uint8
    if not is_uint8 and not images.is_floating_point():
        raise TypeError(f"images must be uint8 or floating, got {images.dtype}")
    if channels_last is None:
        channels_last = is_uint8
    x = images if images.dim() == 4 else images.unsqueeze(0)
    if channels_last:
        x = x.permute(0, 3, 1, 2)
    if x.shape[1] != 3:
        raise ValueError(f"expected 3 channels, got image tensor of shape {tuple(images.shape)}")
    if is_uint8:
        x = x.to(torch.float32).div(255)
    else:
        x = x.to(torch.float32)
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32, device=x.device).view(1, 3, 1, 1)
    return x.sub(mean).div(std).contiguous()


class ImageNormalizer(nn.Module):
    """Module form of :func:`normalize_image` (no parameters, no state-dict entries)."""

    def __init__(self, channels_last: Optional[bool] = None):
        super().__init__()
        self.channels_last = channels_last

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return normalize_image(images, self.channels_last)


class Block(nn.Module):
    """Pre-norm transformer block: x += ls1(attn(norm1(x))); x += ls2(mlp(norm2(x)))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, init_values: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=_LN_EPS)
        self.attn = Attention(dim, num_heads)
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=_LN_EPS)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class InferenceBlock(Block):
    """:class:`Block` for inference (``models.inference``), same parameters and state dict.

    In eval mode without autograd (``fast.active``) where the "fused_blocks" path is on
    (``fast.path_on``; before measurement: with bf16 weights only): the LayerScales folded into
    attn.proj / mlp.fc2, the bias and the GELU fused into oneDNN's packed products
    (``fast.linear``). Otherwise :class:`Block`'s computation.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (fast.active(self) and fast.path_on(
                self, "fused_blocks", self.attn.qkv.weight.dtype == torch.bfloat16)):
            return super().forward(x)
        a, m = self.attn, self.mlp
        B, N, C = x.shape
        qkv = fast.linear(self.norm1(x), a, "qkv", a.qkv.weight, a.qkv.bias)
        qkv = qkv.view(B, N, 3, a.num_heads, C // a.num_heads).permute(2, 0, 3, 1, 4)
        o = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2]).transpose(1, 2).reshape(B, N, C)
        x = x + fast.linear(o, a, "proj_ls", a.proj.weight, a.proj.bias, scale=self.ls1.gamma)
        h = fast.linear(self.norm2(x), m, "fc1_gelu", m.fc1.weight, m.fc1.bias, gelu=True)
        return x + fast.linear(h, m, "fc2_ls", m.fc2.weight, m.fc2.bias, scale=self.ls2.gamma)


class DinoVisionTransformer(nn.Module):
    """DINOv2 Vision Transformer (no register tokens, flat block list) returning patch tokens.

    Args:
        img_size: training image size; the stored position grid is ``img_size // patch_size``
            squared (518 / 14 → 37×37 → ``pos_embed`` of shape [1, 1 + 37², C]).
        patch_size: patch side in pixels (14).
        embed_dim: token width C.
        depth: number of transformer blocks.
        num_heads: attention heads (C must be divisible by it).
        mlp_ratio: MLP hidden width / C (4).
        init_values: initial LayerScale gamma (1.0 for the official DINOv2 models).
        interpolate_offset: added to the target grid size when forming the bicubic scale
            factors of the position-embedding resize (0.1, as DINOv2).
        interpolate_antialias: antialiasing in that resize (False, as DINOv2).
        in_chans: input channels (3).

    ``forward(x)`` takes an ImageNet-normalised (B, 3, H, W) float tensor with H and W multiples
    of ``patch_size`` and returns the patch tokens after the final LayerNorm, (B, h·w, C), in
    row-major grid order, with ``(h, w) = patch_grid(H, W)``. ``preprocess`` maps raw images
    to the normalised input. In eval mode the resized position embedding is cached per grid
    size; the cache is dropped by ``train()``, ``load_state_dict`` and any in-place change of
    ``pos_embed``.
    """

    def __init__(
        self,
        img_size: int = 518,
        patch_size: int = 14,
        embed_dim: int = 384,
        depth: int = 12,
        num_heads: int = 6,
        mlp_ratio: float = 4.0,
        init_values: float = 1.0,
        interpolate_offset: float = 0.1,
        interpolate_antialias: bool = False,
        in_chans: int = 3,
    ):
        super().__init__()
        self.img_size = img_size
        self.patch_size = patch_size
        self.embed_dim = embed_dim
        self.num_heads = num_heads
        self.interpolate_offset = interpolate_offset
        self.interpolate_antialias = interpolate_antialias
        self.pos_grid = img_size // patch_size

        self.patch_embed = PatchEmbed(patch_size, in_chans, embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + self.pos_grid ** 2, embed_dim))
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))  # unused; kept for the key set
        self.blocks = nn.ModuleList(
            Block(embed_dim, num_heads, mlp_ratio, init_values) for _ in range(depth)
        )
        self.norm = nn.LayerNorm(embed_dim, eps=_LN_EPS)

        self._pos_cache: Dict[tuple, torch.Tensor] = {}
        self.register_load_state_dict_post_hook(lambda module, keys: module._pos_cache.clear())
        self.reset_parameters()

    # ------------------------------------------------------------------ setup
    def reset_parameters(self) -> None:
        """Random initialisation (truncated normal 0.02 for weights and pos_embed, cls 1e-6)."""
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        nn.init.zeros_(self.mask_token)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        self._pos_cache.clear()

    def train(self, mode: bool = True):
        self._pos_cache.clear()
        return super().train(mode)

    # ------------------------------------------------------------------ geometry
    def patch_grid(self, H: int, W: int) -> Tuple[int, int]:
        """Patch-grid size (h, w) for an H×W input (both must be multiples of the patch)."""
        p = self.patch_size
        if H % p or W % p:
            raise ValueError(f"image size {H}x{W} is not a multiple of the patch size {p}")
        return H // p, W // p

    def interpolate_pos_encoding(self, h: int, w: int) -> torch.Tensor:
        """Position embedding for an h×w patch grid: (1, 1 + h·w, C) = [class | grid]."""
        use_cache = not self.training and not (
            torch.is_grad_enabled() and self.pos_embed.requires_grad
        )
        key = (h, w, fast.version_of(self.pos_embed), self.pos_embed.data_ptr(),
               self.pos_embed.dtype, self.pos_embed.device, torch.is_inference_mode_enabled())
        if use_cache:
            cached = self._pos_cache.get(key)
            if cached is not None:
                return cached
        pos = self._compute_pos_encoding(h, w)
        if use_cache:
            # Keep only entries of the current parameter version.
            for k in [k for k in self._pos_cache if k[2:4] != key[2:4]]:
                del self._pos_cache[k]
            self._pos_cache[key] = pos
        return pos

    def _compute_pos_encoding(self, h: int, w: int) -> torch.Tensor:
        M = self.pos_grid
        if h == M and w == M:
            return self.pos_embed  # DINOv2 does not resample at the native grid
        cls_pos = self.pos_embed[:, :1]
        grid = self.pos_embed[:, 1:].reshape(1, M, M, -1).permute(0, 3, 1, 2)
        sh = (h + self.interpolate_offset) / M
        sw = (w + self.interpolate_offset) / M
        grid = F.interpolate(
            grid.float(), scale_factor=(sh, sw), mode="bicubic",
            align_corners=False, antialias=self.interpolate_antialias,
        )
        if grid.shape[-2:] != (h, w):
            raise RuntimeError(f"position grid resized to {tuple(grid.shape[-2:])}, "
                               f"expected {(h, w)}")
        grid = grid.to(self.pos_embed.dtype).permute(0, 2, 3, 1).reshape(1, h * w, -1)
        return torch.cat([cls_pos, grid], dim=1)

    # ------------------------------------------------------------------ forward
    @staticmethod
    def preprocess(images: torch.Tensor, channels_last: Optional[bool] = None) -> torch.Tensor:
        """Raw images → normalised model input; see :func:`normalize_image`."""
        return normalize_image(images, channels_last)

    def prepare_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """Patch-embed, prepend the class token, add the position embedding: (B, 1 + h·w, C)."""
        h, w = self.patch_grid(*x.shape[-2:])
        tokens = self.patch_embed(x)
        cls = self.cls_token.expand(tokens.shape[0], -1, -1)
        return torch.cat([cls, tokens], dim=1) + self.interpolate_pos_encoding(h, w)

    def forward_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """All tokens [class | patches] after the final norm: (B, 1 + h·w, C)."""
        t = self.prepare_tokens(x)
        for blk in self.blocks:
            t = blk(t)
        return self.norm(t)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_tokens(x)[:, 1:]


def build_image_encoder(
    embed_dim: int,
    depth: int,
    num_heads: int,
    mlp_ratio: float = 4.0,
    patch_size: int = 14,
    img_size: int = 518,
    **kwargs,
) -> DinoVisionTransformer:
    """Build an image encoder (generic factory).

    DINOv2's interpolation arguments are the defaults.
    """
    return DinoVisionTransformer(
        img_size=img_size, patch_size=patch_size, embed_dim=embed_dim, depth=depth,
        num_heads=num_heads, mlp_ratio=mlp_ratio, **kwargs,
    )


def vit_small(**kwargs) -> DinoVisionTransformer:
    """ViT-S/14 with the official ``dinov2_vits14`` arguments (384 wide, 12 blocks, 6 heads)."""
    return build_image_encoder(384, 12, 6, **kwargs)


def vit_tiny_cpu(embed_dim: int = 128, depth: int = 4, num_heads: int = 4,
                 **kwargs) -> DinoVisionTransformer:
    """Build a small ViT/14 for CPU training (same class, 37×37 stored position grid)."""
    return build_image_encoder(embed_dim, depth, num_heads, **kwargs)


_IMAGE_KEY_RE = re.compile(
    r"^(cls_token|pos_embed|mask_token|patch_embed\.proj\.(weight|bias)|norm\.(weight|bias)"
    r"|blocks\.\d+\.(norm1\.(weight|bias)|attn\.qkv\.(weight|bias)|attn\.proj\.(weight|bias)"
    r"|ls1\.gamma|norm2\.(weight|bias)|mlp\.fc1\.(weight|bias)|mlp\.fc2\.(weight|bias)"
    r"|ls2\.gamma))$"
)


def convert_reference_image_encoder_state_dict(
    sd: Mapping[str, torch.Tensor], model: Optional[nn.Module] = None
) -> Dict[str, torch.Tensor]:
    """Validate a DINOv2 state dict (official names, prefix already stripped) → float32 copy.

    Names are kept as they are (our module uses DINOv2's names). Raises ``KeyError`` naming any
    key that is not a DINOv2 ViT key (e.g. a prefix that was not stripped, register tokens,
    chunked blocks). If ``model`` is given, the key set and every shape must also match it
    (``ValueError`` lists the differences).
    """
    bad = [k for k in sd if not _IMAGE_KEY_RE.match(k)]
    if bad:
        raise KeyError(f"not DINOv2 ViT keys (strip '{REFERENCE_IMAGE_ENCODER_PREFIX}'?): "
                       f"{bad[:10]}")
    out: Dict[str, torch.Tensor] = {}
    for k, v in sd.items():
        if not torch.is_tensor(v) or not v.is_floating_point():
            raise ValueError(f"{k}: expected a floating tensor, got {type(v).__name__}"
                             f"{'' if not torch.is_tensor(v) else ' ' + str(v.dtype)}")
        out[k] = v.detach().to(torch.float32)
    if model is not None:
        ref = model.state_dict()
        missing = sorted(set(ref) - set(out))
        unexpected = sorted(set(out) - set(ref))
        shapes = [f"{k}: {tuple(out[k].shape)} vs model {tuple(ref[k].shape)}"
                  for k in ref if k in out and out[k].shape != ref[k].shape]
        if missing or unexpected or shapes:
            raise ValueError(f"image encoder state dict mismatch: missing={missing[:10]} "
                             f"unexpected={unexpected[:10]} shapes={shapes[:10]}")
    return out
