"""The ProjFusion network: encoders once per frame, then extrinsic-dependent refinement steps.

State-dict names are an API (checkpoints and the reference converter depend on them):
``image_encoder.*`` (DINOv2 names), ``point_encoder.*``, ``rot_attention.*``/``tsl_attention.*``,
``rot_aggregation.*``/``tsl_aggregation.*``, ``rot_head.*``/``tsl_head.*`` (dual branch) or
``attention.*``/``aggregation.*``/``head.*`` (single branch).
"""
from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass, field
from typing import Iterator

import torch
from torch import nn

from .aggregation import Aggregation
from .cross_attention import ExtrinsicCrossAttention
from .fast import version_of
from .heads import MLPHead
from .image_encoder import build_image_encoder, normalize_image
from .point_encoder import PointEncoder
from .projection import CoordinateAlignment, HarmonicEmbedding, patch_grid_coordinates
from ..config import ModelConfig
from ..geometry import se3_exp


@dataclass
class EncoderCache:
    """Per-frame encoder outputs, reused by every refinement step and hypothesis.

    ``image_tokens`` (B, H_p·W_p, C_i); ``point_tokens`` (B, G, C_p); ``centers`` (B, G, 3) in
    point-encoder units (metres / point_scale); ``grid_hw`` the patch grid; ``image_hw`` the model
    image size the K passed to the steps belongs to.
    """

    image_tokens: torch.Tensor
    point_tokens: torch.Tensor
    centers: torch.Tensor
    grid_hw: tuple[int, int]
    image_hw: tuple[int, int]
    #: extrinsic-independent per-frame products of the step (the attention queries, the point
    #: part of the key projection), filled by ``ProjFusion.step`` in no-grad inference.
    derived: dict = field(default_factory=dict, repr=False, compare=False)

    def select(self, index: torch.Tensor) -> "EncoderCache":
        """Rows ``index`` of the batch (e.g. repeat a frame for several extrinsic hypotheses)."""
        return EncoderCache(self.image_tokens[index], self.point_tokens[index], self.centers[index],
                            self.grid_hw, self.image_hw,
                            {k: tuple(t[index] for t in v) if isinstance(v, tuple) else v[index]
                             for k, v in self.derived.items()})


class ProjFusion(nn.Module):
    """ProjFusion calibrator network.

    Args:
        config: a ``ModelConfig`` (see ``config/*.yaml``).
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        ic, pc, ac = config.image_encoder, config.point_encoder, config.attention
        self.image_encoder = build_image_encoder(embed_dim=ic.embed_dim, depth=ic.depth,
                                                 num_heads=ic.num_heads, mlp_ratio=ic.mlp_ratio,
                                                 patch_size=ic.patch_size, img_size=ic.img_size)
        # DINOv2's mask token (masked-image pre-training) is kept for the official key set but
        # never used here: frozen so that optimisers and DDP do not wait for its gradient.
        self.image_encoder.mask_token.requires_grad_(False)
        self.point_encoder = PointEncoder(num_groups=pc.num_groups, group_size=pc.group_size,
                                          width=pc.width, depth=pc.depth, num_heads=pc.num_heads,
                                          mlp_ratio=pc.mlp_ratio)
        al = config.alignment
        self.harmonic = HarmonicEmbedding(al.num_harmonics, config.harmonic_omega0)
        self.alignment = CoordinateAlignment(
            patch_size=ic.patch_size, margin=al.margin, point_scale=pc.point_scale,
            min_depth=al.min_depth, translation_scale_quirk=config.compat.translation_scale_quirk,
            mirror_behind_camera=config.compat.mirror_behind_camera,
            index_grid=config.compat.index_grid)
        query_dim = ic.embed_dim + self.harmonic.out_dim
        key_dim = pc.width + self.harmonic.out_dim
        branches = ("rot", "tsl") if ac.dual_branch else ("",)
        out_dim = 3 if ac.dual_branch else 6
        self.branches = branches
        for b in branches:
            prefix = f"{b}_" if b else ""
            attention = ExtrinsicCrossAttention(query_dim, key_dim, ac.num_heads, ac.head_dim)
            aggregation = Aggregation(attention.out_dim, config.aggregation.planes,
                                      tuple(config.aggregation.pool))
            self.add_module(prefix + "attention", attention)
            self.add_module(prefix + "aggregation", aggregation)
            self.add_module(prefix + "head",
                            MLPHead(aggregation.out_dim, tuple(config.head.hidden), out_dim))
        self._grid_embedding: dict = {}

    # ------------------------------------------------------------------ encoders (once a frame)
    def encode(self, images: torch.Tensor, points: torch.Tensor,
               point_encoder_fp32: bool = False,
               image_index: torch.Tensor | None = None) -> EncoderCache:
        """Encode images and points into an :class:`EncoderCache`.

        images (F, 3, H, W) ImageNet-normalised at the model size; points (B, N, 3) metres.

        ``point_encoder_fp32``: run the point encoder in float32 even under autocast.
        ``image_index`` (B,) long: the image of each point set (an image shared by several is
        encoded once); default ``None``: F = B, one each.
        """
        H, W = images.shape[-2:]
        image_tokens = self.image_encoder(images)
        if image_index is not None:
            image_tokens = image_tokens[image_index]
        fp32 = (torch.autocast(points.device.type, enabled=False) if point_encoder_fp32
                else nullcontext())
        with fp32:
            point_tokens, centers = self.point_encoder(
                points.float() / self.config.point_encoder.point_scale)
        return EncoderCache(image_tokens, point_tokens, centers,
                            self.image_encoder.patch_grid(H, W), (H, W))

    def encode_uint8(self, images_uint8: torch.Tensor, points: torch.Tensor,
                     point_encoder_fp32: bool = False,
                     image_index: torch.Tensor | None = None) -> EncoderCache:
        """Encode uint8 images and points into an :class:`EncoderCache`.

        images (F, H, W, 3) uint8 RGB at the model size; points (B, N, 3) metres;
        ``image_index`` as in :meth:`encode`.
        """
        return self.encode(normalize_image(images_uint8), points, point_encoder_fp32,
                           image_index)

    # ------------------------------------------------------------------ one refinement step
    def grid_embedding(self, grid_hw: tuple[int, int], like: torch.Tensor) -> torch.Tensor:
        key = (grid_hw, like.device, like.dtype)
        emb = self._grid_embedding.get(key)
        if emb is None:
            emb = self.harmonic(patch_grid_coordinates(grid_hw, like.device, like.dtype))
            self._grid_embedding[key] = emb
        return emb

    def _frame_terms(self, cache: EncoderCache, prefix: str, attention) -> tuple:
        """Return (q, point part of kv) of one branch.

        They do not depend on the extrinsic, so in no-grad inference they are computed once per
        frame and kept in ``cache.derived``.
        """
        reuse = not torch.is_grad_enabled()
        if reuse:
            w = attention.q_proj.weight
            key = (prefix, w.data_ptr(), version_of(w), w.dtype,
                   torch.is_autocast_enabled(w.device.type))
            hit = cache.derived.get(key)
            if hit is not None:
                return hit
        b = cache.image_tokens.shape[0]
        harm_2d = self.grid_embedding(cache.grid_hw, cache.image_tokens)
        queries = torch.cat([cache.image_tokens, harm_2d.expand(b, -1, -1)], dim=-1)
        terms = (attention.project_queries(queries),
                 attention.project_point_keys(cache.point_tokens))
        if reuse:
            for k in [k for k in cache.derived if k[0] == prefix]:
                del cache.derived[k]
            cache.derived[key] = terms
        return terms

    def step(self, cache: EncoderCache, T_cl: torch.Tensor, K: torch.Tensor,
             return_intermediates: bool = False):
        """Predict ξ = [ω (rad), v (m)] (B, 6) for extrinsics ``T_cl`` (B, 4, 4).

        ``K`` (B, 3, 3) is the camera matrix of the model-size image. Only the keys' harmonic
        embedding depends on ``T_cl``; the queries and the point-token part of the key
        projection are computed once per ``cache`` (in no-grad mode) and reused by later steps.
        """
        proj = self.alignment.project(cache.centers, T_cl, K, cache.grid_hw, cache.image_hw)
        harm_3d = self.harmonic(proj["uv"])
        outputs, inter = [], {}
        if return_intermediates:
            harm_2d = self.grid_embedding(cache.grid_hw, cache.image_tokens)
            b = cache.image_tokens.shape[0]
            inter = {"proj": proj, "harmonic_3d": harm_3d, "harmonic_2d": harm_2d,
                     "queries": torch.cat([cache.image_tokens, harm_2d.expand(b, -1, -1)], dim=-1),
                     "keys": torch.cat([cache.point_tokens, harm_3d.to(cache.point_tokens.dtype)],
                                       dim=-1)}
        for br in self.branches:
            prefix = f"{br}_" if br else ""
            attention = getattr(self, prefix + "attention")
            q, point_kv = self._frame_terms(cache, prefix, attention)
            attended = attention(q, point_kv, embedding=harm_3d)
            aggregated = getattr(self, prefix + "aggregation")(attended, cache.grid_hw)
            outputs.append(getattr(self, prefix + "head")(aggregated))
            if return_intermediates:
                inter[prefix + "attention"] = attended
                inter[prefix + "aggregation"] = aggregated
        xi = torch.cat(outputs, dim=-1)
        return (xi, inter) if return_intermediates else xi

    def iterate(self, cache: EncoderCache, T_init: torch.Tensor, K: torch.Tensor,
                steps: int = 3) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        """Yield ``(T, ξ)`` after each of ``steps`` updates ``T ← exp(ξ)·T`` (the refinement).

        ``ξ`` (B, 6) is the step's update in T's dtype; ``T`` (B, 4, 4) the extrinsic after it,
        composed in T's dtype with autocast off.
        The one refinement loop: :meth:`refine`, the calibrator and training validation use it.
        """
        T = T_init
        for _ in range(steps):
            xi = self.step(cache, T, K).to(T.dtype)
            # The update in T's dtype even under reduced-precision autocast: a bfloat16 product
            # rounds T's translation by ~1 mm and its rotation entries by ~0.2°.
            with torch.autocast(device_type=T.device.type, enabled=False):
                T = se3_exp(xi) @ T
            yield T, xi

    def refine(self, cache: EncoderCache, T_init: torch.Tensor, K: torch.Tensor,
               steps: int = 3) -> list[torch.Tensor]:
        """Apply ``steps`` updates ``T ← exp(ξ)·T``; returns the extrinsic after each step."""
        return [T for T, _ in self.iterate(cache, T_init, K, steps)]

    def forward(self, images: torch.Tensor, points: torch.Tensor, K: torch.Tensor,
                T_init: torch.Tensor) -> torch.Tensor:
        """Single-step training forward for normalised images, metric points, K (B, 3, 3).

        ``T_init`` (B, 4, 4) → ξ (B, 6); or (B, P, 4, 4) → ξ (B, P, 6): P hypotheses per frame
        share one encoder pass.
        """
        cache = self.encode(images, points)
        if T_init.dim() == 3:
            return self.step(cache, T_init, K)
        b, p = T_init.shape[:2]
        index = torch.arange(b, device=T_init.device).repeat_interleave(p)
        xi = self.step(cache.select(index), T_init.reshape(b * p, 4, 4), K[index])
        return xi.view(b, p, -1)

    def parameter_counts(self) -> dict[str, int]:
        """Parameter counts of the encoders, the extrinsic-dependent part and the whole model."""
        def count(m: nn.Module) -> int:
            return sum(p.numel() for p in m.parameters())
        image, point, total = count(self.image_encoder), count(self.point_encoder), count(self)
        return {"image_encoder": image, "point_encoder": point, "refinement": total - image - point,
                "total": total,
                "trainable": sum(p.numel() for p in self.parameters() if p.requires_grad)}
