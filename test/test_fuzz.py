"""A short run of the fuzzer (scripts/fuzz.py).

Malformed and hostile messages through an in-process node's callbacks and through a live node
process over rclpy.
"""
from __future__ import annotations

import importlib.util
import sys

from conftest import REPO_ROOT
import pytest


@pytest.fixture(scope="module")
def fuzz():
    spec = importlib.util.spec_from_file_location("projfusion_fuzz",
                                                  REPO_ROOT / "scripts" / "fuzz.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _assert_clean(rep, part: str) -> None:
    assert rep.crashes == 0 and rep.uncaught_exceptions == 0, (part, rep.failures)
    assert rep.nonfinite_published == 0 and rep.internal_errors == 0, (part, rep.failures)
    assert rep.accepted_from_bad_input == 0, (part, rep.failures)
    assert rep.uncounted_rejections == 0 and rep.benign_rejected == 0, (part, rep.failures)
    assert rep.expected_rejections >= 8, part            # the stream did carry malformed input
    assert rep.rejected_counted >= rep.expected_rejections, part


def test_fuzz_in_process(fuzz):
    rep = fuzz.fuzz_in_process(180, seed=11, width=320, height=96, calibrate_every=10,
                               azimuth_step_deg=0.8)
    _assert_clean(rep, "in_process")
    assert rep.messages == 180 and rep.calibrations >= 6 and rep.estimates > 0
    kinds = {label.split(".")[0] for label in rep.by_label}
    assert kinds == {"image", "compressed", "camera_info", "points"}


def test_fuzz_live_node(fuzz):
    rep = fuzz.fuzz_live(120, seed=12, width=320, height=96, rate_hz=80.0, azimuth_step_deg=0.8)
    _assert_clean(rep, "live")
    assert rep.messages == 120 and rep.calibrations > 0, rep.failures
