"""Extrinsic-aware, scale-free cross-attention.

Queries: image patches; keys/values: point groups.
"""
from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F


class ExtrinsicCrossAttention(nn.Module):
    """Multi-head cross-attention with RMS-normalised queries and keys and softmax scale 1.

    Args:
        query_dim: image token width + harmonic embedding width.
        key_dim: point token width + harmonic embedding width.
        num_heads, head_dim: heads × head_dim is the inner width and the output width.

    Only the query side is LayerNorm-ed. q and k are L2-normalised per head and multiplied by
    √head_dim and a learnable per-head gain (``q_gain``/``k_gain``, shape (heads, 1, head_dim)).
    No residual, no FFN.
    """

    def __init__(self, query_dim: int, key_dim: int, num_heads: int = 6,
                 head_dim: int = 64) -> None:
        super().__init__()
        inner = num_heads * head_dim
        self.num_heads = num_heads
        self.head_dim = head_dim
        self.query_norm = nn.LayerNorm(query_dim, eps=1e-5)
        self.q_proj = nn.Linear(query_dim, inner, bias=False)
        self.kv_proj = nn.Linear(key_dim, 2 * inner, bias=False)
        self.q_gain = nn.Parameter(torch.ones(num_heads, 1, head_dim))
        self.k_gain = nn.Parameter(torch.ones(num_heads, 1, head_dim))
        self.out_proj = nn.Linear(inner, inner, bias=False)

    @property
    def out_dim(self) -> int:
        return self.num_heads * self.head_dim

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        return x.view(b, n, self.num_heads, self.head_dim).transpose(1, 2)

    # The forward pass in three parts, so that a refinement loop can compute the parts that do
    # not depend on the extrinsic once per frame (see ``ProjFusion.step``).
    def project_queries(self, queries: torch.Tensor) -> torch.Tensor:
        """Normalised, gained queries (B, heads, Nq, head_dim); independent of the extrinsic."""
        q = self._heads(self.q_proj(self.query_norm(queries)))
        return self._rms(q, self.q_gain)

    def project_point_keys(self, point_tokens: torch.Tensor) -> torch.Tensor:
        """Project the point-token part of the key/value projection, (B, Nk, 2·inner).

        ``kv_proj(cat[point_tokens, e]) = project_point_keys(point_tokens) + (the embedding
        part)``, so the first term is computed once per frame.
        """
        return F.linear(point_tokens, self.kv_proj.weight[:, : point_tokens.shape[-1]])

    def keys_from_parts(self, point_kv: torch.Tensor, embedding: torch.Tensor):
        """(k, v) of the heads from the cached point part and the extrinsic-dependent embedding.

        The embedding part (a product with only 2·(2·n_h + 1) inputs) and everything after it
        run in float32 even under reduced-precision autocast: it carries the geometry.
        """
        c = point_kv.shape[-1] // 2
        w_e = self.kv_proj.weight[:, self.kv_proj.in_features - embedding.shape[-1]:]
        with torch.autocast(device_type=embedding.device.type, enabled=False):
            kv = point_kv.float() + F.linear(embedding.float(), w_e.float())
        k, v = self._heads(kv[..., :c]), self._heads(kv[..., c:])
        return self._rms(k, self.k_gain), v

    def attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """softmax(q·kᵀ)·v (scale 1) and the output projection → (B, Nq, heads·head_dim).

        The attention itself runs in float32 (logits reach ±head_dim·gain², where bfloat16
        would round them by a quarter); the output projection follows the autocast state.
        """
        with torch.autocast(device_type=q.device.type, enabled=False):
            out = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), scale=1.0)
        b, _, n, _ = out.shape
        return self.out_proj(out.transpose(1, 2).reshape(b, n, -1))

    def _rms(self, x: torch.Tensor, gain: torch.Tensor) -> torch.Tensor:
        with torch.autocast(device_type=x.device.type, enabled=False):
            return F.normalize(x.float(), dim=-1, eps=1e-12) * (self.head_dim ** 0.5 * gain.float())

    def forward(self, queries: torch.Tensor, keys: torch.Tensor,
                embedding: torch.Tensor | None = None) -> torch.Tensor:
        """Attend: queries (B, Nq, query_dim), keys (B, Nk, key_dim) → (B, Nq, heads·head_dim).

        With ``embedding`` (B, Nk, 2·(2·n_h + 1)) the call takes the per-frame parts instead:
        ``queries`` = :meth:`project_queries` of the queries, ``keys`` =
        :meth:`project_point_keys` of the point tokens, and ``embedding`` the keys' harmonic
        embedding, i.e. the key input is ``cat[point_tokens, embedding]``.
        """
        if embedding is not None:
            return self.attend(queries, *self.keys_from_parts(keys, embedding))
        q = self.project_queries(queries)
        k, v = self.kv_proj(keys).chunk(2, dim=-1)
        k, v = self._heads(k), self._heads(v)
        return self.attend(q, self._rms(k, self.k_gain), v)
