"""The one frame type shared by every loader, the synthetic world and the ROS shell."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Frame:
    """One synchronised camera + LiDAR observation.

    Attributes:
        image: H×W×3 uint8 RGB image.
        points: N×4 float32 in the LiDAR frame (x, y, z in metres, intensity in [0, 1]).
        K: 3×3 float64 camera matrix of ``image`` (pixels).
        D: distortion coefficients (empty or zeros when the image is rectified).
        T_gt: 4×4 float64 ground-truth ``T_cl`` (LiDAR → camera optical), or None when unknown.
        frame_id: a human-readable identifier (dataset, sequence, index).
        distortion_model: "plumb_bob", "rational_polynomial", "equidistant" or "" (none).
        meta: free-form extra information (stamps, camera name, ...).
    """

    image: np.ndarray
    points: np.ndarray
    K: np.ndarray
    D: np.ndarray = field(default_factory=lambda: np.zeros(0))
    T_gt: np.ndarray | None = None
    frame_id: str = ""
    distortion_model: str = ""
    meta: dict = field(default_factory=dict)

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])
