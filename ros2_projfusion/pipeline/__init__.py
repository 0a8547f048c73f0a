"""The calibration pipeline: one synchronised frame in, one extrinsic estimate out.

The one copy of the frame → estimate logic, shared by the live node (``calibration_node``,
``camera_channel``) and the offline replay runner (``replay``). No rclpy here: inputs are
numpy arrays and :class:`~ros2_projfusion.conversions.CameraIntrinsics`, outputs are
:class:`Estimate` objects.

Per frame (:meth:`CalibrationPipeline.process`):

1. validation (:func:`validate_frame`): a frame that cannot be used raises
   :class:`FrameRejected` with a short ``reason`` code (see :data:`REJECT_REASONS`);
   :meth:`CalibrationPipeline.process` catches it, counts it and returns an ``Estimate`` with
   ``T_raw=None, accepted=False, reason=<code>``;
   with ``motion.compensation`` on, the usable points are then moved to the image's stamp
   (:class:`MotionCompensator`; a frame whose ego-motion is unknown keeps its points, counted);
2. rectification when the camera has distortion (``conversions.Rectifier``, maps cached);
3. calibration by the ``Calibrator``, starting from the current extrinsic (or the ``T_init``
   given to :meth:`CalibrationPipeline.process`);
4. a confidence (``confidence_fn(frame, result) -> float``; default: the calibrator's, which
   for a ``projfusion_core.confidence.ConfidenceEstimator`` — :func:`load_calibrator` with
   ``confidence_hypotheses`` > 1 — is the fitted confidence of K hypotheses and the alignment
   signal, computed on the rectified image);
5. temporal fusion / gating (``fusion.update(T, confidence, stamp_ns) -> T_accepted | None``;
   :class:`ThresholdFusion`: accept when confidence ≥ ``min_confidence``;
   :class:`TemporalFusionAdapter`: ``projfusion_core.fusion.TemporalFusion`` — a robust
   sliding-window mean with hysteresis and a rate limit, starting at ``T_initial``; it is what
   :meth:`CalibrationPipeline.from_params` builds when ``fusion.window_size`` > 1).

No non-finite (or non-rigid) transform ever leaves: such a result is rejected with a reason.

One concept a file (each imports only those above it):

* ``data.py``: what goes in and out — :class:`PipelineFrame`, :class:`Estimate`,
  :func:`refinement_summary` (``Estimate.refinement``);
* ``validation.py``: what a frame must satisfy — :data:`REJECT_REASONS`,
  :class:`FrameRejected`, :func:`message_error_reason`, the checks of intrinsics, image,
  points and stamps (:func:`validate_frame`, :func:`usable_points`, ...) and their limits,
  :func:`check_transform`;
* ``fusion.py``: how an estimate reaches ``~/extrinsic`` — the :class:`Fusion` protocol,
  :class:`ThresholdFusion`, :class:`TemporalFusionAdapter`, :class:`RefinementGateAdapter`,
  :data:`PRIOR_COVARIANCE`;
* ``motion.py``: moving a frame's points to its image's stamp — :class:`MotionCompensator`
  (ego-motion by scan-to-scan registration, ``motion.compensation``), :class:`MotionSettings`;
* ``stats.py``: the counters, :class:`PipelineStats`;
* ``factories.py``: building from a ``PipelineParams`` — the network (:func:`load_network`),
  the calibrator (:func:`load_calibrator`, :func:`with_confidence`, :func:`base_calibrator`)
  and the fusion (:func:`fusion_from_params`);
* ``core.py``: :class:`CalibrationPipeline` itself (``from_params``; ``_process`` is the
  per-frame dataflow), :func:`default_confidence`, and :func:`camera_pipelines` (one pipeline
  per camera over one network).

Import the names from the package (``from ros2_projfusion.pipeline import ...``).
"""
from .core import CalibrationPipeline, camera_pipelines, default_confidence
from .data import Estimate, PipelineFrame, refinement_summary
from .factories import (base_calibrator, calibrator_for, fusion_from_params, load_calibrator,
                        load_network, needs_network, with_confidence)
from .fusion import (Fusion, FUSION_ACCEPT_REASONS, FUSION_REFUSE_REASONS, PRIOR_COVARIANCE,
                     RefinementGateAdapter, TemporalFusionAdapter, ThresholdFusion)
from .motion import MotionCompensator, MotionSettings, NOT_COMPENSATED_REASONS
from .stats import PipelineStats
from .validation import (check_transform, CLIPPED_FRACTION, DARK_LEVEL, EXPOSURE_FRACTION,
                         FrameRejected, MAX_RANGE_M, message_error_reason, MIN_GREY_STD,
                         MIN_SCAN_CONTINUITY, MIN_SCAN_POINTS, MIN_STRUCTURE_RATIO,
                         REJECT_REASONS, structure_ratio, usable_points, validate_frame,
                         validate_image, validate_image_content, validate_intrinsics,
                         validate_points, WHITE_LEVEL)

__all__ = ["FrameRejected", "PipelineFrame", "Estimate", "PipelineStats", "Fusion",
           "ThresholdFusion", "TemporalFusionAdapter", "RefinementGateAdapter",
           "CalibrationPipeline", "REJECT_REASONS",
           "FUSION_ACCEPT_REASONS", "FUSION_REFUSE_REASONS", "validate_intrinsics",
           "validate_image", "validate_image_content", "validate_points", "usable_points",
           "validate_frame", "check_transform",
           "message_error_reason", "default_confidence", "load_calibrator",
           "with_confidence", "fusion_from_params", "base_calibrator", "refinement_summary",
           # public before the split too, used by other modules and tests
           "camera_pipelines", "calibrator_for", "load_network", "needs_network",
           "PRIOR_COVARIANCE", "structure_ratio", "CLIPPED_FRACTION", "DARK_LEVEL",
           "EXPOSURE_FRACTION", "MAX_RANGE_M", "MIN_GREY_STD", "MIN_SCAN_CONTINUITY",
           "MIN_SCAN_POINTS", "MIN_STRUCTURE_RATIO", "WHITE_LEVEL",
           "MotionCompensator", "MotionSettings", "NOT_COMPENSATED_REASONS"]
