"""``CalibrationPipeline``: one synchronised frame in, one extrinsic estimate out.

The class (its ``_process`` is the per-frame dataflow), its default confidence
(:func:`default_confidence`) and :func:`camera_pipelines`, one pipeline per camera over one
network. See the package's docstring for the steps of a frame.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Any, Callable, Mapping

import numpy as np

from .data import Estimate, PipelineFrame, refinement_summary
from .factories import (base_calibrator, calibrator_for, fusion_from_params, load_calibrator,
                        load_network, needs_network)
from .fusion import Fusion, ThresholdFusion
from .motion import MotionCompensator, MotionSettings, PoseEgoMotion
from .stats import PipelineStats
from .validation import (check_transform, FrameRejected, ring_problem, usable_scan_times,
                         validate_frame, validate_image_content)
from ..conversions import Rectifier


def default_confidence(frame: PipelineFrame, result: Any) -> float:
    """Return the calibrator's own confidence (``CalibrationResult.confidence``)."""
    return float(result.confidence)


class CalibrationPipeline:
    """Owns the calibrator, the current and the accepted extrinsic, and the statistics.

    Args:
        calibrator: a ``projfusion_core.calibrator.Calibrator`` (or anything with its
            ``calibrate(image, points, K, T_init, steps)`` and ``config``).
        T_initial: 4×4 LiDAR → camera optical extrinsic to start from (and return to on reset).
        steps: refinement steps per frame.
        min_confidence: threshold of the default fusion.
        max_stamp_diff_s: largest |t_points − t_image| accepted (None: not checked).
        confidence_fn: ``(frame, CalibrationResult) -> float``; default: the calibrator's.
        fusion: an object with ``update(T, confidence, stamp_ns) -> T | None`` and ``reset()``;
            default :class:`ThresholdFusion` (``min_confidence``). One with ``bind_initial``
            (:class:`TemporalFusionAdapter`) is bound to ``T_initial``: its accepted extrinsic
            starts there and returns there on reset.
        camera_frame / lidar_frame: frame ids of the outputs; "" = the frame's own ids.
        motion: the :class:`~projfusion_core.compensation.MotionCompensator` of the frames'
            points (default: compensation off, the points as they are).

    The calibration of frame k starts from ``T_current``: the accepted extrinsic, or
    ``T_initial`` while none has been accepted — with a refiner, from its latest estimate
    (``T_estimate``, accepted or not) once there is one (``process(frame, T_init=...)`` starts
    one frame elsewhere). ``process`` is serialised internally; ``reset``, the properties and
    ``stats`` may be called from any thread at any time (the refiner's state is reset by the
    next ``process``, never under a running one).
    """

    def __init__(self, calibrator: Any, T_initial: np.ndarray | None = None, *, steps: int = 3,
                 min_confidence: float = 0.5, max_stamp_diff_s: float | None = 0.05,
                 confidence_fn: Callable[[PipelineFrame, Any], float] | None = None,
                 fusion: Fusion | None = None, rectifier: Rectifier | None = None,
                 camera_frame: str = "", lidar_frame: str = "", refiner: Any = None,
                 motion: MotionCompensator | None = None) -> None:
        self.calibrator = calibrator
        self.refiner = refiner
        #: with a refiner: nothing is accepted from a window of fewer views (``too_few_views``)
        self.min_views = 1
        if refiner is None and calibrator is None:
            raise ValueError("CalibrationPipeline: needs a calibrator, a refiner or both")
        T0 = np.eye(4) if T_initial is None else T_initial
        try:
            self._T_initial = check_transform(T0, "T_initial")
        except FrameRejected as exc:
            raise ValueError(f"T_initial: {exc.detail}") from None
        self.steps = int(steps)
        self.max_stamp_diff_s = max_stamp_diff_s
        self.confidence_fn = confidence_fn or default_confidence
        self.fusion: Fusion = fusion if fusion is not None else ThresholdFusion(min_confidence)
        if hasattr(self.fusion, "bind_initial"):
            self.fusion.bind_initial(self._T_initial.copy())
        self._min_confidence = float(min_confidence)
        self.rectifier = rectifier or Rectifier()
        self.camera_frame = camera_frame
        self.lidar_frame = lidar_frame
        self.motion = motion if motion is not None else MotionCompensator()
        self._lock = threading.RLock()
        self._process_lock = threading.Lock()
        self._generation = 0
        self._T_accepted: np.ndarray | None = None
        self._T_last_raw: np.ndarray | None = None
        self._T_estimate: np.ndarray | None = None   # the refinement's latest estimate
        self._refiner_generation = 0                  # the reset the refiner's state is of
        self._stats = PipelineStats()
        self._note_motion()
        self._latency_sum = 0.0
        self._latency_n = 0

    @classmethod
    def from_params(cls, params: Any, calibrator: Any = None,
                    pose_source: Callable[[float], np.ndarray] | None = None,
                    **kwargs: Any) -> "CalibrationPipeline":
        """Build a pipeline from a ``PipelineParams``.

        Loads the calibrator (:func:`load_calibrator`, with the ``confidence_hypotheses``
        wrapper unless ``refine.enabled``) unless one is given — a given one is used as it is
        (wrap it with :func:`with_confidence` for the fitted confidence). The fusion is
        :func:`fusion_from_params` unless ``fusion=`` is given; with ``refine.enabled`` the
        refiner is a ``projfusion_core.refine.WindowedCalibrator`` over the calibrator (none
        with ``refine.network: never``) unless ``refiner=`` is given. ``pose_source``: the
        LiDAR's pose ``T_odom_lidar`` (4×4) at a time in seconds (raising
        ``projfusion_core.motion.PoseLookupError``), needed by ``motion.compensation: tf``.
        """
        if calibrator is None:
            calibrator = load_calibrator(params)
        T_initial = params.initial_extrinsic_matrix()
        if kwargs.get("fusion") is None:
            kwargs["fusion"] = fusion_from_params(params, T_initial)
        if getattr(params, "refine_enabled", False) and kwargs.get("refiner") is None:
            from projfusion_core.refine.windowed import WindowedCalibrator
            network = None if params.refine_network == "never" else base_calibrator(calibrator)
            kwargs["refiner"] = WindowedCalibrator(network, params.refine_settings())
        if kwargs.get("motion") is None:
            settings = MotionSettings.from_params(params)
            estimator = None
            if settings.mode == "tf" and pose_source is not None:
                estimator = PoseEgoMotion(pose_source, span_s=settings.sweep_period_s)
            kwargs["motion"] = MotionCompensator(settings, estimator)
        pipe = cls(calibrator, T_initial, steps=params.steps,
                   min_confidence=params.min_confidence, max_stamp_diff_s=params.sync_slop_s,
                   camera_frame=params.camera_frame, lidar_frame=params.lidar_frame, **kwargs)
        pipe.min_views = int(getattr(params, "refine_min_views", 1))
        return pipe

    # ------------------------------------------------------------------ state
    @property
    def T_initial(self) -> np.ndarray:
        return self._T_initial.copy()

    @property
    def T_accepted(self) -> np.ndarray | None:
        """The accepted extrinsic, or None until one is accepted (and after ``reset``)."""
        with self._lock:
            return None if self._T_accepted is None else self._T_accepted.copy()

    @property
    def T_current(self) -> np.ndarray:
        """Where the next calibration starts: the accepted extrinsic, else the initial one."""
        with self._lock:
            T = self._T_initial if self._T_accepted is None else self._T_accepted
            return T.copy()

    @property
    def T_last_raw(self) -> np.ndarray | None:
        with self._lock:
            return None if self._T_last_raw is None else self._T_last_raw.copy()

    @property
    def min_confidence(self) -> float:
        return self._min_confidence

    @min_confidence.setter
    def min_confidence(self, value: float) -> None:
        value = float(value)
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"min_confidence must be in [0, 1], got {value}")
        self._min_confidence = value
        if hasattr(self.fusion, "min_confidence"):
            self.fusion.min_confidence = value

    @property
    def stats(self) -> PipelineStats:
        """A consistent copy of the counters."""
        with self._lock:
            return self._stats.copy()

    @property
    def T_estimate(self) -> np.ndarray | None:
        """The refinement's latest estimate (accepted or not; where its next update starts).

        None without a refiner or before its first estimate.
        """
        with self._lock:
            return None if self._T_estimate is None else self._T_estimate.copy()

    def configure_refinement(self, settings: Any, deadband_sigma: float | None = None,
                             min_views: int | None = None,
                             step_fraction: float | None = None) -> None:
        """Apply new ``RefineSettings`` to a running pipeline.

        Also a new gate deadband (``deadband_sigma``), least number of window views
        (``min_views``) and step fraction of the gate's moves (``step_fraction``) when given.
        """
        if self.refiner is None:
            return
        with self._process_lock:
            self.refiner.configure(settings)
            if deadband_sigma is not None and hasattr(self.fusion, "deadband_sigma"):
                self.fusion.deadband_sigma = float(deadband_sigma)
            if step_fraction is not None and hasattr(self.fusion, "step_fraction"):
                self.fusion.step_fraction = float(step_fraction)
            if min_views is not None:
                self.min_views = int(min_views)

    @property
    def min_points(self) -> int:
        if self.calibrator is None:
            return 1
        cfg = getattr(base_calibrator(self.calibrator), "config", None)
        try:
            return int(cfg.point_encoder.group_size)
        except AttributeError:
            return 1

    def reset(self) -> None:
        """Go back to the initial extrinsic: forget the accepted one and the fusion's history.

        A frame being calibrated meanwhile is discarded (``reset_during_calibration``).
        """
        with self._lock:
            self._generation += 1
            self._T_accepted = None
            self._T_last_raw = None
            self._T_estimate = None
            self._stats.last_stamp_ns = None
            self._stats.resets += 1
            self.fusion.reset()
            # the refiner is reset by the next process() (under the process lock: a frame
            # being refined right now must not see its window cleared under it)

    def observe_cloud(self, points: np.ndarray, times: np.ndarray | None,
                      stamp_ns: int) -> None:
        """Feed an arriving cloud to the motion compensation's ego-motion (no-op when off).

        ``points`` (N, ≥3) metres, LiDAR frame; ``times`` (N,) s relative to its header stamp
        ``stamp_ns`` (ns) or None. Call it for every cloud (the node's subscription, replay's
        reader): a frame calibrated later uses its cloud's ego-motion, which needs the cloud
        before it. Thread-safe.
        """
        self.motion.observe(points, times, stamp_ns)

    def record_rejection(self, reason: str, detail: str = "") -> None:
        """Count something rejected outside ``process`` (e.g. a message that failed to convert)."""
        with self._lock:
            self._stats.rejected[reason] = self._stats.rejected.get(reason, 0) + 1
            self._stats.last_error = f"{reason}: {detail}" if detail else reason

    # ------------------------------------------------------------------ processing
    def validate(self, frame: PipelineFrame) -> None:
        """Raise FrameRejected if the frame cannot be used (see :func:`validate_frame`)."""
        validate_frame(frame, self.max_stamp_diff_s, self.min_points)

    def _frame_ids(self, frame: PipelineFrame) -> tuple[str, str]:
        intr_frame = getattr(frame.intrinsics, "frame_id", "") if frame.intrinsics else ""
        cam = self.camera_frame or frame.camera_frame or intr_frame or "camera_optical"
        lidar = self.lidar_frame or frame.lidar_frame or "lidar"
        return cam, lidar

    def process(self, frame: PipelineFrame, T_init: np.ndarray | None = None) -> Estimate:
        """Calibrate one frame, starting from ``T_init`` (4×4 ``T_cl``) when given.

        Else from ``T_current`` (with a refiner: its latest estimate). ``T_init`` is for this
        frame only: ``T_initial`` stays as it is, while the fusion, the accepted extrinsic and
        the statistics update as for any frame — and with a refiner its result becomes the
        refinement's estimate, where the next frame starts.

        Never raises for bad input data: a rejected frame comes back as an ``Estimate`` with
        ``T_raw=None``, ``accepted=False`` and ``reason`` set (and is counted in
        ``stats.rejected``). A ``T_init`` that is not a finite rigid transform is the caller's
        error: ValueError, nothing counted.
        """
        if T_init is not None:
            try:
                T_init = check_transform(T_init, "T_init")
            except FrameRejected as exc:
                raise ValueError(f"T_init: {exc.detail}") from None
        with self._process_lock:
            return self._process(frame, T_init)

    def _process(self, frame: PipelineFrame, T_start: np.ndarray | None) -> Estimate:
        """One frame through the pipeline, step by step (under :meth:`process`'s lock)."""
        t0 = time.perf_counter()
        generation, T_init, steps = self._start_frame(T_start)
        est = self._new_estimate(frame, T_init)
        timings: dict[str, Any] = {}
        try:
            points, rings = self._validated_points(frame, timings, est)
            image, K, est.rectified = self._rectified_image(frame, timings)
            est.image_rect, est.points, est.K = image, points, K
            result = self._calibrate(image, points, K, frame.stamp_ns, T_init, steps, rings)
            self._note_reports(est, result, timings)
            T_raw, per_step = self._checked_estimate(result)
            conf = self._confidence(frame, result)
        except FrameRejected as rej:
            est.reason, est.detail = rej.reason, rej.detail
            est.timings = self._finish(t0, timings, rej.reason, None, rejected=rej)
            return est

        est.T_raw, est.confidence, est.per_step = T_raw, conf, per_step
        with self._lock:
            if generation != self._generation:
                return self._discard_across_reset(est, t0, timings)
            previous = self._keep_estimate(T_raw)
            views = est.refinement.get("frames") if self.refiner is not None else None
            few_views = views is not None and views < self.min_views
            accepted_T, update = self._fuse(est, frame, result, T_raw, conf, few_views)
            est.covariance = self._fusion_covariance()
            if accepted_T is not None:
                accepted_T = self._checked_fused(est, accepted_T)
            else:
                self._explain_refusal(est, update, conf, views, few_views)
            if accepted_T is not None:
                self._accept(est, accepted_T, previous)
            est.T_accepted = None if self._T_accepted is None else self._T_accepted.copy()
            est.timings = self._finish(t0, timings, est.reason, conf, accepted=est.accepted)
        return est

    def _start_frame(self, T_start: np.ndarray | None) -> tuple[int, np.ndarray, int]:
        """Count the frame; return (the reset generation, the 4×4 start extrinsic, steps).

        The start is ``T_start`` when given, else the refiner's latest estimate, else
        ``T_current``. A refiner whose state is of an earlier reset is reset first.
        """
        with self._lock:
            generation = self._generation
            if self.refiner is not None and self._refiner_generation != generation:
                self.refiner.reset()
                self._refiner_generation = generation
            if T_start is not None:
                T_init = T_start
            elif self.refiner is not None and self._T_estimate is not None:
                T_init = self._T_estimate.copy()
            else:
                T_init = self.T_current
            steps = self.steps
            self._stats.frames_processed += 1
        return generation, T_init, steps

    def _new_estimate(self, frame: PipelineFrame, T_init: np.ndarray) -> Estimate:
        """Return the frame's ``Estimate`` before anything is known: no estimate, not accepted."""
        cam, lidar = self._frame_ids(frame)
        intr = frame.intrinsics
        model = str(getattr(intr, "distortion_model", "") or "") if intr is not None else ""
        return Estimate(stamp_ns=frame.stamp_ns, T_init=T_init, T_raw=None, confidence=None,
                        accepted=False, T_accepted=self.T_accepted, camera_frame=cam,
                        lidar_frame=lidar, camera_model=model)

    def _validated_points(self, frame: PipelineFrame, timings: dict,
                          est: Estimate) -> tuple[np.ndarray, np.ndarray | None]:
        """Validate the frame and its order; return its usable points and their rings.

        Points N×3+ (metres, LiDAR frame); rings (N,) int64, one per returned point, or None
        when the frame brings none or they are not rings (:meth:`_frame_rings`). Adds
        ``validate_ms`` to ``timings``; FrameRejected when the frame cannot be used. With
        motion compensation on the points are moved to the image's stamp (:meth:`_compensated`,
        ``motion_ms``).
        """
        tv = time.perf_counter()
        self.validate(frame)
        self._check_order(frame)
        rings = self._frame_rings(frame, est)
        times = frame.point_times if self.motion.settings.enabled else None
        bad_times = ""
        if times is not None and np.asarray(times).reshape(-1).shape[0] != len(frame.points):
            bad_times = (f"{np.asarray(times).size} point times for {len(frame.points)} "
                         "points")
            times = None
        points, rings, times = usable_scan_times(frame.points, rings, times)
        timings["validate_ms"] = (time.perf_counter() - tv) * 1e3
        if self.motion.settings.enabled:
            tm = time.perf_counter()
            points, rings = self._compensated(frame, points, times, bad_times, est, rings)
            timings["motion_ms"] = (time.perf_counter() - tm) * 1e3
        return points, rings

    def _compensated(self, frame: PipelineFrame, points: np.ndarray, times: np.ndarray | None,
                     bad_times: str, est: Estimate,
                     rings: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """Return the view: ``points`` moved to the image's stamp, and their rings.

        (As they are when not compensated, the reason counted.)

        ``times``: (N,) s relative to the cloud's stamp, one per point of ``points`` (None:
        from the azimuth); ``bad_times``: why the frame's times could not be used ("" = they
        could), counted as ``bad_times`` and the frame left as it is. With
        ``lidar.accumulate_scans`` > 1 the view holds the scans before it too
        (``MotionCompensator.compensate_view``); ``est.motion["scans"]`` says how many.
        """
        scans = 1
        if bad_times:
            reason = self.motion.skip("bad_times", bad_times)
        else:
            view = self.motion.compensate_view(points, times, frame.cloud_stamp,
                                               frame.stamp_ns, rings)
            points, rings, reason, scans = view.points, view.rings, view.reason, view.scans
        est.motion = {"compensated": not reason, "reason": reason,
                      "speed_mps": None if reason else self.motion.last_speed_mps,
                      "scans": scans}
        with self._lock:
            self._note_motion()
        return points, rings

    def _note_motion(self) -> None:
        """Copy the motion compensator's counters into the stats (under ``_lock``)."""
        r, s = self.motion.report(), self._stats
        s.motion_compensation, s.motion_time_offset_s = r["compensation"], r["time_offset_s"]
        s.motion_compensated = r["frames_compensated"]
        s.motion_not_compensated = dict(r["not_compensated"])
        s.motion_last_reason = r["last_reason"]
        s.motion_last_speed_mps = r["last_speed_mps"]
        s.motion_median_speed_mps = r["median_speed_mps"]
        s.motion_max_speed_mps = r["max_speed_mps"]

    def _frame_rings(self, frame: PipelineFrame, est: Estimate) -> np.ndarray | None:
        """Return the frame's rings when they are the scan's (:func:`ring_problem`), else None.

        Notes what was not used (the conversion's ``cloud_notes`` and the ring check's) on
        ``est.cloud_notes`` and counts them in ``stats.cloud_notes``; the frame is used either
        way (without rings the refinement infers them from the points).
        """
        notes = dict(frame.cloud_notes or {})
        rings = frame.rings
        if rings is not None:
            code, detail = ring_problem(frame.points, rings, frame.ring_source or "field")
            if code:
                notes[code] = detail
                rings = None
            else:
                est.ring_source = frame.ring_source or "field"
        if notes:
            est.cloud_notes = notes
            with self._lock:
                counts = self._stats.cloud_notes
                for code in notes:
                    counts[code] = counts.get(code, 0) + 1
        return rings

    def _rectified_image(self, frame: PipelineFrame,
                         timings: dict) -> tuple[np.ndarray, np.ndarray, bool]:
        """Return the image the network sees, its 3×3 K and whether it was rectified.

        Rectified (undistorted with the CameraInfo's model) when ``D`` ≠ 0, counted in
        ``stats.rectified``. Adds ``rectify_ms`` to ``timings`` when it rectifies;
        FrameRejected when rectification fails or leaves nothing in view.
        """
        image = np.asarray(frame.image)
        intr = frame.intrinsics
        if intr.has_distortion:
            tr = time.perf_counter()
            try:
                image = self.rectifier.rectify(image, intr)
            except Exception as exc:  # noqa: BLE001 - cv2 raises its own error types
                raise FrameRejected("rectification_failed", str(exc)) from None
            validate_image_content(image)  # implausible D can leave nothing in view
            timings["rectify_ms"] = (time.perf_counter() - tr) * 1e3
            with self._lock:
                self._stats.rectified += 1
        K = np.asarray(intr.K, dtype=np.float64)
        return image, K, bool(intr.has_distortion)

    def _calibrate(self, image: np.ndarray, points: np.ndarray, K: np.ndarray, stamp_ns: int,
                   T_init: np.ndarray, steps: int, rings: np.ndarray | None = None) -> Any:
        """Return the refiner's update (or the calibrator's result) from the 4×4 ``T_init``.

        ``rings`` (one per point, or None) go to the refiner's evidence (the network uses
        x, y, z only). Its errors are FrameRejected (``non_finite_transform``,
        ``no_evidence``, ``calibration_error``).
        """
        try:
            if self.refiner is not None:
                return self.refiner.update(image, points, K, stamp_ns, T_init, steps=steps,
                                           rings=rings)
            return self.calibrator.calibrate(image, points, K, T_init, steps=steps)
        except FloatingPointError as exc:
            raise FrameRejected("non_finite_transform", str(exc)) from None
        except Exception as exc:  # noqa: BLE001 - a bad frame must never kill the caller
            if type(exc).__name__ == "NoEvidence":
                raise FrameRejected("no_evidence", str(exc)) from None
            raise FrameRejected("calibration_error", f"{type(exc).__name__}: {exc}") from None

    def _note_reports(self, est: Estimate, result: Any, timings: dict) -> None:
        """Copy the result's timings, refinement summary and confidence features."""
        timings.update(getattr(result, "timings", {}) or {})
        if self.refiner is not None:
            est.refinement = refinement_summary(result)
            est.confidence_features = dict(result.features)
        features = timings.pop("confidence_features", None)
        if isinstance(features, dict):
            est.confidence_features = dict(features)

    def _checked_estimate(self, result: Any) -> tuple[np.ndarray, list[np.ndarray]]:
        """Return the result's 4×4 extrinsic and one per step, each checked finite and rigid."""
        T_raw = check_transform(result.T_cl, "the estimated extrinsic")
        reported = getattr(result, "per_step", None)
        per_step = ([check_transform(T, f"the extrinsic after step {k + 1}")
                     for k, T in enumerate(reported)]
                    if reported is not None and len(reported) else [T_raw.copy()])
        return T_raw, per_step

    def _confidence(self, frame: PipelineFrame, result: Any) -> float:
        """Return ``confidence_fn``'s confidence, clipped to [0, 1]; FrameRejected if not finite."""
        try:
            conf = float(self.confidence_fn(frame, result))
        except Exception as exc:  # noqa: BLE001
            raise FrameRejected("non_finite_confidence",
                                f"confidence_fn raised {type(exc).__name__}: {exc}") from None
        if not math.isfinite(conf):
            raise FrameRejected("non_finite_confidence", f"confidence is {conf}")
        return min(1.0, max(0.0, conf))

    def _discard_across_reset(self, est: Estimate, t0: float, timings: dict) -> Estimate:
        """Drop an estimate calibrated across a reset (``reset_during_calibration``)."""
        est.T_raw, est.per_step = None, []  # calibrated across a reset: drop it
        est.T_accepted = self.T_accepted
        est.reason = "reset_during_calibration"
        est.detail = "~/reset was called while this frame was calibrated"
        est.timings = self._finish(t0, timings, est.reason, None,
                                   rejected=FrameRejected(est.reason, est.detail))
        return est

    def _keep_estimate(self, T_raw: np.ndarray) -> np.ndarray:
        """Keep the 4×4 estimate (the refiner's next start); return the accepted one so far."""
        self._T_last_raw = T_raw.copy()
        previous = self._T_initial if self._T_accepted is None else self._T_accepted
        if self.refiner is not None:
            self._T_estimate = T_raw.copy()
        return previous

    def _fuse(self, est: Estimate, frame: PipelineFrame, result: Any, T_raw: np.ndarray,
              conf: float, few_views: bool) -> tuple[np.ndarray | None, Any]:
        """Give the estimate to the fusion; return (the extrinsic to accept or None, its update).

        Sets ``est.fusion_reason``. An estimate of too few views never reaches the gate.
        """
        if few_views:  # the gate does not see it: one view's edges do not fix an extrinsic
            accepted_T, update = None, None
            est.fusion_reason = "too_few_views"
        else:
            if getattr(self.fusion, "takes_covariance", False):
                # a move must be backed by the window's views (not the newest one alone)
                support = getattr(self.refiner, "supports", None)
                accepted_T = self.fusion.update(T_raw.copy(), conf, frame.stamp_ns,
                                                covariance=getattr(result, "covariance", None),
                                                support=support)
            else:
                accepted_T = self.fusion.update(T_raw.copy(), conf, frame.stamp_ns)
            update = getattr(self.fusion, "last_update", None)
            reason = getattr(update, "reason", None)
            est.fusion_reason = reason if reason else (
                "accepted" if accepted_T is not None
                else getattr(self.fusion, "last_reason", "") or "not_accepted")
        return accepted_T, update

    def _fusion_covariance(self) -> np.ndarray | None:
        """Return the fusion's 6×6 ``last_covariance`` (x y z rot_x rot_y rot_z), if finite."""
        cov = getattr(self.fusion, "last_covariance", None)
        if cov is not None:
            cov = np.array(cov, dtype=np.float64).reshape(6, 6)
            return cov if np.all(np.isfinite(cov)) else None
        return None

    def _checked_fused(self, est: Estimate, accepted_T: np.ndarray) -> np.ndarray | None:
        """Return the fused 4×4 extrinsic when finite and rigid, else None (``fusion_<reason>``)."""
        try:
            return check_transform(accepted_T, "the fused extrinsic")
        except FrameRejected as bad:
            est.reason, est.detail = "fusion_" + bad.reason, bad.detail
            return None

    def _explain_refusal(self, est: Estimate, update: Any, conf: float, views: int | None,
                         few_views: bool) -> None:
        """Set ``est.reason`` and ``est.detail`` of an estimate the fusion did not accept."""
        if few_views:
            est.reason = "too_few_views"
            est.detail = (f"{views} view(s) in the window; refine.min_views {self.min_views} "
                          "needed before anything is accepted")
        else:
            est.reason = getattr(self.fusion, "last_reason", "") or "not_accepted"
            if est.reason == "low_confidence":
                est.detail = f"confidence {conf:.3f} < min_confidence {self.min_confidence:g}"
            elif est.reason == "views_disagree":
                sup = getattr(self.refiner, "last_support", None) or {}
                est.detail = (f"the move is backed by {100 * sup.get('fraction', 0.0):.0f} % "
                              f"of the window's {sup.get('views', 0)} views (score change "
                              f"without the newest {sup.get('gain_without_newest', 0.0):+.3g}"
                              "); a move needs half of them and more than the newest view")
            elif update is not None and est.reason in ("too_few_estimates", "no_agreement"):
                need = getattr(getattr(self.fusion, "fusion", None), "min_agree", "?")
                est.detail = (f"{update.window} estimates in the window, {update.agree} "
                              f"agreeing with its mean; {need} needed")

    def _accept(self, est: Estimate, accepted_T: np.ndarray, previous: np.ndarray) -> None:
        """Make the 4×4 ``accepted_T`` the accepted extrinsic; ``changed`` if it moved."""
        self._T_accepted = accepted_T
        est.accepted = True
        est.reason = ""
        est.changed = not np.array_equal(previous, accepted_T)

    def _check_order(self, frame: PipelineFrame) -> None:
        """Reject a frame older than the previous one (``out_of_order``).

        The stream then continues from the new (older) stamps, with the fusion's history
        forgotten.
        """
        with self._lock:
            last = self._stats.last_stamp_ns
            self._stats.last_stamp_ns = frame.stamp_ns
            if last is not None and frame.stamp_ns < last:
                # forget the history, keep the accepted extrinsic (as the pipeline does)
                getattr(self.fusion, "forget_window", self.fusion.reset)()
                if self.refiner is not None:   # a new recording: its views, not the estimate
                    self.refiner.reset()
                raise FrameRejected("out_of_order",
                                    f"stamp went back by {(last - frame.stamp_ns) * 1e-9:.3f} s")

    def _finish(self, t0: float, timings: dict, reason: str, conf: float | None, *,
                accepted: bool = False, rejected: FrameRejected | None = None) -> dict:
        latency = (time.perf_counter() - t0) * 1e3
        timings = dict(timings)
        timings["pipeline_ms"] = latency
        with self._lock:
            s = self._stats
            s.last_reason = reason
            if rejected is not None:
                s.rejected[rejected.reason] = s.rejected.get(rejected.reason, 0) + 1
                s.last_error = str(rejected)
                return timings
            s.estimates += 1
            s.last_confidence = conf
            if accepted:
                s.accepted += 1
            else:
                s.not_accepted[reason] = s.not_accepted.get(reason, 0) + 1
            s.last_latency_ms = latency
            self._latency_sum += latency
            self._latency_n += 1
            s.mean_latency_ms = self._latency_sum / self._latency_n
            s.max_latency_ms = (latency if s.max_latency_ms is None
                                else max(s.max_latency_ms, latency))
        return timings


def camera_pipelines(params_by_camera: Mapping[str, Any],
                     pose_source: Callable[[float], np.ndarray] | None = None
                     ) -> dict[str, "CalibrationPipeline"]:
    """Build one pipeline per camera over one network (loaded once, when any camera needs it).

    ``params_by_camera`` as :func:`ros2_projfusion.params.camera_params` gives it; every
    camera's ``checkpoint``, ``device`` and ``precision`` are the node's. Each pipeline keeps
    its own fusion and refinement windows; callers run them one at a time (the network is
    shared). ``pose_source``: as in :meth:`CalibrationPipeline.from_params`, for them all. The
    cameras share one ego-motion of the LiDAR (``MotionCompensator(share_with=...)``): each
    cloud is registered once, not once a camera.
    """
    wanting = [p for p in params_by_camera.values() if needs_network(p)]
    network = load_network(wanting[0]) if wanting else None
    pipelines: dict[str, CalibrationPipeline] = {}
    first = None
    for name, p in params_by_camera.items():
        motion = (None if first is None else
                  MotionCompensator(MotionSettings.from_params(p), share_with=first.motion))
        pipelines[name] = CalibrationPipeline.from_params(
            p, calibrator=calibrator_for(p, network), pose_source=pose_source, motion=motion)
        first = first or pipelines[name]
    return pipelines
