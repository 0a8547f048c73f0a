"""The overlay images of a replay: the first, worst and last frames, and how they are chosen."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from projfusion_core.overlay import comparison_panel


@dataclass
class _Record:
    """What is kept of a frame for the summary and the overlays."""

    index: int
    stamp_ns: int
    estimate: Any
    T_gt: np.ndarray | None
    badness: float | None = None


def remember_frame(records: dict[str, _Record], rec: _Record) -> None:
    """Keep ``rec`` in ``records`` as the ``first``, ``last`` and (by badness) ``worst`` frame."""
    if "first" not in records:
        records["first"] = rec
    records["last"] = rec
    worst = records.get("worst")
    if rec.badness is not None and (worst is None or worst.badness is None
                                    or rec.badness > worst.badness):
        records["worst"] = rec


def write_overlay_pngs(out_dir: Path, records: dict[str, _Record], edges_only: bool = False
                       ) -> tuple[dict[str, str], list[str]]:
    """Write ``overlay_{first,worst,last}.png``; return ``{which: path}`` and the notes.

    One row each for the initial extrinsic, the estimate and (when known) the ground truth,
    with magnified crops of the strongest LiDAR depth edges
    (``projfusion_core.overlay.comparison_panel``). A frame that is two of them (the worst
    is the first, say) is written once; the notes (``overlay_notes``) say so.
    """
    import cv2  # lazy: OpenCV is not loaded for --help
    out: dict[str, str] = {}
    overlay_notes: list[str] = []
    written: dict[int, str] = {}
    for which in ("first", "worst", "last"):
        rec = records.get(which)
        if rec is None:
            continue
        if id(rec) in written:
            out[which] = out[written[id(rec)]]
            overlay_notes.append(f"the {which} frame is the {written[id(rec)]} "
                                 f"(frame {rec.index})")
            continue
        est = rec.estimate
        rows = [(f"initial (frame {rec.index})", est.T_init), ("estimate", est.T_raw)]
        if rec.T_gt is not None:
            rows.append(("ground truth", rec.T_gt))
        panel = comparison_panel(est.image_rect, est.points, est.K, rows,
                                 reference=rec.T_gt if rec.T_gt is not None else est.T_raw,
                                 edges_only=edges_only)
        path = out_dir / f"overlay_{which}.png"
        if cv2.imwrite(str(path), np.ascontiguousarray(panel[..., ::-1])):
            out[which] = str(path)
            written[id(rec)] = which
    return out, overlay_notes
