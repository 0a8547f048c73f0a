"""Motion compensation of a frame's points (:class:`MotionCompensator`), one per pipeline.

Used by the ROS pipeline of node and replay (``ros2_projfusion.pipeline``, which re-exports it)
and by ``projfusion-eval --motion-compensation`` alike.

A spinning LiDAR measures its points over a sweep while the camera exposes at one instant; with
``motion.compensation: registration`` each point is moved from the LiDAR frame at its own time
into the LiDAR frame at the image's stamp (``projfusion_core.motion.deskew``), under the
ego-motion that scan-to-scan registration of consecutive clouds gives
(``projfusion_core.motion.EgoMotionEstimator``, small_gicp); with ``motion.compensation: tf``
under the twist between the LiDAR's poses at its first and last point times, from a pose source
(``projfusion_core.motion.PoseEgoMotion``: the node's tf2 buffer, replay's bag ``/tf``).

Times: a cloud's per-point times (``LidarScan.times``, seconds relative to the cloud's header
stamp) when it has them, else from each point's azimuth over ``lidar.sweep_period_s`` in
``lidar.sweep_direction`` (``projfusion_core.motion.azimuth_times``: the sweep taken to start
behind the sensor, azimuth π), placed so that the cloud's stamp is at the sweep's start, middle
or end (``lidar.stamp_position``: drivers differ; the Velodyne driver stamps the start).

The target time is ``image stamp − cloud stamp + motion.time_offset_s`` seconds (relative to the
cloud's stamp). A frame whose ego-motion is not known (the first cloud, a gap, a failed or
poor registration) keeps its points as they are, and the reason is counted
(:data:`NOT_COMPENSATED_REASONS`).
"""
from __future__ import annotations

from collections import deque, OrderedDict
from dataclasses import dataclass
import threading
from typing import Any

import numpy as np

from projfusion_core.motion import azimuth_times, deskew, EgoMotionEstimator, PoseEgoMotion
from projfusion_core.signal.depth_edges import SCAN_RING_STRIDE, scan_rings

__all__ = ["MotionSettings", "MotionCompensator", "CompensatedView", "NOT_COMPENSATED_REASONS",
           "COMPENSATION_MODES", "STAMP_POSITIONS", "MAX_ACCUMULATED_SCANS", "sweep_middle_s"]

#: ``motion.compensation`` values
COMPENSATION_MODES = ("off", "registration", "tf")

#: ``lidar.stamp_position``: where a cloud's header stamp is in its sweep, as a fraction of it
STAMP_POSITIONS = {"start": 0.0, "middle": 0.5, "end": 1.0}


def sweep_middle_s(sweep_period_s: float, stamp_position: str = "start",
                   times: np.ndarray | None = None) -> float:
    """Return the middle of a cloud's sweep, seconds relative to its header stamp.

    From its per-point ``times`` (s relative to the stamp: the middle of their range) when
    given and finite, else from ``stamp_position`` (:data:`STAMP_POSITIONS`) and the period:
    ``+T/2`` for a cloud stamped at its sweep's start, 0 in the middle, ``−T/2`` at the end.
    """
    if times is not None:
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        t = t[np.isfinite(t)]
        if t.size:
            return 0.5 * float(t.min() + t.max())
    if stamp_position not in STAMP_POSITIONS:
        raise ValueError(f"lidar stamp position {stamp_position!r}: expected one of "
                         f"{tuple(STAMP_POSITIONS)}")
    return (0.5 - STAMP_POSITIONS[stamp_position]) * float(sweep_period_s)


#: Why a frame's points were used as they are with compensation on.
NOT_COMPENSATED_REASONS = {
    "no_ego_motion_yet": "the first cloud: no previous scan to register onto",
    "scan_gap": "the interval to the previous cloud is outside (0, max gap]",
    "registration_failed": "scan-to-scan registration failed (too few points, a featureless "
                           "scene, no convergence)",
    "poor_registration": "the registration's fitness or speed was implausible",
    "bad_times": "the per-point times do not match the points",
    "tf_unavailable": "the pose source (TF odom_frame <- LiDAR) had no pose at a point time",
    "implausible_poses": "the poses give a speed above the limit (a jump in the odometry)",
}

#: the most scans one view may accumulate (``accumulate_scans``)
MAX_ACCUMULATED_SCANS = 10
#: an earlier scan joins a view only if it is at most this many sweep periods per scan back
#: (a dropped cloud or a gap ends the run of consecutive scans)
ACCUMULATE_MAX_PERIODS = 1.5

#: speeds kept for the median (the latest ones)
SPEED_HISTORY = 10_000
#: clouds whose ego-motion is remembered for the frames that use them
SEEN_CLOUDS = 16


@dataclass(frozen=True)
class MotionSettings:
    """The motion parameters of a pipeline (``motion.*``, ``lidar.sweep_*``).

    ``mode``: ``"off"``, ``"registration"`` (ego-motion from scan-to-scan registration) or
    ``"tf"`` (from the LiDAR's poses, :class:`~projfusion_core.motion.PoseEgoMotion`);
    ``sweep_period_s`` (s), ``sweep_direction`` (``"cw"`` / ``"ccw"``), ``time_offset_s`` (s,
    camera minus LiDAR, added to the target time), ``min_range_m`` (m, the registration's least
    horizontal range), ``stamp_position`` (:data:`STAMP_POSITIONS`: where a cloud without a time
    field is stamped in its sweep), ``accumulate_scans`` (≥ 1: a view's points are this many
    consecutive scans, the earlier ones moved to the image's instant too; 1 = the frame's own
    scan).
    """

    mode: str = "off"
    sweep_period_s: float = 0.1
    sweep_direction: str = "cw"
    time_offset_s: float = 0.0
    min_range_m: float = 15.0
    stamp_position: str = "start"
    accumulate_scans: int = 1

    def __post_init__(self) -> None:
        if self.mode not in COMPENSATION_MODES:
            raise ValueError(f"motion compensation {self.mode!r}: expected one of "
                             f"{COMPENSATION_MODES}")
        if self.stamp_position not in STAMP_POSITIONS:
            raise ValueError(f"lidar stamp position {self.stamp_position!r}: expected one of "
                             f"{tuple(STAMP_POSITIONS)}")
        if not (isinstance(self.accumulate_scans, (int, np.integer))
                and 1 <= int(self.accumulate_scans) <= MAX_ACCUMULATED_SCANS):
            raise ValueError(f"accumulate scans {self.accumulate_scans!r}: expected an integer "
                             f"in [1, {MAX_ACCUMULATED_SCANS}]")

    @property
    def enabled(self) -> bool:
        """Return whether the points are compensated."""
        return self.mode != "off"

    @classmethod
    def from_params(cls, params: Any) -> "MotionSettings":
        """Return the settings of a ``PipelineParams`` (defaults where it has none)."""
        d = cls()
        return cls(mode=str(getattr(params, "motion_compensation", d.mode)),
                   sweep_period_s=float(getattr(params, "lidar_sweep_period_s",
                                                d.sweep_period_s)),
                   sweep_direction=str(getattr(params, "lidar_sweep_direction",
                                               d.sweep_direction)),
                   time_offset_s=float(getattr(params, "motion_time_offset_s", d.time_offset_s)),
                   min_range_m=float(getattr(params, "motion_min_range_m", d.min_range_m)),
                   stamp_position=str(getattr(params, "lidar_stamp_position",
                                              d.stamp_position)),
                   accumulate_scans=int(getattr(params, "lidar_accumulate_scans",
                                                d.accumulate_scans)))


@dataclass(frozen=True)
class CompensatedView:
    """A frame's points as the calibration sees them (:meth:`MotionCompensator.compensate_view`).

    ``points`` (M, ≥3) metres in the LiDAR frame at the image's instant (as delivered when
    ``reason`` is not ""), ``rings`` (M,) or None, ``scans``: how many scans it holds.
    """

    points: np.ndarray
    rings: np.ndarray | None
    reason: str
    scans: int = 1


def _offset_rings(parts: list) -> np.ndarray | None:
    """Return the rings of an accumulated view: ``scan·SCAN_RING_STRIDE + ring`` (−1 stays −1).

    None when a scan has no rings (or rings beyond the stride): the view is a merged cloud.
    """
    if any(r is None or (np.size(r) and int(np.max(r)) >= SCAN_RING_STRIDE) for r in parts):
        return None
    out = []
    for k, r in enumerate(parts):
        r = np.asarray(r, dtype=np.int64).reshape(-1)
        out.append(np.where(r >= 0, r + k * SCAN_RING_STRIDE, -1))
    return np.concatenate(out)


def _reason(problem: str) -> str:
    """Return the :data:`NOT_COMPENSATED_REASONS` code of an estimator's ``last_problem``."""
    if not problem:
        return "no_ego_motion_yet"
    if problem.startswith("scan interval"):
        return "scan_gap"
    if problem.startswith("registration failed"):
        return "registration_failed"
    if problem.startswith("pose lookup failed"):
        return "tf_unavailable"
    if problem.startswith("the poses give"):
        return "implausible_poses"
    return "poor_registration"


class MotionCompensator:
    """Moves a frame's points to its image's stamp; keeps the ego-motion and the counters.

    The ego-motion estimator should see every cloud, not only those of the frames calibrated
    (the node calibrates once a ``period_s``, longer than the estimator's largest scan gap):
    :meth:`observe` registers a cloud as it arrives, and :meth:`compensate_view` of a frame whose
    cloud was observed uses that cloud's ego-motion instead of registering it again. Both may
    be called from different threads. The cameras of one LiDAR share one ego-motion
    (``share_with``: the compensator of another camera), so that each cloud is registered once
    whatever the number of cameras. A :class:`~projfusion_core.motion.PoseEgoMotion` (TF
    odometry) is asked only by :meth:`compensate_view`, which runs after the cloud arrived, so
    that the odometry of the sweep's end has come in (and a cloud's arrival never waits on it).
    """

    def __init__(self, settings: MotionSettings | None = None,
                 estimator: EgoMotionEstimator | PoseEgoMotion | None = None,
                 share_with: "MotionCompensator | None" = None) -> None:
        self.settings = settings or MotionSettings()
        if share_with is not None:
            # another camera of the same LiDAR: one ego-motion (each cloud registered once),
            # one set of kept scans; the counters and the time offset stay this camera's
            self.estimator = share_with.estimator
            self._lock = share_with._lock
            self._seen = share_with._seen
            self._scans = share_with._scans
        else:
            if estimator is None and self.settings.mode == "tf":
                raise ValueError("motion compensation 'tf' needs a pose source (the LiDAR's "
                                 "poses in motion.odom_frame from TF); none was given")
            self.estimator = estimator or EgoMotionEstimator(
                min_range_m=self.settings.min_range_m)
            self._lock = threading.Lock()
            # the latest clouds the estimator saw: stamp ns → (its EgoMotion or None, the
            # problem)
            self._seen: OrderedDict[int, tuple[Any, str]] = OrderedDict()
            # the latest scans for accumulated views: stamp ns → (points, times s, rings or None)
            self._scans: OrderedDict[int, tuple[np.ndarray, np.ndarray, np.ndarray | None]] = \
                OrderedDict()
        self.compensated = 0
        self.not_compensated: dict[str, int] = {}
        self.last_reason = ""
        self.last_detail = ""
        self.last_speed_mps: float | None = None
        self._speeds: deque[float] = deque(maxlen=SPEED_HISTORY)

    def reset(self) -> None:
        """Forget the previous scans and the ego-motion (the counters stay; shared: for all)."""
        with self._lock:
            self.estimator.reset()
            self._seen.clear()
            self._scans.clear()

    def observe(self, points: np.ndarray, times: np.ndarray | None, cloud_stamp_ns: int) -> None:
        """Feed one arriving cloud to the ego-motion estimator (nothing with the mode ``off``).

        ``points`` (N, ≥3) metres, LiDAR frame; ``times`` (N,) s relative to ``cloud_stamp_ns``
        or None (from the azimuth; also for times that are not one per point). A cloud already
        seen (same stamp) is not registered again; with ``accumulate_scans`` > 1 it is kept
        (its rings labelled on it alone) for the views after it.
        """
        if not self.settings.enabled:
            return
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] < 3 or not len(pts):
            return
        if times is not None and np.asarray(times).reshape(-1).shape[0] != pts.shape[0]:
            times = None
        t = self.point_times(pts, times)
        self._remember(pts, t, None, int(cloud_stamp_ns))
        if not isinstance(self.estimator, PoseEgoMotion):   # poses are looked up when used,
            self._update(pts, t, int(cloud_stamp_ns))      # when the odometry has caught up

    def _remember(self, pts: np.ndarray, t: np.ndarray, rings: np.ndarray | None,
                  stamp_ns: int) -> None:
        """Keep a scan (its finite points) for the views that accumulate the scans before them."""
        keep = self.settings.accumulate_scans
        if keep <= 1:
            return
        with self._lock:
            if stamp_ns in self._scans:         # (observed already: its rings are labelled)
                return
        ok = np.isfinite(pts[:, :3]).all(axis=1) & np.isfinite(t)
        if rings is not None and np.asarray(rings).reshape(-1).shape[0] == pts.shape[0]:
            r = np.asarray(rings, dtype=np.int64).reshape(-1)[ok]
        else:                   # labelled on the scan alone (None: a cloud without rings)
            r = scan_rings(pts[ok])
        with self._lock:
            if stamp_ns in self._scans:
                return
            self._scans[stamp_ns] = (pts[ok], t[ok], r)
            while len(self._scans) > keep:
                self._scans.popitem(last=False)

    def earlier_scans(self, stamp_ns: int) -> list[tuple[int, np.ndarray, np.ndarray,
                                                         np.ndarray | None]]:
        """Return the kept scans just before ``stamp_ns``, newest first, for an accumulated view.

        At most ``accumulate_scans − 1``, each within :data:`ACCUMULATE_MAX_PERIODS` sweep
        periods of the one after it (a gap ends the run): (stamp ns, points, times s relative
        to that stamp, rings or None).
        """
        gap_ns = ACCUMULATE_MAX_PERIODS * self.settings.sweep_period_s * 1e9
        out = []
        with self._lock:
            stamps = sorted((s for s in self._scans if s < stamp_ns), reverse=True)
            last = stamp_ns
            for s in stamps[:self.settings.accumulate_scans - 1]:
                if last - s > gap_ns:
                    break
                out.append((s, *self._scans[s]))
                last = s
        return out

    def _update(self, pts: np.ndarray, t: np.ndarray, stamp_ns: int) -> tuple[Any, str]:
        """Return (EgoMotion | None, problem) of the cloud at ``stamp_ns``, registered once."""
        if isinstance(self.estimator, PoseEgoMotion):
            # poses at any time, nothing kept: looked up outside the lock, so that a cloud
            # arriving meanwhile (observe) does not wait on the odometry's lookups (compensate_view
            # is the only caller, one frame at a time)
            return self.estimator.update(pts, stamp_ns * 1e-9, t), self.estimator.last_problem
        with self._lock:
            if stamp_ns in self._seen:
                return self._seen[stamp_ns]
            if self._seen and stamp_ns < next(reversed(self._seen)):
                # older than the newest cloud registered (one arrived while this frame waited):
                # the latest ego-motion, without moving the estimator back in time
                last = self.estimator.last
                return last, "" if last is not None else self.estimator.last_problem
            motion = self.estimator.update(pts, stamp_ns * 1e-9, t)
            self._seen[stamp_ns] = (motion, self.estimator.last_problem)
            while len(self._seen) > SEEN_CLOUDS:
                self._seen.popitem(last=False)
            return self._seen[stamp_ns]

    def point_times(self, points: np.ndarray, times: np.ndarray | None) -> np.ndarray:
        """Return each point's time (N,) s relative to the cloud's stamp: ``times`` or azimuth's."""
        if times is not None:
            return np.asarray(times, dtype=np.float64).reshape(-1)
        s = self.settings
        return (azimuth_times(points, s.sweep_period_s, s.sweep_direction)
                - STAMP_POSITIONS[s.stamp_position] * s.sweep_period_s)

    def compensate_view(self, points: np.ndarray, times: np.ndarray | None,
                        cloud_stamp_ns: int, image_stamp_ns: int,
                        rings: np.ndarray | None = None) -> "CompensatedView":
        """Return the frame's view: its points moved to the image's stamp, or as they are.

        ``points`` (N, ≥3) metres, LiDAR frame, each at its own time; ``times`` (N,) seconds
        relative to ``cloud_stamp_ns`` (None: from the azimuth); ``rings`` (N,) or None (then
        labelled on the points as delivered, :func:`~projfusion_core.signal.depth_edges.
        scan_rings`: None for a cloud without scan rings). The view's ``reason`` is ``""``
        when the points were moved, else a
        :data:`NOT_COMPENSATED_REASONS` code (counted). The ego-motion estimator sees every
        cloud given here. With ``accumulate_scans`` > 1 the scans kept just before this one
        (:meth:`earlier_scans`) are moved to the same instant under the same twist and follow
        the frame's points; the view's rings are ``scan·SCAN_RING_STRIDE + ring``
        (``signal.depth_edges``: each scan's edges found on its own; None unless every scan
        has rings). With the mode ``off`` the points come back untouched (the same array) and
        nothing is counted. Not to be called from two threads at once (the pipeline's process
        lock); :meth:`observe` may run meanwhile.
        """
        if not self.settings.enabled:
            return CompensatedView(points, rings, "")
        pts = np.asarray(points)
        if times is not None and np.asarray(times).reshape(-1).shape[0] != pts.shape[0]:
            return CompensatedView(points, rings, self.skip(
                "bad_times", f"{np.asarray(times).size} times for {pts.shape[0]} points"))
        t = self.point_times(pts, times)
        stamp = int(cloud_stamp_ns)
        if rings is None:
            # labelled on the scan as delivered: a deskewed sparse scan's storage order no
            # longer reads as one sweep after another (16 beams at 15 m/s: 748 edges from the
            # raw scan's rings, 429 from the deskewed scan's own inference); a scan observe()
            # kept for accumulated views is labelled already (all of its points finite)
            with self._lock:
                kept = self._scans.get(stamp)
            rings = (kept[2] if kept is not None and len(kept[0]) == len(pts)
                     else scan_rings(pts))
        earlier = self.earlier_scans(stamp) if self.settings.accumulate_scans > 1 else []
        self._remember(pts, t, rings, stamp)
        motion, problem = self._update(pts, t, stamp)
        if motion is None:
            return CompensatedView(points, rings, self.skip(_reason(problem), problem))
        target = (int(image_stamp_ns) - stamp) * 1e-9 + self.settings.time_offset_s
        out = deskew(pts, t, target, motion.twist).astype(pts.dtype, copy=False)
        self.compensated += 1
        self.last_reason, self.last_detail = "", ""
        self.last_speed_mps = motion.speed
        self._speeds.append(motion.speed)
        if not earlier:
            return CompensatedView(out, rings, "")
        parts, ring_parts, cols = [out], [rings], pts.shape[1]
        for s_ns, p_k, t_k, r_k in earlier:
            moved = deskew(p_k, t_k + (s_ns - stamp) * 1e-9, target, motion.twist)
            view = np.zeros((len(moved), cols), dtype=pts.dtype)   # the frame's columns
            view[:, :min(cols, moved.shape[1])] = moved[:, :cols]
            parts.append(view)
            ring_parts.append(r_k)
        return CompensatedView(np.concatenate(parts), _offset_rings(ring_parts), "",
                               scans=len(parts))

    def skip(self, reason: str, detail: str) -> str:
        """Count a frame whose points are used as they are (``reason``); return ``reason``."""
        self.not_compensated[reason] = self.not_compensated.get(reason, 0) + 1
        self.last_reason, self.last_detail = reason, detail
        return reason

    def report(self) -> dict:
        """Return the counters: mode, offset, scans a view, frames (not) compensated, speeds."""
        speeds = np.asarray(self._speeds, dtype=np.float64)
        return {"compensation": self.settings.mode,
                "time_offset_s": self.settings.time_offset_s,
                "accumulate_scans": self.settings.accumulate_scans,
                "frames_compensated": self.compensated,
                "not_compensated": dict(self.not_compensated),
                "last_reason": self.last_reason, "last_detail": self.last_detail,
                "last_speed_mps": self.last_speed_mps,
                "median_speed_mps": float(np.median(speeds)) if speeds.size else None,
                "max_speed_mps": float(speeds.max()) if speeds.size else None}
