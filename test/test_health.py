"""/diagnostics' level from what the node saw (ros2_projfusion.health).

STALE, ERROR when most recent inputs are refused, WARN for a missing or slow estimate stream, OK
while the gate does its work.
"""
from __future__ import annotations

from ros2_projfusion.health import (ERROR, health, HealthMonitor, OK, RATE_WINDOW_S, RECENT_FRAMES,
                                    RECENT_MESSAGES, STALE, WARN)


def _running(monitor: HealthMonitor, seconds: float, frame_hz: float, image_hz: float,
             start: float = 0.0) -> float:
    """Feed ``seconds`` of images and processed frames at the given rates; returns the end."""
    t = start
    events = sorted([(start + k / image_hz, "image") for k in range(int(seconds * image_hz))]
                    + [(start + k / frame_hz, "frame") for k in range(int(seconds * frame_hz))])
    for t, what in events:
        if what == "image":
            monitor.message(t, "image")
        else:
            monitor.frame(t)
    return t


def test_gating_is_not_a_fault():
    m = HealthMonitor()
    now = _running(m, 40.0, 4.0, 10.0)
    assert health(m, now, period_s=0.25, frames_processed=160, accepted_any=True) == (
        OK, "calibrating")
    level, text = health(m, now, period_s=0.25, frames_processed=160, accepted_any=True,
                         last_gate_reason="low_confidence")
    assert level == OK and "low_confidence" in text
    level, text = health(m, now, period_s=0.25, frames_processed=160,
                         last_gate_reason="too_few_views")
    assert level == OK and "nothing accepted yet" in text and "too_few_views" in text


def test_stale_wins_then_error_when_most_inputs_are_refused():
    m = HealthMonitor()
    now = _running(m, 40.0, 4.0, 10.0)
    assert health(m, now, stale="no image for 6.0 s", period_s=0.25, frames_processed=1)[0] == \
        STALE
    for k in range(RECENT_MESSAGES // 2):               # half of the last 20 refused: not yet
        m.message(now, "image")
        m.message(now, "points", "PointCloud2.point_step")
    assert health(m, now, period_s=0.25, frames_processed=1, accepted_any=True)[0] == OK
    m.message(now, "points", "PointCloud2.point_step")  # 11 of the last 20
    level, text = health(m, now, period_s=0.25, frames_processed=1, accepted_any=True)
    assert level == ERROR and "PointCloud2.point_step" in text and "messages" in text
    f = HealthMonitor()
    now = _running(f, 40.0, 4.0, 10.0)
    for k in range(RECENT_FRAMES):
        f.frame(now, "image_too_dark" if k % 3 else "")
    level, text = health(f, now, period_s=0.25, frames_processed=200, accepted_any=True)
    assert level == ERROR and "image_too_dark" in text and "frames" in text


def test_warn_when_the_estimates_fall_behind_what_period_s_asks():
    m = HealthMonitor()
    now = _running(m, RATE_WINDOW_S + 5, 2.0, 10.0)      # 2 Hz where 4 Hz are asked
    level, text = health(m, now, period_s=0.25, frames_processed=70, accepted_any=True)
    assert level == WARN and "2.00 Hz" in text and "4.00 Hz" in text
    # images at 2 Hz: the node cannot do better, and is not warned
    m = HealthMonitor()
    now = _running(m, RATE_WINDOW_S + 5, 2.0, 2.0)
    assert health(m, now, period_s=0.25, frames_processed=70, accepted_any=True)[0] == OK
    # too early to judge a rate
    m = HealthMonitor()
    now = _running(m, RATE_WINDOW_S / 2, 1.0, 10.0)
    assert health(m, now, period_s=0.25, frames_processed=15, accepted_any=True)[0] == OK


def test_waiting_and_a_rejected_last_frame_warn():
    m = HealthMonitor()
    assert health(m, 1.0, period_s=1.0, frames_processed=0) == (
        WARN, "waiting for synchronised frames")
    now = _running(m, 5.0, 1.0, 1.0)
    level, text = health(m, now, period_s=1.0, frames_processed=5,
                         last_rejected_reason="no_evidence")
    assert level == WARN and "no_evidence" in text
