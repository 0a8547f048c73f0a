"""Windowed geometric refinement.

The network proposes, the LiDAR-edge / image-edge alignment of a window of recent views decides.

evidence (one frame's edges and edge maps) → window (bounded, diverse views) → objective (the
summed alignment at one pyramid level) → search (coarse to fine, several starts, a prior,
curvature → covariance) → windowed (the per-frame policy the pipeline and the evaluation share).
"""
from .evidence import DEFAULT_LEVELS, FrameEvidence, PyramidLevel
from .objective import perturbation_matrices, WindowObjective
from .search import refine_extrinsic, RefinementResult, relative_error, SearchSettings
from .window import EvidenceWindow
from .windowed import (load_refine_mapping, REFINE_FEATURES, RefineSettings, window_optimality,
                       WindowedCalibrator, WindowEstimate)

__all__ = ["DEFAULT_LEVELS", "FrameEvidence", "PyramidLevel", "WindowObjective",
           "perturbation_matrices", "RefinementResult", "SearchSettings", "refine_extrinsic",
           "relative_error", "EvidenceWindow", "REFINE_FEATURES", "RefineSettings",
           "WindowedCalibrator", "WindowEstimate", "load_refine_mapping", "window_optimality"]
