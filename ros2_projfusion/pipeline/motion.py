"""Motion compensation of the pipeline's frames: :mod:`projfusion_core.compensation`.

The compensator has no ROS in it, so it lives in the core, where ``projfusion-eval
--motion-compensation`` uses the same object as the node and the replay; this module names it
for the pipeline, with the pose-based ego-motion of ``motion.compensation: tf``.
"""
from projfusion_core.compensation import (COMPENSATION_MODES, MotionCompensator, MotionSettings,
                                          NOT_COMPENSATED_REASONS)
from projfusion_core.motion import PoseEgoMotion, PoseLookupError

__all__ = ["COMPENSATION_MODES", "MotionCompensator", "MotionSettings",
           "NOT_COMPENSATED_REASONS", "PoseEgoMotion", "PoseLookupError"]
