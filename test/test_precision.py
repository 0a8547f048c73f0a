"""``precision: auto``: bf16 only where bfloat16 is native and measured faster, else fp32."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from projfusion_core import hardware
from projfusion_core.hardware import resolve_precision


def _cpu(monkeypatch, flags, speedup=None):
    monkeypatch.setattr(hardware, "_cpu_flags", lambda: frozenset(flags))

    def measured():
        if speedup is None:
            raise AssertionError("no measurement expected without native bf16")
        return speedup

    monkeypatch.setattr(hardware, "bf16_matmul_speedup", measured)


def test_a_cpu_without_native_bf16_runs_fp32_without_measuring(monkeypatch):
    _cpu(monkeypatch, {"avx2", "avx512f", "fma"})
    precision, why = resolve_precision("auto", "cpu")
    assert precision == "fp32" and "neither AMX nor AVX512-BF16" in why


@pytest.mark.parametrize("flags, native", [({"amx_bf16", "amx_tile", "avx512f"}, "AMX"),
                                           ({"avx512_bf16", "avx512f"}, "AVX512-BF16")])
def test_native_bf16_is_taken_only_when_measured_faster(monkeypatch, flags, native):
    _cpu(monkeypatch, flags, speedup=2.6)
    precision, why = resolve_precision("auto", "cpu")
    assert precision == "bf16" and native in why and "2.6x" in why
    _cpu(monkeypatch, flags, speedup=1.1)  # flags, but no gain: never the slower choice
    precision, why = resolve_precision("auto", "cpu")
    assert precision == "fp32" and "only 1.10x" in why


@pytest.mark.parametrize("capability, expected", [((8, 0), "bf16"), ((9, 0), "bf16"),
                                                  ((7, 5), "fp32")])
def test_cuda_takes_bf16_from_compute_capability_8(monkeypatch, capability, expected):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: capability)
    precision, why = resolve_precision("auto", "cuda")
    assert precision == expected and f"{capability[0]}.{capability[1]}" in why


def test_a_configured_precision_is_kept():
    assert resolve_precision("bf16-all", "cpu") == ("bf16-all", "as configured")


def test_the_speedup_measurement_is_a_ratio_of_real_timings():
    ratio = hardware.bf16_matmul_speedup(size=64, rounds=3)
    assert np.isfinite(ratio) and ratio > 0


class _ScriptedClock:
    """A ``time`` stand-in whose timed intervals are scripted per (round, dtype).

    ``bf16_matmul_speedup`` reads the clock twice per timed dtype, fp32 first in each round.
    """

    def __init__(self, elapsed: dict[tuple[int, str], float]) -> None:
        self.elapsed, self.calls, self.now = elapsed, 0, 0.0

    def perf_counter(self) -> float:
        pair = self.calls // 2
        if self.calls % 2:
            self.now += self.elapsed[(pair // 2, ("fp32", "bf16")[pair % 2])]
        self.calls += 1
        return self.now


def test_a_load_burst_during_one_dtype_does_not_decide_the_speedup(monkeypatch):
    # The kernels: fp32 1.0 s, bf16 0.25 s (4x). A burst of other work slows the fp32 timings
    # of rounds 0-2 and the bf16 timings of rounds 3-5 by 100x; timing one dtype after the other
    # would have seen the burst on one side only (measured on a loaded machine: 129x, then 0.2x).
    elapsed = {}
    for r in range(7):
        elapsed[(r, "fp32")] = 100.0 if r < 3 else 1.0
        elapsed[(r, "bf16")] = 25.0 if 3 <= r < 6 else 0.25
    monkeypatch.setattr(hardware, "time", _ScriptedClock(elapsed))
    assert hardware.bf16_matmul_speedup(size=8, rounds=7) == pytest.approx(4.0)


def test_auto_on_this_machine_gives_the_fp32_results_or_agrees_with_them():
    """Run the shipped model with ``auto`` against fp32 on this machine.

    fp32's results exactly where auto resolves to fp32; where it resolves to bf16 (the image
    encoder only) within 0.05° / 0.1 cm of them.
    """
    from projfusion_core.calibrator import Calibrator
    from projfusion_core.data.synthetic import generate_frame, SyntheticConfig
    from projfusion_core.fusion import transform_distance

    frame = generate_frame(3, SyntheticConfig.kitti().with_image_size(621, 188))
    start = frame.T_gt.copy()
    start[:3, 3] += [0.05, -0.03, 0.04]
    fp32 = Calibrator.from_checkpoint(None, precision="fp32")
    auto = Calibrator.from_checkpoint(None, precision="auto")
    assert auto.precision in ("fp32", "bf16") and auto.precision_reason.startswith("auto:")
    a = fp32.calibrate(frame.image, frame.points, frame.K, start, steps=3).T_cl
    b = auto.calibrate(frame.image, frame.points, frame.K, start, steps=3).T_cl
    if auto.precision == "fp32":
        np.testing.assert_array_equal(a, b)
    else:
        angle, dist = transform_distance(a, b)
        assert np.degrees(angle) < 0.05 and dist < 0.001


def test_the_confidence_probes_use_the_same_rule(monkeypatch):
    """``bf16_is_fast`` (the confidence probes' choice) is ``auto``'s rule, not a second one."""
    _cpu(monkeypatch, {"avx512_bf16"}, speedup=2.0)
    assert hardware.bf16_is_fast("cpu")
    _cpu(monkeypatch, {"amx_bf16", "amx_tile"}, speedup=1.1)
    assert not hardware.bf16_is_fast("cpu")
    _cpu(monkeypatch, {"avx2"})
    assert not hardware.bf16_is_fast("cpu")


# ---------------------------------------------------------------- bf16-mixed and auto's choice
def _tiny_model():
    from projfusion_core.config import from_dict, ModelConfig
    from projfusion_core.models.projfusion import ProjFusion
    torch.manual_seed(0)
    return ProjFusion(from_dict(ModelConfig, {
        "name": "tiny_mixed", "image_size": [56, 112],
        "image_encoder": {"embed_dim": 48, "depth": 1, "num_heads": 2},
        "point_encoder": {"num_points": 256, "num_groups": 8, "group_size": 16, "width": 48,
                          "depth": 1, "num_heads": 2},
        "attention": {"num_heads": 2, "head_dim": 16}, "aggregation": {"planes": 8},
        "head": {"hidden": [16, 16]}}, "model"))


PASSING = {"bf16_agreement": {"bf16-mixed": {"frames": 100, "max_rot_deg": 0.012,
                                             "max_trans_cm": 0.06}}}


@pytest.mark.parametrize("metadata, expected, why", [
    (None, "bf16", "no bf16-mixed agreement recorded"),
    (PASSING, "bf16-mixed", "0.012 deg / 0.060 cm off fp32 on 100 frames"),
    ({"bf16_agreement": {"bf16-mixed": {"frames": 100, "max_rot_deg": 0.012,
                                        "max_trans_cm": 0.35}}}, "bf16", "needs >= 100 frames"),
    ({"bf16_agreement": {"bf16-mixed": {"frames": 100, "max_rot_deg": 0.03,
                                        "max_trans_cm": 0.05}}}, "bf16", "within 0.02 deg"),
    ({"bf16_agreement": {"bf16-mixed": {"frames": 40, "max_rot_deg": 0.001,
                                        "max_trans_cm": 0.001}}}, "bf16", "on 40 frames"),
    ({"bf16_agreement": {"bf16-mixed": {"frames": "many"}}}, "bf16", "malformed"),
])
def test_auto_takes_bf16_mixed_only_for_a_model_recorded_to_agree(monkeypatch, metadata,
                                                                  expected, why):
    from projfusion_core.calibrator import Calibrator
    _cpu(monkeypatch, {"avx512_bf16"}, speedup=3.3)
    cal = Calibrator(_tiny_model(), precision="auto", metadata=metadata, fast_paths="default")
    assert cal.precision == expected and why in cal.precision_reason
    assert "3.3x" in cal.precision_reason


def test_without_fast_bf16_the_record_changes_nothing(monkeypatch):
    from projfusion_core.calibrator import Calibrator
    _cpu(monkeypatch, {"avx2"})
    cal = Calibrator(_tiny_model(), precision="auto", metadata=PASSING, fast_paths="default")
    assert cal.precision == "fp32" and "neither AMX nor AVX512-BF16" in cal.precision_reason
    assert all(p.dtype == torch.float32 for p in cal.model.parameters())
    _cpu(monkeypatch, {"amx_bf16", "amx_tile"}, speedup=1.1)   # native but not faster
    assert Calibrator(_tiny_model(), precision="auto", metadata=PASSING,
                      fast_paths="default").precision == "fp32"


def test_bf16_mixed_keeps_the_coordinate_layer_float32_and_bf16_all_does_not():
    from projfusion_core.calibrator import Calibrator
    model = _tiny_model()
    mixed = Calibrator(model, precision="bf16-mixed", fast_paths="default").model
    every = Calibrator(model, precision="bf16-all", fast_paths="default").model
    pn_mixed, pn_all = mixed.point_encoder.mini_pointnet, every.point_encoder.mini_pointnet
    assert pn_mixed.conv1.weight.dtype == torch.float32
    assert pn_all.conv1.weight.dtype == torch.bfloat16
    for pn in (pn_mixed, pn_all):
        assert pn.conv2.weight.dtype == pn.conv4.weight.dtype == torch.bfloat16
    assert mixed.rot_aggregation.blocks[0].conv1.weight.dtype == torch.bfloat16
    assert mixed.rot_head.out.weight.dtype == torch.float32            # the heads stay float32
    assert model.point_encoder.mini_pointnet.conv2.weight.dtype == torch.float32  # not modified
    with pytest.raises(ValueError, match="cast_weights=True"):
        Calibrator(model, precision="bf16-mixed", cast_weights=False, fast_paths="default")


def test_a_float32_weight_computes_in_float32_under_bf16_autocast():
    from projfusion_core.models import fast
    g = torch.Generator().manual_seed(0)
    x, w, b = (torch.randn(64, 3, generator=g), torch.randn(128, 3, generator=g),
               torch.randn(128, generator=g))
    expected = torch.nn.functional.linear(x, w, b).relu()
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        got = fast.run_linear(x, fast.prepack_linear(w, b, 64), "relu")
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, expected, atol=1e-6, rtol=1e-6)


def test_the_extrinsic_update_is_float32_under_bf16_autocast():
    """Each step's T = exp(ξ)·T_prev in float32, as computed outside autocast."""
    from projfusion_core.geometry import se3_exp
    model = _tiny_model().eval()
    rng = np.random.default_rng(1)
    img = torch.from_numpy(rng.integers(0, 255, (1, 56, 112, 3), dtype=np.uint8))
    pts = torch.from_numpy((rng.normal(size=(1, 256, 3)) * 3 + [0, 0, 12]).astype(np.float32))
    K = torch.tensor([[[60.0, 0, 56], [0, 60, 28], [0, 0, 1]]])
    T0 = torch.eye(4)[None]
    T0[0, :3, 3] = torch.tensor([0.13, -0.27, 0.31])
    with torch.inference_mode():
        cache = model.encode_uint8(img, pts)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = list(model.iterate(cache, T0, K, 2))
        prev = T0
        for T, xi in out:
            assert T.dtype == torch.float32
            torch.testing.assert_close(T, se3_exp(xi) @ prev, atol=0, rtol=0)
            prev = T
