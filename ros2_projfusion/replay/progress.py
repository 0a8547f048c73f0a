"""The progress bar of a replay: one line on stderr, images and frames so far."""
from __future__ import annotations

import sys
import time


class _Progress:
    """A one-line progress bar on stderr (only when enabled)."""

    def __init__(self, total: int | None, enabled: bool) -> None:
        self.total, self.enabled = total, enabled
        self.t0 = time.monotonic()
        self._last = 0.0
        self._shown = False

    def update(self, images: int, frames: int, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < 0.2:
            return
        self._last = now
        rate = frames / max(now - self.t0, 1e-9)
        if self.total:
            frac = min(1.0, images / self.total)
            bar = "#" * int(round(30 * frac))
            head = f"[{bar:<30}] {images}/{self.total} images"
        else:
            head = f"{images} images"
        print(f"\rreplay: {head}, {frames} frames, {rate:.2f} frames/s", end="",
              file=sys.stderr, flush=True)
        self._shown = True

    def close(self) -> None:
        if self._shown:
            print(file=sys.stderr, flush=True)
            self._shown = False
