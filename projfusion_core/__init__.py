"""projfusion_core: the ProjFusion calibrator and everything around it that is not ROS.

The API: ``from projfusion_core import Calibrator, CalibrationResult``
(:mod:`projfusion_core.calibrator`). They are imported on first use, so that importing a
submodule that does not need torch (geometry of the ROS shell, parameters) does not load it.
"""
from __future__ import annotations

from typing import Any

__all__ = ["Calibrator", "CalibrationResult"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from . import calibrator
        return getattr(calibrator, name)
    raise AttributeError(f"module 'projfusion_core' has no attribute {name!r}")
