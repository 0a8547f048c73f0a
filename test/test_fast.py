"""Inference fast paths (``projfusion_core.models.fast``) against the plain arithmetic."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from projfusion_core.models import fast
from projfusion_core.models.aggregation import BasicBlock, InferenceBasicBlock
from projfusion_core.models.inference import inference_modules


def _direct_float64(x, w, b, silu):
    y = F.conv2d(x.double(), w.double(), b.double(), padding=1)
    return F.silu(y) if silu else y


@pytest.mark.parametrize("batch,h,w,silu", [(1, 16, 32, True), (3, 6, 10, False)])
def test_winograd_conv_equals_direct_convolution(batch, h, w, silu):
    g = torch.Generator().manual_seed(batch)
    x = torch.randn(batch, 256, h, w, generator=g)
    weight = torch.randn(260, 256, 3, 3, generator=g) * 0.03
    bias = torch.randn(260, generator=g)
    u = fast.winograd_weight(weight)
    assert u.shape == (16, 256, 260)
    with torch.inference_mode():
        got = fast.conv3x3_winograd(x, u, bias, silu)
    expected = _direct_float64(x, weight, bias, silu)
    assert got.shape == expected.shape and got.dtype == torch.float32
    scale = expected.abs().max().item()
    assert (got.double() - expected).abs().max().item() < 1e-5 * scale
    # the border rows/columns (zero padding) are included in that comparison; check one directly
    assert torch.allclose(got[:, :, 0, 0].double(), expected[:, :, 0, 0], atol=1e-5 * scale, rtol=0)


def test_winograd_weight_only_for_wide_float32_3x3():
    assert fast.winograd_weight(torch.zeros(384, 384, 3, 3)) is not None
    assert fast.winograd_weight(torch.zeros(96, 384, 3, 3)) is None         # too few channels
    assert fast.winograd_weight(torch.zeros(384, 384, 1, 1)) is None        # not 3×3
    assert fast.winograd_weight(torch.zeros(384, 384, 3, 3, dtype=torch.bfloat16)) is None


def test_conv2d_uses_winograd_only_where_it_applies(monkeypatch):
    torch.manual_seed(0)  # random weights / inputs: the same on every run, in any order
    calls = []
    real = fast.conv3x3_winograd
    monkeypatch.setattr(fast, "conv3x3_winograd",
                        lambda *a, **k: calls.append(a[0].shape) or real(*a, **k))
    weight = torch.randn(256, 256, 3, 3) * 0.03
    u = fast.winograd_weight(weight)
    with torch.inference_mode():
        fast.conv2d(torch.randn(1, 256, 16, 32), weight, None, None, 1, winograd=u)
        assert len(calls) == 1
        odd = torch.randn(1, 256, 15, 32)
        assert torch.equal(fast.conv2d(odd, weight, None, None, 1, winograd=u),
                           F.conv2d(odd, weight, padding=1))
        at_limit = torch.randn(1, 256, 2 * 16, 4 * fast.WINOGRAD_MAX_TILES // 32)
        assert at_limit.shape[2] * at_limit.shape[3] // 4 == fast.WINOGRAD_MAX_TILES
        fast.conv2d(at_limit, weight, None, None, 1, winograd=u)
        assert len(calls) == 2
        too_many_tiles = torch.randn(1, 256, 2 * 16 + 2, 4 * fast.WINOGRAD_MAX_TILES // 32)
        fast.conv2d(too_many_tiles, weight, None, None, 1, winograd=u)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            fast.conv2d(torch.randn(1, 256, 16, 32), weight, None, None, 1, winograd=u)
    assert len(calls) == 2


def test_basic_block_fast_path_matches_the_plain_modules(monkeypatch):
    """The inference block (folded BatchNorms, Winograd 3×3) computes what BasicBlock does."""
    calls = []
    real = fast.conv3x3_winograd
    monkeypatch.setattr(fast, "conv3x3_winograd", lambda *a, **k: calls.append(1) or real(*a, **k))
    monkeypatch.setattr(fast, "ENABLED", True)
    torch.manual_seed(0)
    block = BasicBlock(256, 256)
    for bn in (block.bn1, block.bn2, block.shortcut[1]):  # non-trivial running statistics
        bn.running_mean.uniform_(-0.2, 0.2)
        bn.running_var.uniform_(0.5, 2.0)
        bn.weight.data.uniform_(0.5, 1.5)
        bn.bias.data.uniform_(-0.1, 0.1)
    block.eval()
    fast_block = inference_modules(copy.deepcopy(block))
    assert type(fast_block) is InferenceBasicBlock
    x = torch.randn(1, 256, 16, 32).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        plain = block(x)
        assert not calls                 # the training module has one path: the plain one
        got = fast_block(x)
        assert len(calls) == 2  # conv1 and conv2 ran as Winograd; the 1×1 shortcut did not
    assert torch.allclose(got, plain, atol=1e-5 * plain.abs().max().item(), rtol=0)
    # with autograd on (or in training mode) the inference class computes as its base class
    with torch.enable_grad():
        same = torch.equal(fast_block(x).detach(), block(x).detach())
    assert same and len(calls) == 2


def test_inference_modules_swap_classes_and_keep_the_results():
    """inference_modules: every fast-path module of a network becomes its inference class.

    Same state dict; the network's output in eval/no-grad equals the plain modules' to float32
    rounding; the training classes have no inference branch left (their forward is the base one).
    """
    from projfusion_core.config import from_dict, ModelConfig
    from projfusion_core.models.inference import INFERENCE_CLASSES
    from projfusion_core.models.projfusion import ProjFusion
    cfg = from_dict(ModelConfig, {
        "name": "tiny_fast", "image_size": [56, 112],
        "image_encoder": {"embed_dim": 48, "depth": 2, "num_heads": 2},
        "point_encoder": {"num_points": 512, "num_groups": 16, "group_size": 16, "width": 48,
                          "depth": 1, "num_heads": 2},
        "attention": {"num_heads": 2, "head_dim": 16}, "aggregation": {"planes": 8},
        "head": {"hidden": [32, 32]}}, "model")
    torch.manual_seed(1)
    plain = ProjFusion(cfg).eval()
    for m in plain.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
    fast_model = inference_modules(copy.deepcopy(plain))
    swapped = [type(m) for m in fast_model.modules() if type(m) in INFERENCE_CLASSES.values()]
    expected = [INFERENCE_CLASSES[type(m)] for m in plain.modules()
                if type(m) in INFERENCE_CLASSES]
    assert swapped == expected and len(swapped) >= 5
    assert fast_model.state_dict().keys() == plain.state_dict().keys()
    rng = np.random.default_rng(0)
    img = torch.from_numpy(rng.integers(0, 255, (1, 56, 112, 3), dtype=np.uint8))
    pts = torch.from_numpy((rng.normal(size=(1, 512, 3)) * 3 + [12, 0, 0]).astype(np.float32))
    K = torch.tensor([[[60.0, 0, 56], [0, 60, 28], [0, 0, 1]]])
    T = torch.tensor([[[0.0, -1, 0, 0], [0, 0, -1, -0.08], [1, 0, 0, -0.27], [0, 0, 0, 1]]])
    with torch.inference_mode():
        xi_plain = plain.step(plain.encode_uint8(img, pts), T, K)
        xi_fast = fast_model.step(fast_model.encode_uint8(img, pts), T, K)
    torch.testing.assert_close(xi_fast, xi_plain, atol=1e-5, rtol=1e-4)
