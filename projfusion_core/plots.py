"""Line charts drawn with OpenCV into an RGB image (no plotting library).

The replay's report of error, confidence and acceptance over the frames of a run.

A :class:`Series` is one line (or a set of markers) of ``(x, y)`` values; a :class:`Panel` is
one chart of series sharing axes; :func:`render_report` stacks panels into one image.
Missing values (None or NaN) break a line instead of being drawn as zero.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math
from typing import Sequence

import numpy as np

__all__ = ["Series", "Panel", "render_report", "nice_ticks", "PALETTE"]

#: colours of the series (RGB), in order: a colour-blind-safe palette
PALETTE = ((0, 114, 178), (213, 94, 0), (0, 158, 115), (204, 121, 167), (230, 159, 0),
           (86, 180, 233), (0, 0, 0))


@dataclass
class Series:
    """One line of a panel.

    Attributes:
        label: the legend's text.
        x / y: values (None or NaN where there is none: the line breaks there).
        color: RGB (default: the palette's next).
        markers: draw a dot at every value instead of a line.
        dashed: a dashed line (thresholds, bounds).
    """

    label: str
    x: Sequence[float]
    y: Sequence[float | None]
    color: tuple[int, int, int] | None = None
    markers: bool = False
    dashed: bool = False


@dataclass
class Panel:
    """One chart: a title, axis labels and its series.

    ``y_min`` / ``y_max`` fix the range (default: from the data, from 0 when every value is ≥ 0).
    """

    title: str
    x_label: str
    y_label: str
    series: list[Series] = field(default_factory=list)
    y_min: float | None = None
    y_max: float | None = None


def _finite(v) -> bool:
    return v is not None and isinstance(v, (int, float)) and math.isfinite(float(v))


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """About ``n`` round tick values (1, 2, 2.5 or 5 × 10^k apart) covering ``[lo, hi]``."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / max(n, 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * mag >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    ticks, t = [], first
    while t <= hi + 1e-9 * step:
        ticks.append(round(t, 10))
        t += step
    return ticks


def _fmt(v: float) -> str:
    return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.2e}"


def _text(img: np.ndarray, text: str, x: float, y: float, scale: float = 0.4,
          anchor: str = "left", bold: bool = False) -> None:
    import cv2
    font = cv2.FONT_HERSHEY_SIMPLEX
    thick = 2 if bold else 1
    (w, _), _ = cv2.getTextSize(text, font, scale, thick)
    dx = {"left": 0.0, "middle": -w / 2.0, "end": -float(w)}[anchor]
    cv2.putText(img, text, (int(round(x + dx)), int(round(y))), font, scale, (0, 0, 0), thick,
                cv2.LINE_AA)


def _dashed(img: np.ndarray, pts: list[tuple[float, float]], color, dash: float = 7.0) -> None:
    import cv2
    on, left = True, dash
    for (xa, ya), (xb, yb) in zip(pts[:-1], pts[1:]):
        seg = math.hypot(xb - xa, yb - ya)
        t = 0.0
        while t < seg:
            step = min(left, seg - t)
            if on:
                a = (xa + (xb - xa) * t / seg, ya + (yb - ya) * t / seg)
                b = (xa + (xb - xa) * (t + step) / seg, ya + (yb - ya) * (t + step) / seg)
                cv2.line(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), color, 2,
                         cv2.LINE_AA)
            t += step
            left -= step
            if left <= 0:
                on, left = not on, dash


def _draw_panel(img: np.ndarray, p: Panel, top: int, width: int, height: int) -> None:
    import cv2
    left, right, pad_top, pad_bottom = 70, 190, 28, 40
    x0, x1 = left, width - right
    y0, y1 = top + pad_top, top + height - pad_bottom
    xs = [float(v) for s in p.series for v in s.x if _finite(v)]
    ys = [float(v) for s in p.series for v in s.y if _finite(v)]
    xlo, xhi = (min(xs), max(xs)) if xs else (0.0, 1.0)
    if xhi <= xlo:
        xhi = xlo + 1.0
    ylo = p.y_min if p.y_min is not None else (min(ys) if ys else 0.0)
    yhi = p.y_max if p.y_max is not None else (max(ys) if ys else 1.0)
    if p.y_min is None and ys and min(ys) >= 0.0:
        ylo = 0.0
    if yhi <= ylo:
        yhi = ylo + 1.0
    if p.y_max is None:
        yhi += 0.05 * (yhi - ylo)

    def sx(v: float) -> float:
        return x0 + (v - xlo) / (xhi - xlo) * (x1 - x0)

    def sy(v: float) -> float:
        return y1 - (min(max(v, ylo), yhi) - ylo) / (yhi - ylo) * (y1 - y0)

    _text(img, p.title, x0, top + 18, 0.5, bold=True)
    for t in nice_ticks(ylo, yhi):
        y = int(round(sy(t)))
        cv2.line(img, (x0, y), (x1, y), (225, 225, 225), 1)
        _text(img, _fmt(t), x0 - 6, y + 4, 0.38, "end")
    for t in nice_ticks(xlo, xhi, 8):
        x = int(round(sx(t)))
        cv2.line(img, (x, y1), (x, y1 + 4), (120, 120, 120), 1)
        _text(img, _fmt(t), x, y1 + 17, 0.38, "middle")
    cv2.rectangle(img, (x0, y0), (x1, y1), (120, 120, 120), 1)
    _text(img, p.x_label, (x0 + x1) / 2, y1 + 34, 0.42, "middle")
    _text(img, p.y_label, 6, y0 - 8, 0.42)
    for k, s in enumerate(p.series):
        color = tuple(int(c) for c in (s.color or PALETTE[k % len(PALETTE)]))
        pts = [(sx(float(x)), sy(float(y))) if _finite(x) and _finite(y) else None
               for x, y in zip(s.x, s.y)]
        if s.markers:
            for q in pts:
                if q is not None:
                    cv2.circle(img, (int(q[0]), int(q[1])), 3, color, -1, cv2.LINE_AA)
        else:
            run: list = []
            for q in pts + [None]:
                if q is not None:
                    run.append(q)
                    continue
                if len(run) == 1:
                    cv2.circle(img, (int(run[0][0]), int(run[0][1])), 2, color, -1)
                elif run and s.dashed:
                    _dashed(img, run, color)
                elif run:
                    arr = np.round(np.asarray(run)).astype(np.int32).reshape(-1, 1, 2)
                    cv2.polylines(img, [arr], False, color, 2, cv2.LINE_AA)
                run = []
        ly = y0 + 14 + 18 * k
        if s.markers:
            cv2.circle(img, (x1 + 20, ly - 4), 3, color, -1, cv2.LINE_AA)
        elif s.dashed:
            _dashed(img, [(x1 + 10, ly - 4), (x1 + 30, ly - 4)], color, 5.0)
        else:
            cv2.line(img, (x1 + 10, ly - 4), (x1 + 30, ly - 4), color, 2, cv2.LINE_AA)
        _text(img, s.label, x1 + 36, ly, 0.4)


def render_report(title: str, panels: Sequence[Panel], width: int = 1000,
                  panel_height: int = 240) -> np.ndarray:
    """Stack the panels under a title: an RGB image (H×W×3 uint8) to save as PNG."""
    height = 34 + panel_height * len(panels)
    img = np.full((height, width, 3), 255, np.uint8)
    _text(img, title, 10, 22, 0.55, bold=True)
    for k, p in enumerate(panels):
        _draw_panel(img, p, 34 + k * panel_height, width, panel_height)
    return img
