"""The network-free camera–LiDAR alignment signal (after Levinson & Thrun, RSS 2013).

Depth discontinuities seen by the LiDAR should project onto intensity edges of the image. With a
correct extrinsic ``T_cl`` the weighted sum "LiDAR edge strength × image edge value" over the
projected LiDAR edge points is a local maximum; after a miscalibration it is not, and a small
step in some direction raises it. Comparing the score at ``T`` with the scores at small probe
perturbations of ``T`` (Levinson's ``F_c``: the fraction of probes that score lower; the
normalised margin; or, the detector's default, the z-score against the probes' spread) gives a
per-frame normalised miscalibration detector that needs no network
and no training.

Pieces (numpy, vectorised; OpenCV for the image filters), one file each; each file's docstring
describes its piece:

* ``rings.py`` — LiDAR scan rings: :func:`lidar_rings` (a ring label per point, from the
  storage order or by clustering elevation angles), :func:`scan_continuity`.
* ``depth_edges.py`` — LiDAR depth-edge points, along and across the rings:
  :func:`lidar_edges`, :class:`LidarEdges`; within a camera's view: :func:`view_edges`,
  :func:`in_widened_view`; how much of an edge's neighbourhood is edges too (leaves):
  :func:`edge_clutter`.
* ``image_edges.py`` — image edge maps: :func:`image_edge_map` (oriented Sobel gradients and
  Levinson's inverse distance transform).
* ``probes.py`` — the probes of the local-optimality test: :func:`probe_perturbations`,
  :func:`fixed_magnitude_perturbations`, the default probes ``PROBE_DEG``, ``PROBE_M``,
  ``PROBE_N``.
* ``scorer.py`` — the score ``J(T)`` of extrinsics on one frame: :class:`AlignmentScorer`
  (caches a frame's edge maps and LiDAR edge points, scores many extrinsics at once; the
  local-optimality test), :func:`alignment_score`, :func:`local_optimality`; the score's
  definition and the handling of distortion.
* ``detector.py`` — the miscalibration detector: :func:`detector_statistic`,
  :func:`miscalibration_auroc`, and the measured AUROCs.

The generic AUROC the detector reports is :func:`projfusion_core.metrics.auroc` (not part of
the signal; the network's confidence uses it too).
"""  # noqa: A005 - projfusion_core.signal, not a top-level module: no clash with the stdlib
from __future__ import annotations

from projfusion_core.signal.depth_edges import in_widened_view, lidar_edges, LidarEdges, view_edges
from projfusion_core.signal.detector import detector_statistic, miscalibration_auroc
from projfusion_core.signal.image_edges import image_edge_map
from projfusion_core.signal.probes import fixed_magnitude_perturbations, probe_perturbations
from projfusion_core.signal.rings import lidar_rings, scan_continuity
from projfusion_core.signal.scorer import alignment_score, AlignmentScorer, local_optimality

__all__ = [
    "lidar_rings",
    "scan_continuity",
    "lidar_edges",
    "image_edge_map",
    "AlignmentScorer",
    "alignment_score",
    "local_optimality",
    "probe_perturbations",
    "fixed_magnitude_perturbations",
    "detector_statistic",
    "miscalibration_auroc",
    "LidarEdges",
    "in_widened_view",
    "view_edges",
]
