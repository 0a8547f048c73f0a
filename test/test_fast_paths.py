"""Fast paths chosen by measurement (``projfusion_core.models.fast_paths``).

The decision from (mocked) timings, the overrides, the same results with every path on or off,
and the benchmark's report of them.
"""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from projfusion_core.calibrator import Calibrator
from projfusion_core.config import from_dict, ModelConfig
from projfusion_core.models import fast, fast_paths
from projfusion_core.models.projfusion import ProjFusion

# attention 2 × 128 = 256 channels: the aggregation's first block is wide enough for Winograd
TINY = {"name": "tiny_paths", "image_size": [56, 112],
        "image_encoder": {"embed_dim": 48, "depth": 2, "num_heads": 2},
        "point_encoder": {"num_points": 512, "num_groups": 16, "group_size": 16, "width": 48,
                          "depth": 2, "num_heads": 2},
        "attention": {"num_heads": 2, "head_dim": 128}, "aggregation": {"planes": 8},
        "head": {"hidden": [32, 32]}}
FP32_PATHS = {"image_encoder.fused_blocks", "point_encoder.fused_blocks",
              "point_encoder.folded_pointnet", "step.winograd"}


@pytest.fixture(autouse=True)
def _no_env(monkeypatch):
    monkeypatch.delenv(fast_paths.ENV, raising=False)
    monkeypatch.setattr(fast, "ENABLED", True)


def _model(seed: int = 1) -> ProjFusion:
    torch.manual_seed(seed)
    model = ProjFusion(from_dict(ModelConfig, TINY, "model")).eval()
    for m in model.modules():  # non-trivial BatchNorm statistics, so that folding matters
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
    with torch.no_grad():  # LayerScales other than 1, so that folding them matters
        for block in model.image_encoder.blocks:
            block.ls1.gamma.uniform_(0.5, 1.5)
            block.ls2.gamma.uniform_(0.5, 1.5)
    return model


def _frame():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (56, 112, 3), dtype=np.uint8)
    points = (rng.normal(size=(512, 3)) * [3, 1, 3] + [0, 0, 12]).astype(np.float32)
    K = np.array([[60.0, 0, 56], [0, 60, 28], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0.05, -0.08, 0.1]
    return image, points, K, T


def _fake_timer(times: dict, seen: list):
    def timer(candidate):
        seen.append(candidate.name)
        return times[candidate.name]
    return timer


def test_each_path_is_used_exactly_where_it_measured_faster():
    cal = Calibrator(_model(), fast_paths="default")
    times = {"image_encoder.fused_blocks": (3.0, 5.0), "point_encoder.fused_blocks": (2.0, 1.0),
             "point_encoder.folded_pointnet": (4.0, 4.0),   # a tie: the plain path stays
             "step.winograd": (9.0, 7.5)}
    seen: list = []
    report = fast_paths.choose_fast_paths(cal.model, cal.precision_context, {},
                                          timer=_fake_timer(times, seen))
    assert set(seen) == set(report) == FP32_PATHS
    for name, (on, off) in times.items():
        assert report[name] == {"on_ms": on, "off_ms": off, "used": on < off}
    model = cal.model
    assert all(fast.path_on(b, "fused_blocks") for b in model.image_encoder.blocks)
    assert not any(fast.path_on(b, "fused_blocks") for b in model.point_encoder.blocks)
    assert not fast.path_on(model.point_encoder.mini_pointnet, "folded_pointnet")
    assert not any(fast.path_on(b, "winograd") for b in model.rot_aggregation.blocks)
    assert not any(fast.path_on(b, "winograd") for b in model.tsl_aggregation.blocks)
    # the other way round: every choice flips with its timings
    flipped = {k: (off, on) for k, (on, off) in times.items()}
    report = fast_paths.choose_fast_paths(model, cal.precision_context, {},
                                          timer=_fake_timer(flipped, []))
    assert {k for k, e in report.items() if e["used"]} == {
        "point_encoder.fused_blocks", "step.winograd"}
    assert fast.path_on(model.rot_aggregation.blocks[0], "winograd")


def test_forced_paths_are_not_timed_and_the_environment_overrides(monkeypatch):
    cal = Calibrator(_model(), fast_paths="default")
    seen: list = []
    times = dict.fromkeys(FP32_PATHS, (1.0, 2.0))
    report = fast_paths.choose_fast_paths(cal.model, cal.precision_context,
                                          {"winograd": False, "image_encoder.fused_blocks": False},
                                          timer=_fake_timer(times, seen))
    assert set(seen) == {"point_encoder.fused_blocks", "point_encoder.folded_pointnet"}
    assert report["step.winograd"] == {"on_ms": None, "off_ms": None, "used": False,
                                       "forced": True}
    assert not fast.path_on(cal.model.rot_aggregation.blocks[0], "winograd")
    monkeypatch.setenv(fast_paths.ENV, "winograd=on, fused_blocks=off")  # over the argument
    seen.clear()
    report = fast_paths.choose_fast_paths(cal.model, cal.precision_context, {"winograd": False},
                                          timer=_fake_timer(times, seen))
    assert seen == ["point_encoder.folded_pointnet"]
    assert report["step.winograd"]["used"] and not report["image_encoder.fused_blocks"]["used"]
    assert fast.path_on(cal.model.rot_aggregation.blocks[0], "winograd")
    monkeypatch.setenv(fast_paths.ENV, "default")   # the fixed choices, nothing timed
    report = fast_paths.choose_fast_paths(cal.model, cal.precision_context, None,
                                          timer=_fake_timer(times, seen))
    assert {k: e["used"] for k, e in report.items()} == {
        "image_encoder.fused_blocks": False, "point_encoder.fused_blocks": False,
        "point_encoder.folded_pointnet": True, "step.winograd": True}


@pytest.mark.parametrize("text", ["winograd", "winograd=maybe", "=on", "winograd=on,,"])
def test_a_malformed_override_is_refused_with_its_grammar(text):
    with pytest.raises(ValueError, match="NAME=on\\|off"):
        fast_paths.parse_overrides(text)


def test_every_fast_path_gives_the_plain_paths_results(monkeypatch):
    """All paths forced on vs all off: the same extrinsic to float32 rounding, and both ran."""
    calls = []
    real = fast.conv3x3_winograd
    monkeypatch.setattr(fast, "conv3x3_winograd", lambda *a, **k: calls.append(1) or real(*a, **k))
    model = _model(2)
    on = Calibrator(copy.deepcopy(model), fast_paths=dict.fromkeys(fast.PATH_KINDS, True))
    off = Calibrator(copy.deepcopy(model), fast_paths=dict.fromkeys(fast.PATH_KINDS, False))
    assert set(on.fast_paths) == FP32_PATHS and all(e["used"] for e in on.fast_paths.values())
    assert not any(e["used"] for e in off.fast_paths.values())
    image, points, K, T = _frame()
    a = off.calibrate(image, points, K, T, steps=3)
    assert not calls
    b = on.calibrate(image, points, K, T, steps=3)
    assert len(calls) == 2 * 2 * 3   # conv1 and conv2 of both branches' first block, 3 steps
    assert np.abs(a.xi_last).max() > 1e-4      # a step that moves: the comparison means something
    np.testing.assert_allclose(b.T_cl, a.T_cl, atol=2e-6, rtol=0)
    np.testing.assert_allclose(b.xi_last, a.xi_last, atol=2e-6, rtol=1e-4)


def test_a_measured_calibrator_reports_used_as_on_faster_than_off():
    cal = Calibrator(_model(3))
    assert set(cal.fast_paths) == FP32_PATHS
    for name, e in cal.fast_paths.items():
        assert e["on_ms"] > 0 and e["off_ms"] > 0, name
        assert e["used"] == (e["on_ms"] < e["off_ms"]), name
        kind = name.split(".")[1]
        module = {"image_encoder": cal.model.image_encoder.blocks[0],
                  "point_encoder": (cal.model.point_encoder.mini_pointnet
                                    if kind == "folded_pointnet"
                                    else cal.model.point_encoder.blocks[0]),
                  "step": cal.model.rot_aggregation.blocks[0]}[name.split(".")[0]]
        assert fast.path_on(module, kind) == e["used"], name


def test_the_benchmark_reports_the_fast_paths_of_each_run(monkeypatch):
    from ros2_projfusion.bench import network
    from ros2_projfusion.bench.cli import fast_paths_of
    from ros2_projfusion.bench.report import format_table

    monkeypatch.setattr(network, "bench_confidence", lambda *a, **k: {"ms": None})
    rows = network.bench_config("small_cpu", "fp32", [1], repeats=1, warmup=0, threads=2)
    pipeline = {"precision": "bf16", "fast_paths": {"step.winograd": {
        "on_ms": 2.0, "off_ms": 1.0, "used": False}}}
    paths = fast_paths_of(rows, pipeline)
    assert paths.pop("pipeline/bf16/step.winograd") == pipeline["fast_paths"]["step.winograd"]
    assert paths and set(paths) == {f"small_cpu/fp32/{n}" for n in rows[0]["fast_paths"]}
    for name, e in paths.items():
        assert e["used"] == (e["on_ms"] < e["off_ms"]), name
    text = format_table({"fast_paths": paths, "matmul_gflops": {"fp32": 1.0, "bf16": 1.0},
                         "cpu": "x", "amx": False, "threads": 2, "torch": "t",
                         "load_avg": [0, 0, 0], "steal_fraction": 0.0, "runs": [],
                         "conversions_ms": {"image_to_rgb": 0.0, "rectify": 0.0},
                         "conversion_ms_120k": 0.0, "fps_knn_ms_8192": 0.0})
    for name, e in paths.items():
        assert name in text


def test_timing_samples_on_until_a_disturbed_start_no_longer_decides(monkeypatch):
    """The path off takes 8 ms, on 20 ms; the first timed runs off were slowed by other work.

    One round's best would have kept the path (20 ms on < 26 ms off); the unconfirmed bests
    make it sample on until the off side's real time shows. (On a clock of the test's own, which
    each run advances by its time: real sleeps overshot by 30 ms on a loaded machine.)
    """
    from types import SimpleNamespace

    clock = {"now": 0.0}
    monkeypatch.setattr(fast_paths, "time", SimpleNamespace(perf_counter=lambda: clock["now"]))
    delays = {False: [0.018, 0.030, 0.025]}   # extra seconds of the first timed runs off
    calls = {True: 0, False: 0}
    state = {"on": True}

    def run():
        on = state["on"]
        calls[on] += 1
        extra = delays.get(on, [])
        n = calls[on] - 2          # the first call of each side is the untimed warm-up
        clock["now"] += (0.020 if on else 0.008) + (extra[n] if 0 <= n < len(extra) else 0.0)

    cand = fast_paths.Candidate("x.winograd", "winograd", [], run)
    cand.switch = lambda on: state.update(on=on)
    on_ms, off_ms = fast_paths.time_pair(cand)
    assert on_ms == pytest.approx(20.0) and off_ms == pytest.approx(8.0)
    assert calls[False] > 1 + 3        # more than one round
