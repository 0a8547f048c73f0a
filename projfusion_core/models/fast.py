"""Inference-only fast paths: folded / pre-packed weights cached on the modules, with fallbacks.

Used only in eval mode with autograd off (``torch.inference_mode`` or ``torch.no_grad``), so
training and anything that needs gradients run the plain modules. Cached tensors live in a
module-level weak dictionary keyed by the module (never in the state dict, never copied by
``copy.deepcopy`` or pickled with the module) and are rebuilt whenever a source parameter
changes (its storage or version counter) or its dtype does.

On x86 CPUs with oneDNN, linear layers use oneDNN's pre-packed weights with the bias (and for
MLPs the exact GELU) fused into the matrix product — ``torch.ops.mkldnn._linear_pointwise``,
the kernels that ``torch.compile`` emits for CPU. Where that operator is missing or refuses the
arguments, the same arithmetic runs through ``F.linear`` / ``F.gelu``. Set ``ENABLED = False``
(or the environment variable ``PROJFUSION_FAST=0``) to run the plain module code everywhere;
``PROJFUSION_WINOGRAD_MAX_TILES=0`` turns off only the Winograd convolutions.

Each alternative kernel path (:data:`PATH_KINDS`) is a choice per module (:func:`path_on`,
:func:`set_path`): ``fast_paths.choose_fast_paths`` times each with and without it on the
configuration in use and keeps it only where it measured faster (``Calibrator`` does so at
start); a module nobody chose for takes :func:`default_on`, the choice before measurement.
"""
from __future__ import annotations

import os
from typing import Callable
import weakref

import torch
from torch import nn
import torch.nn.functional as F

ENABLED = os.environ.get("PROJFUSION_FAST", "1") != "0"
_MKLDNN: dict = {}
_CACHES: "weakref.WeakKeyDictionary[nn.Module, dict]" = weakref.WeakKeyDictionary()


#: the alternative kernel paths an inference module may take (on) or leave (off: the plain
#: computation of its base class, or for one convolution ``F.conv2d``):
#: "fused_blocks" the transformer blocks' products through :func:`linear` (bias and GELU fused,
#: LayerScale folded); "folded_pointnet" the mini-PointNet with its BatchNorms folded;
#: "winograd" float32 wide 3×3 convolutions by Winograd F(2×2, 3×3); "onednn_conv" oneDNN's
#: pre-packed bf16 convolutions with the SiLU fused.
PATH_KINDS = ("fused_blocks", "folded_pointnet", "winograd", "onednn_conv")


def default_on(kind: str, reduced: bool) -> bool:
    """Return the choice of ``kind`` before any measurement (the fixed rule of earlier versions).

    ``reduced``: the module's weights are stored in a reduced precision. Only the fused blocks
    depend on it (they were used with bf16 weights only).
    """
    if kind not in PATH_KINDS:
        raise ValueError(f"unknown fast path {kind!r}; expected one of {PATH_KINDS}")
    return reduced if kind == "fused_blocks" else True


def path_on(module: nn.Module, kind: str, reduced: bool = False) -> bool:
    """Tell whether ``module`` takes the fast path ``kind`` (chosen, else :func:`default_on`)."""
    choice = module.__dict__.get("_fast_paths")
    if choice is not None and kind in choice:
        return choice[kind]
    return default_on(kind, reduced)


def set_path(module: nn.Module, kind: str, on: bool) -> None:
    """Choose whether ``module`` takes the fast path ``kind`` (kept on the module, not saved)."""
    if kind not in PATH_KINDS:
        raise ValueError(f"unknown fast path {kind!r}; expected one of {PATH_KINDS}")
    module.__dict__.setdefault("_fast_paths", {})[kind] = bool(on)


def active(module: nn.Module) -> bool:
    """Tell whether ``module`` may use its fast inference path."""
    return ENABLED and not module.training and not torch.is_grad_enabled()


def version_of(t: torch.Tensor) -> int:
    """Return the in-place modification counter of ``t``; -1 for inference tensors.

    They have none, so only ``load_state_dict``/``train()``/a new storage invalidates a cache
    for them.
    """
    try:
        return t._version
    except RuntimeError:  # inference tensors have no version counter
        return -1


def key_of(*tensors) -> tuple:
    return tuple((t.data_ptr(), version_of(t), t.dtype, t.device) if t is not None else None
                 for t in tensors)


def cached(module: nn.Module, name: str, sources: tuple, build: Callable[[], object]):
    """``build()`` cached on ``module`` under ``name`` until one of ``sources`` changes."""
    cache = _CACHES.setdefault(module, {})
    key = key_of(*sources)
    hit = cache.get(name)
    if hit is not None and hit[0] == key:
        return hit[1]
    value = build()
    cache[name] = (key, value)
    return value


def _run_dtype(weight: torch.Tensor, x: torch.Tensor) -> torch.dtype | None:
    """Return the dtype the product runs in, or None when the fused kernel must not be used.

    It must not be used when it would change what autocast would have done, or when the
    device/dtype is not supported.
    """
    if weight.device.type != "cpu" or x.device.type != "cpu":
        return None
    if torch.is_autocast_enabled("cpu"):
        dt = torch.get_autocast_dtype("cpu")
        return dt if weight.dtype == dt == torch.bfloat16 else None
    if weight.dtype == torch.float32 and x.dtype == torch.float32:
        return torch.float32
    if weight.dtype == torch.bfloat16 and x.dtype in (torch.bfloat16, torch.float32):
        return torch.bfloat16
    return None


def _mkldnn_ok(dtype: torch.dtype) -> bool:
    ok = _MKLDNN.get(dtype)
    if ok is None:
        try:
            ops = torch.ops.mkldnn
            ok = bool(torch.backends.mkldnn.is_available()) and hasattr(ops, "_linear_pointwise") \
                and hasattr(ops, "_reorder_linear_weight")
            if ok and dtype == torch.bfloat16:
                ok = bool(ops._is_mkldnn_bf16_supported())
        except Exception:  # noqa: BLE001 - any failure means: use the fallback
            ok = False
        _MKLDNN[dtype] = ok
    return ok


def linear(x: torch.Tensor, owner: nn.Module, name: str, weight: torch.Tensor,
           bias: torch.Tensor | None, gelu: bool = False,
           scale: torch.Tensor | None = None) -> torch.Tensor:
    """Compute ``[gelu](x @ W'.T + b')`` with ``W' = scale[:, None]·W`` and ``b' = scale·b``.

    A LayerScale folded into the layer; none when ``scale`` is None. The packed/folded weights
    are cached on ``owner`` under ``name``.
    """
    def fold():
        if scale is None:
            return weight, bias
        s = scale.float()
        w = (weight.float() * s[:, None]).to(weight.dtype)
        return w, None if bias is None else (bias.float() * s).to(bias.dtype)

    dtype = _run_dtype(weight, x)

    def build():
        w, b = fold()
        packed = None
        if dtype is not None:
            w = w.to(dtype).contiguous()
            b = None if b is None else b.to(dtype).contiguous()
            # fp32: MKL's sgemm (F.linear) is as fast as oneDNN's packed product; only the
            # fused GELU gains. bf16: oneDNN's packed AMX product gains on every layer.
            if _mkldnn_ok(dtype) and (gelu or dtype == torch.bfloat16):
                try:
                    packed = torch.ops.mkldnn._reorder_linear_weight(
                        w, max(1, x.numel() // x.shape[-1]))
                except Exception:  # noqa: BLE001
                    packed = None
        return w, b, packed

    sources = (weight, bias, scale)
    slot = f"{name}:{dtype}"
    w, b, packed = cached(owner, slot, sources, build)
    if dtype is not None:
        x = x.to(dtype)
    if packed is not None:
        try:
            return torch.ops.mkldnn._linear_pointwise(x, packed, b, "gelu" if gelu else "none", [],
                                                      "none" if gelu else "")
        except Exception:  # noqa: BLE001 - this layer falls back for good
            _CACHES[owner][slot] = (key_of(*sources), (w, b, None))
    y = F.linear(x, w, b)
    return F.gelu(y) if gelu else y


def _conv_pack_ok() -> bool:
    ok = _MKLDNN.get("conv")
    if ok is None:
        try:
            ok = (_mkldnn_ok(torch.bfloat16) and hasattr(torch.ops.mkldnn, "_convolution_pointwise")
                  and hasattr(torch._C._nn, "mkldnn_reorder_conv2d_weight"))
        except Exception:  # noqa: BLE001
            ok = False
        _MKLDNN["conv"] = ok
    return ok


def pack_conv2d(weight: torch.Tensor, padding: int, input_shape) -> torch.Tensor | None:
    """Return oneDNN's pre-packed form of a bf16 conv weight (stride 1, no groups), or None."""
    if weight.dtype != torch.bfloat16 or weight.device.type != "cpu" or not _conv_pack_ok():
        return None
    try:
        return torch._C._nn.mkldnn_reorder_conv2d_weight(
            weight.contiguous(memory_format=torch.channels_last).to_mkldnn(), [padding] * 2,
            [1, 1], [1, 1], 1, list(input_shape))
    except Exception:  # noqa: BLE001
        return None


# Winograd F(2×2, 3×3): Y = Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A on 4×4 input tiles with stride 2.
_WINOGRAD_G = ((1.0, 0.0, 0.0), (0.5, 0.5, 0.5), (0.5, -0.5, 0.5), (0.0, 0.0, 1.0))
# Where it pays (CPU, fp32, 2 cores, (1, 384, 16, 32), 384 → 384): 6.5–7.8 ms direct, 4.3–5.0 ms
# Winograd (2.25× fewer multiplications; the tile transforms are memory-bound, so from ~8 frames
# on, or with few channels, the direct convolution is as fast or faster). CPU only (GPUs have
# cuDNN's own).
WINOGRAD_MIN_CHANNELS = 256
WINOGRAD_MAX_TILES = int(os.environ.get("PROJFUSION_WINOGRAD_MAX_TILES", "512"))  # 0: off


def winograd_weight(weight: torch.Tensor) -> torch.Tensor | None:
    """Return ``G g Gᵀ`` of a float32 3×3 conv weight (C_out, C_in, 3, 3) as (16, C_in, C_out).

    Tile position-major; computed in float64. None where :func:`conv2d` would not use it.
    """
    c_out, c_in = weight.shape[:2]
    if (weight.dtype != torch.float32 or weight.shape[2:] != (3, 3)
            or min(c_out, c_in) < WINOGRAD_MIN_CHANNELS):
        return None
    g = torch.tensor(_WINOGRAD_G, dtype=torch.float64, device=weight.device)
    u = (g @ weight.double() @ g.T).float()                       # (C_out, C_in, 4, 4)
    return u.permute(2, 3, 1, 0).reshape(16, c_in, c_out).contiguous()


def _input_transform(a: torch.Tensor, dim: int) -> tuple:
    """Compute Bᵀ d along ``dim`` of the 4-wide, stride-2 windows of ``a``.

    Returns 4 tensors, one per row of Bᵀ = [[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0],
    [0, 1, 0, -1]], window index along ``dim``.
    """
    n = a.shape[dim] - 3
    index = (slice(None),) * dim + (slice(0, None, 2),)
    d0, d1, d2, d3 = (a.narrow(dim, k, n)[index] for k in range(4))
    return d0 - d2, d1 + d2, d2 - d1, d1 - d3


def conv3x3_winograd(x: torch.Tensor, u: torch.Tensor, bias: torch.Tensor | None = None,
                     silu: bool = False) -> torch.Tensor:
    """Compute ``[silu](conv2d(x, g, bias, padding=1))`` by Winograd F(2×2, 3×3).

    For float32 ``x`` (B, C_in, H, W) with H, W even, ``u = winograd_weight(g)``; returns a
    channels-last (B, C_out, H, W) tensor. Equal to the direct convolution up to float32 rounding
    (~3e-6 of the output's magnitude at 384 channels).
    """
    b, c_in, h, w = x.shape
    th, tw = h // 2, w // 2
    xp = F.pad(x.permute(0, 2, 3, 1), (0, 0, 1, 1, 1, 1))        # (B, H+2, W+2, C_in)
    v = torch.stack([c for r in _input_transform(xp, 1) for c in _input_transform(r, 2)])
    m = torch.bmm(v.view(16, b * th * tw, c_in), u)               # (16, tiles, C_out)
    c_out = u.shape[2]
    m = m.view(4, 4, b, th, tw, c_out)
    out = torch.empty(b, th, 2, tw, 2, c_out, dtype=m.dtype, device=m.device)
    # Aᵀ = [[1, 1, 1, 0], [0, 1, -1, -1]] along the tile rows, then the tile columns.
    for i, r in enumerate((m[0] + m[1] + m[2], m[1] - m[2] - m[3])):
        torch.add(r[0] + r[1], r[2], out=out[:, :, i, :, 0])
        torch.sub(r[1] - r[2], r[3], out=out[:, :, i, :, 1])
    y = out.view(b, h, w, c_out)
    if bias is not None:
        y += bias
    if silu:
        F.silu(y, inplace=True)
    return y.permute(0, 3, 1, 2)


def conv2d(x: torch.Tensor, weight: torch.Tensor, packed: torch.Tensor | None,
           bias: torch.Tensor | None, padding: int, silu: bool = False,
           winograd: torch.Tensor | None = None) -> torch.Tensor:
    """Convolve ``x`` by ``weight`` (with an optional SiLU) on the fastest kernel available.

    Computes ``[silu](conv2d(x, weight, bias, padding))``; with ``packed`` (see
    :func:`pack_conv2d`) oneDNN's pre-packed kernel with the SiLU fused; with ``winograd`` (see
    :func:`winograd_weight`) Winograd F(2×2, 3×3) for float32 CPU inputs of at most
    ``WINOGRAD_MAX_TILES`` output tiles and even H, W; else ``F.conv2d``.
    """
    autocast = torch.is_autocast_enabled("cpu")
    bf16 = (torch.get_autocast_dtype("cpu") == torch.bfloat16 if autocast
            else x.dtype == torch.bfloat16)
    if (winograd is not None and not autocast and x.dtype == torch.float32 and padding == 1
            and x.device.type == "cpu"
            and x.shape[2] % 2 == 0 and x.shape[3] % 2 == 0
            and x.shape[0] * x.shape[2] * x.shape[3] // 4 <= WINOGRAD_MAX_TILES):
        return conv3x3_winograd(x, winograd, bias, silu)
    if packed is not None and bf16:
        try:
            return torch.ops.mkldnn._convolution_pointwise(
                x.to(torch.bfloat16), packed, bias, [padding] * 2, [1, 1], [1, 1], 1,
                "swish" if silu else "none", [], "")
        except Exception:  # noqa: BLE001
            pass
    y = F.conv2d(x, weight, bias, padding=padding)
    return F.silu(y) if silu else y


def prepack_linear(weight: torch.Tensor, bias: torch.Tensor | None, rows_hint: int) -> tuple:
    """(weight, bias, packed) for :func:`run_linear`: bf16 weights get oneDNN's packed form."""
    w = weight.contiguous()
    packed = None
    if w.dtype == torch.bfloat16 and w.device.type == "cpu" and _mkldnn_ok(torch.bfloat16):
        try:
            packed = torch.ops.mkldnn._reorder_linear_weight(w, max(1, int(rows_hint)))
        except Exception:  # noqa: BLE001
            packed = None
    return w, None if bias is None else bias.to(w.dtype).contiguous(), packed


def run_linear(x: torch.Tensor, prepacked: tuple, act: str = "none") -> torch.Tensor:
    """Compute ``act(x @ W.T + b)`` with a :func:`prepack_linear` triple.

    act is "none", "relu" or "gelu"; ``x`` is converted to the weight dtype and the product runs
    in it whether autocast is on or not (a float32 weight: a float32 product).
    """
    w, b, packed = prepacked
    x = x.to(w.dtype)
    if packed is not None:
        try:
            return torch.ops.mkldnn._linear_pointwise(x, packed, b, act, [],
                                                      "none" if act == "gelu" else "")
        except Exception:  # noqa: BLE001
            pass
    with torch.autocast(device_type=x.device.type, enabled=False):  # in the weight's dtype
        y = F.linear(x, w, b)
    return {"none": lambda t: t, "relu": F.relu, "gelu": F.gelu}[act](y)
