"""The overlay images of a replay: the first, worst and last frames, and how they are chosen."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from projfusion_core.overlay import overlay_panel


@dataclass
class _Record:
    """What is kept of a frame for the summary and the overlays.

    ``index``: the frame's 0-based index in the replay; ``T_start``: the 4×4 extrinsic the
    bag started from (its draw, or the params' initial extrinsic), None with a draw per frame;
    ``T_accepted``: the accepted extrinsic in effect after the frame (``accepted_source``
    ``"accepted"``, else ``"initial"``: nothing accepted yet).
    """

    index: int
    stamp_ns: int
    estimate: Any
    T_gt: np.ndarray | None
    badness: float | None = None
    T_start: np.ndarray | None = None
    T_accepted: np.ndarray | None = None
    accepted_source: str = "initial"


def remember_frame(records: dict[str, _Record], rec: _Record) -> None:
    """Keep ``rec`` in ``records`` as the ``first``, ``last`` and (by badness) ``worst`` frame."""
    if "first" not in records:
        records["first"] = rec
    records["last"] = rec
    worst = records.get("worst")
    if rec.badness is not None and (worst is None or worst.badness is None
                                    or rec.badness > worst.badness):
        records["worst"] = rec


def overlay_rows(which: str, rec: _Record) -> list[tuple[str, np.ndarray]]:
    """Return the ``(label, T)`` rows of overlay ``which`` (``first``, ``worst``, ``last``).

    ``first`` and ``worst``: the frame's start, its estimate, the ground truth. ``last``: the
    bag's start (with a draw per frame: the frame's own start), the final accepted extrinsic
    (the initial one when nothing was accepted) and the ground truth — where the run began and
    where it ended, against the truth. Frame numbers are 0-based.
    """
    est = rec.estimate
    if which == "last":
        if rec.T_start is not None:
            rows = [("bag's start extrinsic", rec.T_start)]
        else:
            rows = [(f"start of frame {rec.index} (drawn for it)", est.T_init)]
        T_acc = rec.T_accepted if rec.T_accepted is not None else est.T_init
        rows.append((f"final accepted (after frame {rec.index})"
                     if rec.accepted_source == "accepted"
                     else "final: nothing accepted (the initial extrinsic)", T_acc))
    else:
        rows = [(f"start of frame {rec.index}", est.T_init),
                (f"estimate of frame {rec.index}", est.T_raw)]
    if rec.T_gt is not None:
        rows.append(("ground truth", rec.T_gt))
    return rows


def write_overlay_pngs(out_dir: Path, records: dict[str, _Record], edges_only: bool = False
                       ) -> tuple[dict[str, str], list[str]]:
    """Write ``overlay_{first,worst,last}.png``; return ``{which: path}`` and the notes.

    The rows of :func:`overlay_rows`, each captioned with its rotation / translation error
    against the ground truth, with magnified crops of the strongest LiDAR depth edges and a
    depth colour bar (``projfusion_core.overlay.overlay_panel``). A frame that is both the
    first and the worst is written once; the notes (``overlay_notes``) say so.
    """
    import cv2  # lazy: OpenCV is not loaded for --help
    out: dict[str, str] = {}
    overlay_notes: list[str] = []
    written: dict[int, str] = {}
    for which in ("first", "worst", "last"):
        rec = records.get(which)
        if rec is None:
            continue
        if which != "last" and id(rec) in written:
            out[which] = out[written[id(rec)]]
            overlay_notes.append(f"the {which} frame is the {written[id(rec)]} "
                                 f"(frame {rec.index}, 0-based)")
            continue
        est = rec.estimate
        panel = overlay_panel(est.image_rect, est.points, est.K, overlay_rows(which, rec),
                              ground_truth=rec.T_gt,
                              reference=rec.T_gt if rec.T_gt is not None else est.T_raw,
                              edges_only=edges_only)
        path = out_dir / f"overlay_{which}.png"
        if cv2.imwrite(str(path), np.ascontiguousarray(panel[..., ::-1])):
            out[which] = str(path)
            written[id(rec)] = which
    return out, overlay_notes
