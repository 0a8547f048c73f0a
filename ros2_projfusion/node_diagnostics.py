"""One camera's ``/diagnostics`` status as pure functions of what its channel observed.

The channel (:mod:`ros2_projfusion.camera_channel`) reads a :class:`ChannelSnapshot` (its
pipeline's counters, the synchroniser's, the last estimate, the input ages, the resolved
topics, ...) and :func:`channel_health` (:mod:`.health` on that snapshot's inputs) gives the
level and message; :func:`diagnostic_report` turns them into the plain fields of a
``diagnostic_msgs/DiagnosticStatus`` — name, level, message, hardware id and the ordered
(key, value) pairs, values already formatted as strings. The rclpy message is built from a
:class:`DiagnosticReport` by :func:`ros2_projfusion.messages.diagnostic_status_msg`.

No rclpy here: plain data in, plain data out.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Collection, Mapping

import numpy as np

from .conversions import matrix_to_transform_fields
from .health import health, HealthMonitor
from .params import PipelineParams
from .pipeline import base_calibrator, Estimate, PipelineStats

__all__ = ["INPUTS", "WATCHED_INPUTS", "ChannelSnapshot", "DiagnosticReport", "input_ages",
           "stale_message", "last_rejected_reason", "last_gate_reason", "channel_health",
           "ring_source", "network_precision", "output_frames", "diagnostic_values",
           "diagnostic_value", "status_name", "hardware_id", "diagnostic_report"]

#: the inputs of a camera, in the order /diagnostics lists them (``received.*``, ``age_s.*``)
INPUTS = ("image", "camera_info", "points")
#: the inputs whose silence for ``stale_after_s`` makes the status STALE
WATCHED_INPUTS = ("image", "points")


@dataclass(frozen=True)
class ChannelSnapshot:
    """What one camera's DiagnosticStatus is made of, read from its channel at one time.

    Attributes:
        node_name: the node's name (``projfusion_calibrator`` unless renamed).
        camera: the camera's name in ``cameras``; ``""`` for the single camera.
        params: this camera's parameters.
        stats: the pipeline's counters (a consistent copy).
        sync: the synchroniser's counters by name.
        last: the last estimate (None before the first frame).
        fusion_update: the fusion's ``last_update`` (``window``, ``inliers``, ``agree``) or None.
        received: messages received by input (``image``, ``camera_info``, ``points``).
        ages: seconds since the latest message of each input (since the start when none came).
        seen: the inputs of which at least one message arrived.
        published: messages published by output (``extrinsic_raw``, ``extrinsic``, ...).
        T_current: the 4×4 ``T_cl`` the pipeline calibrates from now (LiDAR → camera, metres).
        accepted_any: an extrinsic has been accepted.
        precision: the network's (precision, reason), None without a network that says.
        frame_ids: frame ids of the latest image and point cloud that passed (``image``,
            ``points``).
        topics: the resolved ``image_topic``, ``camera_info_topic`` and ``points_topic``.
        rates: (estimates per second, images per second) over the health window, or None.
    """

    node_name: str
    camera: str
    params: PipelineParams
    stats: PipelineStats
    sync: Mapping[str, int]
    last: Estimate | None
    fusion_update: Any
    received: Mapping[str, int]
    ages: Mapping[str, float]
    seen: Collection[str]
    published: Mapping[str, int]
    T_current: np.ndarray
    accepted_any: bool
    precision: tuple[str, str] | None
    frame_ids: Mapping[str, str]
    topics: Mapping[str, str]
    rates: tuple[float | None, float | None]


@dataclass(frozen=True)
class DiagnosticReport:
    """The plain fields of one ``diagnostic_msgs/DiagnosticStatus``.

    ``level``: OK 0, WARN 1, ERROR 2, STALE 3 (:mod:`.health`); ``values``: ordered
    (key, value) pairs, the values formatted by :func:`diagnostic_value`.
    """

    level: int
    name: str
    message: str
    hardware_id: str
    values: list[tuple[str, str]]


def input_ages(received_at: Mapping[str, float], started_at: float,
               now: float) -> dict[str, float]:
    """Seconds since the latest message of each input; since ``started_at`` for one not seen.

    ``received_at``, ``started_at`` and ``now`` are monotonic times in seconds.
    """
    return {k: now - received_at.get(k, started_at) for k in INPUTS}


def _input_name(kind: str) -> str:
    return "point cloud" if kind == "points" else kind


def stale_message(ages: Mapping[str, float], seen: Collection[str], stale_after_s: float) -> str:
    """Return the STALE message, "" while the image and the point cloud are fresh.

    ``ages`` in seconds (:func:`input_ages`); an input not in ``seen`` is "received yet".
    """
    stale = [k for k in WATCHED_INPUTS if ages[k] > stale_after_s]
    if not stale:
        return ""
    return "; ".join(f"no {_input_name(k)} for {ages[k]:.1f} s" if k in seen
                     else f"no {_input_name(k)} received yet"
                     for k in stale) + f" (stale_after_s {stale_after_s:g})"


def last_rejected_reason(last: Estimate | None) -> str:
    """Why the last frame was rejected ("" when it gave an estimate, or there was none)."""
    return last.reason if last is not None and last.rejected else ""


def last_gate_reason(last: Estimate | None) -> str:
    """Why the last estimate was not accepted ("" when it was, or the frame was rejected)."""
    return last.reason if last is not None and not last.rejected and not last.accepted else ""


def channel_health(monitor: HealthMonitor, now: float, *, ages: Mapping[str, float],
                   seen: Collection[str], params: PipelineParams, frames_processed: int,
                   last: Estimate | None, accepted_any: bool) -> tuple[int, str]:
    """Return the level and message of a camera (:func:`ros2_projfusion.health.health`).

    ``now``: monotonic seconds, the clock of ``monitor``; ``ages`` and ``seen`` as for
    :func:`stale_message`.
    """
    return health(monitor, now, stale=stale_message(ages, seen, params.stale_after_s),
                  period_s=params.period_s, frames_processed=frames_processed,
                  last_rejected_reason=last_rejected_reason(last),
                  last_gate_reason=last_gate_reason(last), accepted_any=accepted_any)


def ring_source(last: Estimate | None) -> str:
    """Where the latest frame's rings came from: ``field``, ``rows`` or ``inferred``.

    ``field`` / ``rows``: the cloud's ring field / an organised cloud's rows reached the
    refinement; ``inferred``: the refinement inferred them from the points (the cloud told
    none, or ``cloud_notes`` say why they were not used); "" before the first frame and for
    a frame rejected before its rings were looked at.
    """
    if last is None:
        return ""
    if last.ring_source:
        return last.ring_source
    return "" if last.rejected and not last.cloud_notes else "inferred"


def network_precision(calibrator: Any) -> tuple[str, str] | None:
    """Return the (precision, reason) of the network behind ``calibrator``, if it has one."""
    network = base_calibrator(calibrator)
    if network is None or not hasattr(network, "precision"):
        return None
    return network.precision, getattr(network, "precision_reason", "")


def output_frames(params: PipelineParams, frame_ids: Mapping[str, str]) -> tuple[str, str]:
    """Return the (camera, LiDAR) frames: the parameters', else the latest messages'."""
    return (params.camera_frame or frame_ids.get("image", ""),
            params.lidar_frame or frame_ids.get("points", ""))


def _numbers(values: Any, fmt: str) -> str:
    return " ".join(format(v, fmt) for v in values)


def diagnostic_values(s: ChannelSnapshot) -> list[tuple[str, Any]]:
    """Return the (key, raw value) pairs of a camera's status, in their published order.

    Counters, latencies (ms), the fusion's and the refinement's state (standard deviations in
    metres and degrees), rejections by reason, the LiDAR's scan structure (``ring_source``:
    :func:`ring_source` of the latest frame; ``cloud_notes.<code>``: frames whose cloud's ring
    field or intensity was not used, by ``pipeline.validation.CLOUD_NOTES`` code), inputs
    (``age_s.*``: seconds, None if never received), outputs, the synchroniser, the current
    ``T_cl`` (x y z qx qy qz qw), the network's precision, frames, topics and rates (Hz);
    after the first frame, the rectification: ``rectification.camera_model`` (the latest
    CameraInfo's distortion model), ``rectification.ran`` (the latest frame's image was
    undistorted: its ``D`` ≠ 0) and ``rectification.frames`` (frames undistorted so far).
    Last, the motion compensation: ``motion.compensation`` (the mode), ``motion.compensated``
    (frames whose points were moved to the image's stamp), ``motion.ego_speed_mps`` (the latest
    compensated frame's ego speed, m/s; None before one), ``motion.median_speed_mps``,
    ``motion.max_speed_mps``, ``motion.time_offset_s`` (s, the offset used),
    ``motion.last_reason`` (why the latest frame was not compensated, "" when it was) and
    ``motion.not_compensated.<code>`` (frames left as they are, by reason).
    """
    st, p, last = s.stats, s.params, s.last
    dropped = (s.sync.get("unmatched_dropped", 0) + s.sync.get("queue_overflow", 0)
               + s.sync.get("late", 0) + s.sync.get("superseded", 0))
    values: list[tuple[str, Any]] = [
        ("frames_processed", st.frames_processed), ("estimates", st.estimates),
        ("accepted", st.accepted), ("rejected", st.rejected_total), ("dropped", dropped),
        ("last_confidence", st.last_confidence), ("min_confidence", p.min_confidence),
        ("last_reason", st.last_reason), ("last_error", st.last_error),
        ("latency_ms.last", st.last_latency_ms), ("latency_ms.mean", st.mean_latency_ms),
        ("latency_ms.max", st.max_latency_ms), ("resets", st.resets),
        ("confidence_hypotheses", p.confidence_hypotheses),
        ("fusion.window_size", p.fusion_window_size),
        ("fusion.last_reason", last.fusion_reason if last is not None else ""),
    ]
    update = s.fusion_update
    if update is not None:
        values += [("fusion.window", update.window), ("fusion.inliers", update.inliers),
                   ("fusion.agree", update.agree)]
    ref = last.refinement if last is not None else {}
    if ref:
        values += [("refine.window_frames", ref["frames"]),
                   ("refine.window_size", p.refine_window_size),
                   ("refine.last_outcome", ref["outcome"]),
                   ("refine.std_xyz_m", _numbers(ref["std_xyz_m"], ".4g")),
                   ("refine.std_rot_deg", _numbers(ref["std_rot_deg"], ".4g")),
                   ("refine.constrained_xyz_rxyz",
                    " ".join("1" if c else "0" for c in ref["constrained"])),
                   ("refine.last_gain", ref["gain"]),
                   ("refine.network_asked", ref["network_asked"]),
                   ("refine.network_taken", ref["network_taken"]),
                   ("refine.looked_off", ref["looked_off"]),
                   ("refine.rotation_only", ref["rotation_only"]),
                   ("refine.confidence_capped", ref.get("confidence_capped", ""))]
    if last is not None and last.covariance is not None:
        d = np.sqrt(np.clip(np.diag(last.covariance), 0.0, None))
        values += [("extrinsic.std_xyz_m", _numbers(d[:3], ".4g")),
                   ("extrinsic.std_rot_deg", _numbers(np.degrees(d[3:]), ".4g"))]
    values += [(f"rejected.{k}", v) for k, v in sorted(st.rejected.items())]
    values += [(f"not_accepted.{k}", v) for k, v in sorted(st.not_accepted.items())]
    values.append(("ring_source", ring_source(last)))
    values += [(f"cloud_notes.{k}", v) for k, v in sorted(st.cloud_notes.items())]
    values += [(f"received.{k}", v) for k, v in s.received.items()]
    values += [(f"age_s.{k}", s.ages[k] if k in s.seen else None) for k in s.ages]
    values += [(f"published.{k}", v) for k, v in s.published.items()]
    values += [(f"sync.{k}", v) for k, v in sorted(s.sync.items())]
    try:
        t, q = matrix_to_transform_fields(s.T_current)
        values.append(("extrinsic.xyz_qxyzw", _numbers((*t, *q), ".6f")))
    except ValueError:  # pragma: no cover - T_current is always checked
        pass
    values.append(("extrinsic.accepted", s.accepted_any))
    if s.precision is not None:
        values += [("precision", s.precision[0]), ("precision_reason", s.precision[1])]
    camera, lidar = output_frames(p, s.frame_ids)
    frame_hz, image_hz = s.rates
    values += [("camera", s.camera), ("camera_frame", camera), ("lidar_frame", lidar),
               ("image_topic", s.topics["image_topic"]),
               ("camera_info_topic", s.topics["camera_info_topic"]),
               ("points_topic", s.topics["points_topic"]),
               ("rate_hz.estimates", frame_hz), ("rate_hz.images", image_hz),
               ("rate_hz.asked", 1.0 / p.period_s)]
    if last is not None:  # the latest frame's camera model and whether it was undistorted
        values += [("rectification.camera_model", last.camera_model),
                   ("rectification.ran", bool(last.rectified)),
                   ("rectification.frames", st.rectified)]
    values += [("motion.compensation", st.motion_compensation),
               ("motion.compensated", st.motion_compensated),
               ("motion.ego_speed_mps", st.motion_last_speed_mps),
               ("motion.median_speed_mps", st.motion_median_speed_mps),
               ("motion.max_speed_mps", st.motion_max_speed_mps),
               ("motion.time_offset_s", st.motion_time_offset_s),
               ("motion.last_reason", st.motion_last_reason)]
    values += [(f"motion.not_compensated.{k}", v)
               for k, v in sorted(st.motion_not_compensated.items())]
    return values


def diagnostic_value(v: Any) -> str:
    """Format a value for a ``KeyValue``: "" for None, floats with 6 significant digits."""
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def status_name(node_name: str, camera: str) -> str:
    """Return the status name: ``"<node>: extrinsic calibration[ <camera>]"``."""
    title = f"{node_name}: extrinsic calibration"
    return f"{title} {camera}" if camera else title


def hardware_id(camera_frame: str, lidar_frame: str) -> str:
    """Return ``"<camera frame> <- <LiDAR frame>"`` ("" when neither is known)."""
    return f"{camera_frame} <- {lidar_frame}" if camera_frame or lidar_frame else ""


def diagnostic_report(s: ChannelSnapshot, level: int, message: str) -> DiagnosticReport:
    """Return the DiagnosticStatus fields of a camera at ``level`` with ``message``."""
    return DiagnosticReport(
        level=level, name=status_name(s.node_name, s.camera), message=message,
        hardware_id=hardware_id(*output_frames(s.params, s.frame_ids)),
        values=[(k, diagnostic_value(v)) for k, v in diagnostic_values(s)])
