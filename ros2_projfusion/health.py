"""The node's health in diagnostic_msgs conventions, as a pure function of what it observed.

:class:`HealthMonitor` keeps the recent outcomes (messages converted or refused, frames
estimated or rejected, with their times); :func:`health` turns them into a level and a message:

* ``STALE``: an input (image, point cloud) has not arrived for ``stale_after_s``;
* ``ERROR``: most recent inputs are refused — more than half of the last
  :data:`RECENT_MESSAGES` messages, or of the last :data:`RECENT_FRAMES` frames;
* ``WARN``: no frame yet; the last frame rejected; or the achieved estimate rate below
  :data:`RATE_FRACTION` of what ``period_s`` asks (or of the image rate, when the images come
  slower) over the last :data:`RATE_WINDOW_S` seconds;
* ``OK``: calibrating — gating an estimate (low confidence, too few views, within the
  deadband, views that disagree) is the gate doing its work, not a fault; the message says it.

Levels are diagnostic_msgs' ``DiagnosticStatus`` bytes: OK 0, WARN 1, ERROR 2, STALE 3.
"""
from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field

__all__ = ["OK", "WARN", "ERROR", "STALE", "HealthMonitor", "health", "RECENT_MESSAGES",
           "RECENT_FRAMES", "RATE_WINDOW_S", "RATE_FRACTION"]

OK, WARN, ERROR, STALE = 0, 1, 2, 3
#: the messages and frames whose outcomes decide ERROR
RECENT_MESSAGES, RECENT_FRAMES = 20, 10
#: the window of the achieved-rate check (seconds) and the fraction of the asked rate it needs
RATE_WINDOW_S, RATE_FRACTION = 30.0, 0.8


@dataclass
class HealthMonitor:
    """Recent outcomes, fed by the node (``time`` in seconds, monotonic)."""

    messages: deque = field(default_factory=lambda: deque(maxlen=RECENT_MESSAGES))
    frames: deque = field(default_factory=lambda: deque(maxlen=RECENT_FRAMES))
    frame_times: deque = field(default_factory=deque)
    image_times: deque = field(default_factory=deque)
    started: float | None = None

    def message(self, time: float, kind: str, rejected_reason: str = "") -> None:
        """Record that a message of ``kind`` (image, camera_info, points) arrived.

        It was refused when a reason is given.
        """
        self.started = time if self.started is None else self.started
        self.messages.append(rejected_reason)
        if kind == "image":
            self._push(self.image_times, time)

    def frame(self, time: float, rejected_reason: str = "") -> None:
        """Record that a frame was processed (estimated, or rejected with ``rejected_reason``)."""
        self.started = time if self.started is None else self.started
        self.frames.append(rejected_reason)
        self._push(self.frame_times, time)

    @staticmethod
    def _push(times: deque, t: float) -> None:
        times.append(t)
        while times and times[0] < t - RATE_WINDOW_S:
            times.popleft()

    def rates(self, now: float) -> tuple[float | None, float | None]:
        """Return (frames per second, images per second) over the last :data:`RATE_WINDOW_S` s.

        None until that long has been observed.
        """
        if self.started is None or now - self.started < RATE_WINDOW_S:
            return None, None

        def per_s(times: deque) -> float:
            return sum(1 for t in times if t >= now - RATE_WINDOW_S) / RATE_WINDOW_S
        return per_s(self.frame_times), per_s(self.image_times)


def _mostly_refused(outcomes: deque, n: int) -> tuple[int, str] | None:
    refused = [r for r in outcomes if r]
    if len(outcomes) >= n and len(refused) * 2 > len(outcomes):
        return len(refused), Counter(refused).most_common(1)[0][0]
    return None


def health(monitor: HealthMonitor, now: float, *, stale: str = "", period_s: float,
           frames_processed: int, last_rejected_reason: str = "", last_gate_reason: str = "",
           accepted_any: bool = False) -> tuple[int, str]:
    """Return the level and message (see the module docstring).

    ``stale``: the STALE message ("" when the inputs are fresh); ``last_rejected_reason``: why the
    last frame was rejected ("" when it was estimated); ``last_gate_reason``: why its estimate was
    not accepted ("" when it was).
    """
    if stale:
        return STALE, stale
    for outcomes, n, what in ((monitor.messages, RECENT_MESSAGES, "messages"),
                              (monitor.frames, RECENT_FRAMES, "frames")):
        bad = _mostly_refused(outcomes, n)
        if bad is not None:
            return ERROR, (f"most recent inputs refused: {bad[0]} of the last {len(outcomes)} "
                           f"{what} ({bad[1]} the most)")
    if frames_processed == 0:
        return WARN, "waiting for synchronised frames"
    frame_hz, image_hz = monitor.rates(now)
    if frame_hz is not None:
        asked = 1.0 / period_s
        possible = min(asked, image_hz) if image_hz else asked
        if frame_hz < RATE_FRACTION * possible:
            return WARN, (f"estimating at {frame_hz:.2f} Hz over the last {RATE_WINDOW_S:g} s; "
                          f"period_s {period_s:g} asks {asked:.2f} Hz (images at "
                          f"{image_hz or 0.0:.2f} Hz)")
    if last_rejected_reason:
        return WARN, f"last frame rejected: {last_rejected_reason}"
    if not accepted_any:
        return OK, ("calibrating; nothing accepted yet"
                    + (f" (last estimate: {last_gate_reason})" if last_gate_reason else ""))
    if last_gate_reason:
        return OK, f"calibrating (last estimate not accepted: {last_gate_reason})"
    return OK, "calibrating"
