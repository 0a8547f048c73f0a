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
    ratio = hardware.bf16_matmul_speedup(size=64, repeats=3)
    assert np.isfinite(ratio) and ratio > 0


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
