"""What a replay reports: the printed summary (:func:`_format_report`) and ``report.png``."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from projfusion_core.plots import Panel, render_report, Series


def _table_rows(summary: dict) -> tuple[list[dict], str]:
    """Return the per-step rows relabelled by what they are, and a line that says what."""
    per_step = summary["per_step"]
    steps = summary.get("steps")
    if summary.get("per_step_kind") == "refined" or (
            summary.get("fusion", {}).get("kind") == "refinement" and len(per_step) == 1):
        rows = [dict(r, step="refined") for r in per_step]
        what = ("row 'refined': each frame's estimate of the windowed refinement (the network's "
                f"{steps} steps, where it is asked, run inside it), against the ground truth")
    else:
        rows = [dict(r, step=f"network step {r['step']}") for r in per_step]
        what = (f"one row per network step (of {len(per_step)}): each frame's estimate after "
                "that step, against the ground truth")
    return rows, what


def _sync_line(sync: dict, frames: int) -> str | None:
    """Return the synchroniser's line: messages in, pairs formed and processed, drops."""
    if not sync or "matched" not in sync:
        return None
    ins = (f"{sync['images_in']} images and {sync['points_in']} clouds in, "
           if "images_in" in sync else "")
    line = (f"sync: {ins}{sync['matched']} pairs formed, {frames} processed")
    drops = [(k, sync.get(k, 0)) for k in ("superseded", "unmatched_dropped", "late",
                                           "queue_overflow")]
    dropped = ", ".join(f"{k} {v}" for k, v in drops if v)
    return line + (f"; not processed: {dropped}" if dropped else "; none dropped")


def _frame_counts(ext: dict) -> str:
    """Return how long the accepted extrinsic took to reach L2, frames 0-based."""
    over = ext["error_over_time"]
    n = len(over)
    within = ext["frames_within_L2"]
    first = ext.get("first_within_L2_frame")
    stays = ext.get("stays_within_L2_from")
    text = f"within L2 in {within}/{n} frames"
    if first is None:
        return text + ", never reached"
    text += f"; first after frame #{first} (0-based: {first + 1} frames processed)"
    if stays is None:
        return text + ", not within L2 at the end"
    if stays == first:
        return text + f" and from then on to the last frame (#{n - 1})"
    return text + f"; stays within L2 from frame #{stays} to the last (#{n - 1})"


def _format_report(summary: dict) -> str:
    # lazy: projfusion_core.evaluate loads the network and data modules (not for --help)
    from projfusion_core.evaluate import format_table
    lines = []
    pert = summary["perturbation"]
    what = (f"start drawn within the bound {pert['max_rot_deg']:g}°/{pert['max_trans_m']:g} m, "
            f"{pert['draw']} (a bound: the start's own error is below)"
            if pert else "start: the params file's initial extrinsic")
    title = f"replay: {summary['frames']} frames, {summary['samples']} with ground truth; {what}"
    if summary["samples"]:
        rows, rows_are = _table_rows(summary)
        table = format_table(rows, title + "\n" + rows_are).split("\n")
        head = 2  # the title's two lines, then the header
        wl = len(table[head].split(" | ")[0])
        table[head] = f"{'row':>{wl}}" + table[head][wl:]
        lines.extend(table)
        lines.append("L1: rot < 1° and trans < 2.5 cm; L2: rot < 2° and trans < 5 cm (RMSE: the "
                     "norm of the x-y-z rotation / translation error; MAE: the mean of its "
                     "absolute values)")
    else:
        lines.append(title)
        lines.append("no ground truth (no ground_truth_extrinsic, no /tf_static path between "
                     "the frames): per-step metrics are null")
    prec = summary.get("precision")
    if prec:
        ran = prec["chosen"] if prec["chosen"] is not None else "none"
        lines.append(f"precision: asked {prec['asked']}, ran {ran} ({prec['reason']})")
    rect = summary.get("rectification")
    if rect is not None:
        models = ", ".join(f"{m} {n}" for m, n in sorted(rect["camera_models"].items())) \
            or "none"
        if rect["ran"]:
            by = ", ".join(f"{m}" for m in sorted(rect["by_model"]))
            lines.append(f"rectification: ran on {rect['frames_rectified']}/{rect['frames']} "
                         f"frames ({by} model); frames by camera model: {models}")
        else:
            lines.append(f"rectification: did not run (D = 0: images used as received); "
                         f"frames by camera model: {models}")
    motion = _motion_line(summary.get("motion"))
    if motion:
        lines.append(motion)
    sync = _sync_line(summary.get("sync", {}), summary["frames"])
    if sync:
        lines.append(sync)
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
        whose = ("frame #0's own draw (each frame has its own)"
                 if pert and pert.get("mode") == "frame"
                 else "the bag's start extrinsic" if pert else "the initial extrinsic")
        lines.append(f"start ({whose}): rot {start['rot_rmse_deg']:.3f}°, trans "
                     f"{start['trans_rmse_cm']:.2f} cm from the ground truth")
    if acc.get("false_accepts") is not None:
        lines.append(f"accepted estimates outside L2 (false accepts): {acc['false_accepts']}")
    if final:
        what = ("the accepted extrinsic" if final.get("source") == "accepted"
                else "the initial extrinsic (nothing accepted)")
        lines.append(f"end (after frame #{final['frame']}, 0-based): {what}, rot "
                     f"{final['rot_rmse_deg']:.3f}°, trans {final['trans_rmse_cm']:.2f} cm; "
                     + _frame_counts(ext))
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


def _motion_line(motion: dict | None) -> str:
    """Return the report's line of the motion compensation ("" for a summary without one)."""
    if not motion:
        return ""
    if motion["compensation"] == "off":
        return "motion compensation: off (points used as measured)"
    line = (f"motion compensation: {motion['compensation']}, {motion['frames_compensated']} "
            f"frames compensated")
    if motion["median_speed_mps"] is not None:
        line += (f", ego speed median {motion['median_speed_mps']:.2f} / max "
                 f"{motion['max_speed_mps']:.2f} m/s")
    line += f", time offset {motion['time_offset_s']:g} s"
    if motion.get("accumulate_scans", 1) > 1:
        line += f", {motion['accumulate_scans']} scans a view"
    nots = motion.get("frames_not_compensated") or {}
    if nots:
        line += "; not compensated: " + ", ".join(f"{k} {v}" for k, v in sorted(nots.items()))
    return line
