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
    """Nothing crashed, lost or uncounted; every note of a failure fails the test."""
    assert not rep.failures, (part, rep.failures)
    assert rep.crashes == 0 and rep.uncaught_exceptions == 0, (part, rep.failures)
    assert rep.nonfinite_published == 0 and rep.internal_errors == 0, (part, rep.failures)
    assert rep.accepted_from_bad_input == 0, (part, rep.failures)
    assert rep.uncounted_rejections == 0 and rep.benign_rejected == 0, (part, rep.failures)
    assert rep.expected_rejections >= 8, part            # the stream did carry malformed input
    # rejections of messages only (frame rejections such as no_points do not make up for an
    # uncounted malformed message), of each input kind
    assert rep.rejected_messages >= rep.expected_rejections, (part, rep.rejected_by_reason)
    assert set(rep.expected_by_kind) == {"image", "camera_info", "points"}, rep.expected_by_kind
    for kind, expected in rep.expected_by_kind.items():
        assert rep.counted_by_kind.get(kind, 0) >= expected, (part, kind, rep.counted_by_kind)


def test_rejection_reasons_name_their_input(fuzz):
    """The node's rejection reasons sort into the input they are about, or into none (frames)."""
    got = fuzz.message_rejections({"Image.encoding": 2, "CompressedImage.data": 1,
                                   "image_size_mismatch": 3, "bad_image": 1, "CameraInfo.k": 4,
                                   "bad_camera_info": 1, "PointCloud2.point_step": 5,
                                   "empty_cloud": 6, "no_points": 7, "out_of_order": 8,
                                   "no_camera_info": 9, "internal_error": 10})
    assert got == {"image": 7, "camera_info": 5, "points": 11}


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
