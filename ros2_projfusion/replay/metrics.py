"""The metrics of a replay: the errors of every frame and their summary over the frames.

Per frame (:func:`add_frame`): the errors of the initial extrinsic, of the raw estimate (every
refinement step) and of the accepted extrinsic in effect after the frame, against the ground
truth; the counts of estimates, acceptances and outcomes. Over the frames (:func:`summarize`):
the per-step metrics of ``projfusion-eval``, the latency, the acceptance (false accepts
included) and the accepted extrinsic's error over time (frames until L2, from when it stays
within L2, ...).
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from projfusion_core.geometry import calibration_errors, summarize_errors


@dataclass
class _Stats:
    frames: int = 0
    estimates: int = 0
    accepted: int = 0
    changed: int = 0
    images: int = 0
    fusion_reasons: Counter = field(default_factory=Counter)
    reasons: Counter = field(default_factory=Counter)
    message_rejects: Counter = field(default_factory=Counter)
    latencies: list = field(default_factory=list)
    step_errors: list = field(default_factory=list)
    init_errors: list = field(default_factory=list)
    accepted_over_time: list = field(default_factory=list)
    frame_log: list = field(default_factory=list)   # per frame: errors, confidence, acceptance
    sync: dict = field(default_factory=dict)


def add_frame(s: _Stats, index: int, est: Any, T_gt: np.ndarray | None, T_acc: np.ndarray,
              acc_source: str, latency: float | None
              ) -> tuple[dict | None, dict | None, dict | None, float | None]:
    """Count frame ``index`` (``est``, the pipeline's estimate) into ``s``.

    ``T_acc``: the accepted extrinsic in effect after the frame (``acc_source``: "accepted" or
    "initial"). Return the ``calibration_errors`` of the initial, estimated and accepted
    extrinsics (None without ground truth) and the frame's badness (how bad the estimate is,
    for the worst-frame overlay; None without an estimate).
    """
    s.frames += 1
    if est.T_raw is not None:
        s.estimates += 1
        if latency is not None:
            s.latencies.append(float(latency))
    if est.accepted:
        s.accepted += 1
    if est.changed:
        s.changed += 1
    if est.fusion_reason:
        s.fusion_reasons[est.fusion_reason] += 1
    s.reasons[est.reason or "accepted"] += 1

    init_err = est_err = acc_err = None
    badness = None
    if T_gt is not None:
        init_err = calibration_errors(est.T_init, T_gt)
        s.init_errors.append(init_err)
        if est.T_raw is not None and est.per_step:
            step_errs = [calibration_errors(T, T_gt) for T in est.per_step]
            while len(s.step_errors) < len(step_errs):
                s.step_errors.append([])
            for k, e in enumerate(step_errs):
                s.step_errors[k].append(e)
            est_err = step_errs[-1]
            badness = (float(est_err["rot_rmse_deg"][0])
                       + float(est_err["trans_rmse_cm"][0]) / 2.5)
        acc_err = calibration_errors(T_acc, T_gt)
        s.accepted_over_time.append({
            "frame": index, "stamp_ns": int(est.stamp_ns),
            "rot_rmse_deg": float(acc_err["rot_rmse_deg"][0]),
            "trans_rmse_cm": float(acc_err["trans_rmse_cm"][0]),
            "L2": bool(acc_err["L2"][0]), "accepted": bool(est.accepted),
            "changed": bool(est.changed), "source": acc_source})
    elif est.T_raw is not None and est.confidence is not None:
        badness = 1.0 - float(est.confidence)

    def val(e, key):
        return None if e is None else float(e[key][0])

    false_accept = bool(est.accepted and est_err is not None and not est_err["L2"][0])
    s.frame_log.append({
        "frame": index, "confidence": est.confidence, "accepted": bool(est.accepted),
        "changed": bool(est.changed), "false_accept": false_accept,
        "est_rot_deg": val(est_err, "rot_rmse_deg"),
        "est_trans_cm": val(est_err, "trans_rmse_cm"),
        "acc_rot_deg": val(acc_err, "rot_rmse_deg"),
        "acc_trans_cm": val(acc_err, "trans_rmse_cm")})
    return init_err, est_err, acc_err, badness


def _null_per_step(steps: int) -> list[dict]:
    # lazy: projfusion_core.evaluate loads the network and data modules (not for --help)
    from projfusion_core.evaluate import METRIC_KEYS
    return [{"step": k + 1, **dict.fromkeys(METRIC_KEYS), "L1": None, "L2": None}
            for k in range(int(steps))]


def summarize(s: _Stats, steps: int) -> dict:
    """Return the metrics of ``summary.json``: its keys ``frames`` to ``accepted_extrinsic``.

    ``steps``: the refinement steps (the length of the null ``per_step`` without ground truth).
    """
    # lazy: projfusion_core.evaluate loads the network and data modules (not for --help)
    from projfusion_core.evaluate import per_step_summary
    per_step = per_step_summary(s.step_errors) if s.step_errors and s.step_errors[0] \
        else _null_per_step(steps)
    initial = None
    if s.init_errors:
        summ = summarize_errors(s.init_errors)
        initial = {k: summ[k] for k in ("rot_rmse_deg", "rot_mae_deg", "trans_rmse_cm",
                                        "trans_mae_cm", "L1", "L2")}
    lat = np.asarray(s.latencies, dtype=np.float64)
    latency = ({"median_per_frame": float(np.median(lat)), "mean": float(lat.mean()),
                "p95": float(np.percentile(lat, 95)), "max": float(lat.max())}
               if lat.size else {"median_per_frame": None, "mean": None, "p95": None,
                                 "max": None})
    over_time = s.accepted_over_time
    return {
        "frames": s.frames,
        "samples": len(s.step_errors[0]) if s.step_errors else 0,
        "per_step": per_step,
        "initial_error": initial,
        "latency_ms": latency,
        "acceptance": {
            "estimates": s.estimates,
            "accepted": s.accepted,
            "accepted_fraction": (s.accepted / s.frames) if s.frames else None,
            "changed": s.changed,
            "false_accepts": (sum(e["false_accept"] for e in s.frame_log)
                              if s.init_errors else None),
            "outcomes": dict(s.reasons),
            "fusion_outcomes": dict(s.fusion_reasons),
            "messages_rejected": dict(s.message_rejects),
        },
        "accepted_extrinsic": {
            "start_error": ({"rot_rmse_deg": float(s.init_errors[0]["rot_rmse_deg"][0]),
                             "trans_rmse_cm": float(s.init_errors[0]["trans_rmse_cm"][0])}
                            if s.init_errors else None),
            "final_error": over_time[-1] if over_time else None,
            "frames_within_L2": sum(e["L2"] for e in over_time) if over_time else None,
            "frames_until_L2": _frames_until_within(over_time),
            "first_within_L2_frame": _first_within(over_time),
            "stays_within_L2_from": _stays_within_from(over_time),
            "max_rot_rmse_deg": max((e["rot_rmse_deg"] for e in over_time), default=None),
            "max_trans_rmse_cm": max((e["trans_rmse_cm"] for e in over_time), default=None),
            "error_over_time": over_time,
        },
    }


def _frames_until_within(over_time: list[dict]) -> int | None:
    """Return the frames processed until the accepted extrinsic is first within L2.

    1 = after the first frame; None without ground truth or when it never is.
    """
    for e in over_time:
        if e["L2"]:
            return int(e["frame"]) + 1
    return None


def _first_within(over_time: list[dict]) -> int | None:
    """Return the 0-based index of the first frame after which the accepted extrinsic is within L2.

    ``frames_until_L2`` is this plus one (frames processed); None when it never is.
    """
    k = _frames_until_within(over_time)
    return None if k is None else k - 1


def _stays_within_from(over_time: list[dict]) -> int | None:
    """Return the 0-based frame from which the accepted extrinsic stays within L2 to the end.

    None when it is not within L2 at the end.
    """
    if not over_time or not over_time[-1]["L2"]:
        return None
    k = len(over_time) - 1
    while k > 0 and over_time[k - 1]["L2"]:
        k -= 1
    return int(over_time[k]["frame"])
