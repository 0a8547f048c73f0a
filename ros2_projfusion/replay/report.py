"""What a replay reports: the printed summary (:func:`_format_report`) and ``report.png``."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from projfusion_core.plots import Panel, render_report, Series


def _format_report(summary: dict) -> str:
    # lazy: projfusion_core.evaluate loads the network and data modules (not for --help)
    from projfusion_core.evaluate import format_table
    lines = []
    pert = summary["perturbation"]
    what = (f"perturbation {pert['max_rot_deg']:g}°/{pert['max_trans_m']:g} m, {pert['draw']}"
            if pert else "initial extrinsic from the params file")
    title = f"replay: {summary['frames']} frames, {summary['samples']} with ground truth, {what}"
    if summary["samples"]:
        lines.append(format_table(summary["per_step"], title))
    else:
        lines.append(title)
        lines.append("no ground truth (no ground_truth_extrinsic, no /tf_static path between "
                     "the frames): per-step metrics are null")
    acc = summary["acceptance"]
    frac = acc["accepted_fraction"]
    lines.append(f"accepted: {acc['accepted']}/{summary['frames']}"
                 + (f" ({100 * frac:.1f}%)" if frac is not None else "")
                 + f"; estimates: {acc['estimates']}; outcomes: "
                 + ", ".join(f"{k} {v}" for k, v in sorted(acc["outcomes"].items())))
    fusion = summary["fusion"]
    lines.append(f"fusion: {fusion['kind']} (window {fusion['window_size']}); the accepted "
                 f"extrinsic moved {acc['changed']} times"
                 + ("; fusion outcomes: " + ", ".join(
                     f"{k} {v}" for k, v in sorted(acc["fusion_outcomes"].items()))
                    if acc["fusion_outcomes"] else ""))
    ext = summary["accepted_extrinsic"]
    final = ext["final_error"]
    start = ext.get("start_error")
    if start:
        lines.append(f"at the start (the first frame's initial extrinsic): rot "
                     f"{start['rot_rmse_deg']:.3f}°, trans {start['trans_rmse_cm']:.2f} cm")
    if acc.get("false_accepts") is not None:
        lines.append(f"accepted estimates outside L2 (false accepts): {acc['false_accepts']}")
    if final:
        what = ("the accepted extrinsic" if final.get("source") == "accepted"
                else "the initial extrinsic (nothing accepted)")
        until = ext.get("frames_until_L2")
        lines.append(f"at the end {what}: rot {final['rot_rmse_deg']:.3f}°, trans "
                     f"{final['trans_rmse_cm']:.2f} cm; within L2 in "
                     f"{ext['frames_within_L2']}/{len(ext['error_over_time'])} frames"
                     + (f", first after {until} frames" if until is not None else ", never")
                     + (f", from frame {ext['stays_within_L2_from']} to the end"
                        if ext.get("stays_within_L2_from") is not None else ""))
    lat = summary["latency_ms"]
    if lat["median_per_frame"] is not None:
        lines.append(f"latency per frame: median {lat['median_per_frame']:.0f} ms, p95 "
                     f"{lat['p95']:.0f} ms, max {lat['max']:.0f} ms")
    for which, path in summary["overlays"].items():
        lines.append(f"overlay ({which}): {path}")
    for note in summary.get("overlay_notes", []):
        lines.append(f"overlays: {note}")
    if summary.get("report"):
        lines.append(f"report: {summary['report']}")
    return "\n".join(lines)


def write_report_png(out_dir: Path, log: list[dict], min_confidence: float,
                     bags: list[str]) -> str | None:
    """Write ``out_dir/report.png``; return its path (None without frames).

    The report shows the raw estimates' and the accepted extrinsic's rotation and
    translation errors over the frames (with ground truth), and the confidence against
    ``min_confidence`` with the frames the gate accepted and moved on. ``log``: the frame log
    of the metrics (``_Stats.frame_log``), ``bags``: the bags replayed (for the title).
    """
    import cv2  # lazy: OpenCV is not loaded for --help
    if not log:
        return None
    x = [e["frame"] for e in log]
    panels = []
    if any(e["acc_rot_deg"] is not None for e in log):
        for key, unit, bound, name in (("rot", "deg", 2.0, "rotation"),
                                       ("trans", "cm", 5.0, "translation")):
            panels.append(Panel(f"{name} error (RMSE)", "frame", unit, [
                Series("raw estimate", x, [e[f"est_{key}_{unit}"] for e in log]),
                Series("accepted extrinsic", x, [e[f"acc_{key}_{unit}"] for e in log]),
                Series(f"L2 bound ({bound:g} {unit})", [x[0], x[-1]], [bound, bound],
                       color=(130, 130, 130), dashed=True)]))
    thr = float(min_confidence)
    moved = [e["frame"] for e in log if e["changed"]]
    kept = [e["frame"] for e in log if e["accepted"] and not e["changed"]]
    bad = [e["frame"] for e in log if e["false_accept"]]
    panels.append(Panel("confidence and the gate", "frame", "confidence", [
        Series("confidence", x, [e["confidence"] for e in log]),
        Series(f"min_confidence {thr:g}", [x[0], x[-1]], [thr, thr], color=(130, 130, 130),
               dashed=True),
        Series("accepted, moved", moved, [1.0] * len(moved), color=(0, 158, 115),
               markers=True),
        Series("accepted, kept", kept, [0.96] * len(kept), color=(86, 180, 233),
               markers=True),
        Series("accepted outside L2", bad, [0.92] * len(bad), color=(213, 94, 0),
               markers=True)], y_min=0.0, y_max=1.05))
    names = ", ".join(Path(b).name for b in bags)
    img = render_report(f"replay of {names}: {len(log)} frames", panels)
    path = out_dir / "report.png"
    if not cv2.imwrite(str(path), np.ascontiguousarray(img[..., ::-1])):
        return None
    return str(path)
