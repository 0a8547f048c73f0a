"""A few seconds of ``scripts/soak.py``: in process and through a live node, its JSON checked.

A small synthetic bag (4 frames, 320×96, coarse LiDAR) and a tiny random checkpoint keep each
run short; what is checked is the soak's accounting: frames calibrated (no more than arrived at
10 Hz), no exception, resident memory and latency finite and within what a process of this
kind can show.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys

from conftest import REPO_ROOT
import pytest

from node_helpers import make_tiny_checkpoint, require_module, write_params

SOAK = REPO_ROOT / "scripts" / "soak.py"
SECONDS = 3.0


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Return (bag, params file): 4 synthetic frames, the tiny model with the default pipeline."""
    from ros2_projfusion.make_bag import CAMERA_INFO_TOPIC, IMAGE_TOPIC, POINTS_TOPIC
    from ros2_projfusion.make_bag import synthetic_frames, write_bag

    tmp = tmp_path_factory.mktemp("soak")
    bag = tmp / "bag"
    write_bag(bag, synthetic_frames(4, 31, 320, 96, azimuth_step_deg=0.8))
    ckpt = make_tiny_checkpoint(tmp / "tiny.pt", seed=0)
    params = write_params(tmp / "params.yaml", {
        "image_topic": IMAGE_TOPIC, "camera_info_topic": CAMERA_INFO_TOPIC,
        "points_topic": POINTS_TOPIC, "checkpoint": str(ckpt), "steps": 2,
        "qos_reliability": "reliable", "period_s": 0.2}, node="/**")
    return bag, params


def run_soak(tmp_path, bag, params, *extra: str) -> dict:
    out = tmp_path / "soak.json"
    run = subprocess.run(
        [sys.executable, str(SOAK), "--minutes", f"{SECONDS / 60:.6f}", "--bag", str(bag),
         "--params-file", str(params), "--sample-s", "1", "--warmup-min", "0",
         "--json", str(out), *extra],
        capture_output=True, text=True, timeout=240, cwd=REPO_ROOT)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert out.is_file(), run.stdout[-2000:]
    return json.loads(out.read_text())


def check_summary(s: dict, live: bool) -> None:
    """Assert what every soak summary must hold after a few seconds."""
    assert s["mode"] == ("live" if live else "pipeline")
    assert s["exceptions"] == 0, s
    assert s["frames"] > 0, s
    # frames arrive at 10 Hz: no more can be calibrated than have arrived
    assert s["frames"] <= SECONDS * 10 + 1, s
    rss = s["rss_mb"]
    samples = [v for _, v in rss["samples"]]
    assert len(samples) >= 2, rss                         # one a second
    for v in (rss["after_warmup"], rss["end"], *samples):
        assert math.isfinite(v) and 50.0 < v < 16_000.0, rss  # torch and rclpy: > 50 MiB
    assert math.isfinite(s["rss_growth"]) and abs(s["rss_growth"]) < 1.0, s["rss_growth"]
    assert s["rss_growth"] == pytest.approx((rss["end"] - rss["after_warmup"])
                                            / rss["after_warmup"])
    lat = s["latency_ms"]
    assert lat["count"] >= 1, lat
    for key in ("p50", "p95", "p95_first5", "p95_last5"):
        assert math.isfinite(lat[key]) and 0.0 < lat[key] < 60_000.0, lat
    assert lat["p50"] <= lat["p95"], lat


def test_soak_in_process(tmp_path, inputs):
    s = run_soak(tmp_path, *inputs)
    check_summary(s, live=False)
    assert s["latency_ms"]["count"] == s["frames"]          # one latency per calibration
    assert sum(s["outcomes"].values()) == s["frames"], s["outcomes"]
    assert s["stats"]["frames_processed"] == s["frames"], s["stats"]


def test_soak_live_node(tmp_path, inputs):
    require_module("rclpy", "the live soak needs ROS 2 (rclpy)")
    s = run_soak(tmp_path, *inputs, "--live")
    check_summary(s, live=True)
    assert not s["crashed"], s
    assert 0 < s["published_frames"] <= SECONDS * 10 + 1, s
    d = s["diagnostics"]
    assert int(d["received.image"]) > 0 and int(d["received.points"]) > 0, d
    assert int(d["received.image"]) <= s["published_frames"], d
    assert s["frames"] <= int(d["received.image"]), (s["frames"], d)
