"""What to replay and how: :class:`ReplayOptions`, its choices, and :class:`ReplayError`."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

PERTURB_MODES = ("auto", "frame", "bag")
GROUND_TRUTH_SOURCES = ("auto", "params", "tf_static", "none")
GT_PARAM = "ground_truth_extrinsic"


class ReplayError(Exception):
    """A replay that cannot go on (bad bag, missing topic, ...): one line for the user."""


@dataclass
class ReplayOptions:
    """What to replay and how (see :func:`.cli.build_parser` for the meaning)."""

    bags: list[str]
    params: Any
    out_dir: str
    ground_truth: str = "auto"
    perturb: tuple[float, float] | None = None
    perturb_mode: str = "auto"
    seed: int = 0
    max_frames: int | None = None
    node_timer: bool = False
    tf_topic: str = "/tf_static"
    dynamic_tf_topic: str = "/tf"
    overlays: bool = True
    overlay_edges_only: bool = False
    progress: bool = False
