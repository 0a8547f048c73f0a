"""Material codes of the synthetic world's surfaces and their LiDAR dropout.

Every hit of a camera pixel or a LiDAR beam gets one of the ``MAT_*`` codes (names in
``MATERIAL_NAMES``, indexed by code); ``_MAT_DROPOUT`` is the extra chance per material that a
LiDAR return is lost.
"""
from __future__ import annotations

import numpy as np

# ----------------------------------------------------------------------------- materials
MAT_NONE, MAT_ROAD, MAT_MARKING, MAT_VERGE, MAT_SIDEWALK, MAT_FACADE, MAT_WINDOW, MAT_CAR, \
    MAT_CAR_GLASS, MAT_POLE, MAT_TRUNK, MAT_FOLIAGE, MAT_SIGN, MAT_ROOF, MAT_CAR_LIGHT = range(15)
MATERIAL_NAMES = ("none", "road", "marking", "verge", "sidewalk", "facade", "window", "car",
                  "car_glass", "pole", "trunk", "foliage", "sign", "roof", "car_light")
# extra LiDAR dropout probability per material (glass lets most beams through, leaves scatter)
_MAT_DROPOUT = np.zeros(len(MATERIAL_NAMES), np.float32)
_MAT_DROPOUT[MAT_WINDOW] = 0.5
_MAT_DROPOUT[MAT_CAR_GLASS] = 0.4
_MAT_DROPOUT[MAT_FOLIAGE] = 0.08
