"""The network proposes, the geometry decides: per-frame calibration over a window of views.

:class:`WindowedCalibrator` is the one policy the ROS pipeline (node and replay) and
``projfusion-eval --window`` share. For each frame (rectified image, points, ``K``, stamp):

1. the frame's edge evidence joins the :class:`EvidenceWindow` (diverse views only); a frame
   without LiDAR edges in view or without image edges gives no estimate (:class:`NoEvidence`):
   the window would be unchanged, and an estimate published for such a frame would not rest
   on it;
2. **detector**: the window's local optimality at the current estimate (the summed score
   against ±1° / ±5 cm probes about every camera axis); a margin below
   ``detector_margin`` means "looks far off";
3. **network** (``network``: ``"auto"`` = when the estimate looks off or has never been
   verified, ``"always"``, ``"never"``): the learned calibrator refines the frame from the
   current estimate; its proposal is considered only within twice the bounds of a move
   (``2 × max_rot_deg`` / ``2 × max_trans_m`` of the current estimate: the network's training
   range, beyond which its answer means nothing) and taken only if it raises the window's
   objective at every pyramid level (the coarsest, whose wide basin compares far-apart
   extrinsics fairly, and the finer ones, which a single view's coarse map cannot fool);
4. **refinement** (:func:`refine_extrinsic`) from the chosen start, with the prior at the
   current estimate (a taken proposal is where the search starts, not what it believes): the
   global stage (several starts, coarse to fine) when the estimate looked off, the proposal
   was taken, nothing was verified yet or a quarter of the window is new since the last one;
   else a polish at the two finest levels. The global stage also searches from the extrinsic
   the window started from (its anchor) and from a proposal that was not taken: an estimate
   made from the first few frames may sit in another basin than the full window's optimum;
5. **confidence**: the window's local optimality at the refined estimate, the error its
   curvature predicts, the window fill, how far the estimate still moves (this update, the
   last few) and how close the best optimum of another basin comes (an ambiguous window),
   mapped to [0, 1] by a logistic mapping
   (:data:`REFINE_FEATURES`; fitted by ``python -m projfusion_core.refine.fit_confidence``).

The refined estimate becomes the current estimate of the next frame, accepted or not; what is
published is the pipeline's (fusion/gating) decision.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import json
import math
from pathlib import Path
import time
from typing import Any, Protocol

import numpy as np

from projfusion_core.confidence import ConfidenceMapping
from projfusion_core.signal.probes import probe_perturbations
from .evidence import DEFAULT_LEVELS, FrameEvidence, PIXEL_LEVELS
from .objective import WindowObjective
from .search import refine_extrinsic, RefinementResult, relative_error, SearchSettings
from .window import EvidenceWindow

__all__ = ["RefineSettings", "WindowEstimate", "WindowedCalibrator", "REFINE_FEATURES",
           "NoEvidence", "NETWORK_MODES", "window_optimality", "default_refine_mapping",
           "load_refine_mapping", "SHIPPED_MAPPING", "SUPPORT_MIN_FRACTION", "unfitted_evidence",
           "UNFITTED_EVIDENCE_CONFIDENCE", "MAX_FITTED_RING_GAP_DEG",
           "MAX_FITTED_ISOLATED_FRACTION", "MIN_FITTED_AZIMUTH_COVERAGE", "MIN_FITTED_IMAGE_SNR"]

NETWORK_MODES = ("auto", "always", "never")
#: the evidence pyramids of ``RefineSettings.pyramid``
PYRAMIDS = {"angular": DEFAULT_LEVELS, "pixel": PIXEL_LEVELS}
#: features of the refinement's confidence (see :meth:`WindowedCalibrator.features`)
REFINE_FEATURES = ("window_margin", "log_frames", "log_std_trans_cm", "log_std_rot_deg",
                   "log_move_trans_cm", "log_drift_trans_cm", "log_drift_rot_deg",
                   "log_runner_up_gap")
#: log_runner_up_gap when no candidate of another basin was found (an unambiguous window)
NO_RUNNER_UP_GAP = 1e-2
#: the fine starts of ``RefineSettings.fine_starts``: degrees about, metres along each axis. On the
#: shared KITTI drive the finest level's best lay 0.3-0.4° / 4-6 cm from where the coarse levels
#: held the estimate (a pitch / vertical-translation trade)
FINE_START_ROT_DEG = 0.3
FINE_START_TRANS_M = 0.03
#: the confidence of a window holding LiDAR evidence of a kind the mapping was not fitted on is
#: at most this (:func:`unfitted_evidence`, the limits below): e.g. edges from the angular range
#: image (a cloud without scan rings; on synthetic rosette drives, seed 300, 6 drives, the
#: mapping gave 0.87-0.99 to windows 6-16 cm off and 4 were accepted outside L2) or rings
#: sparser than :data:`MAX_FITTED_RING_GAP_DEG` (synthetic 16-beam drives, seed 300: 0.80-0.85
#: to windows 17-18 cm off, 2 of 6 accepted outside L2, one of them from within L2; a mapping
#: refitted with 16- and 32-beam drives did not separate them either)
UNFITTED_EVIDENCE_CONFIDENCE = 0.25
#: the sparsest rings of the confidence fit's data (KITTI's HDL-64 0.4°, synthetic 64 beams;
#: checked on 32 beams: nuScenes' 0.9-1.35° in the cameras' views, synthetic 1.33°, no false
#: accept in 6 drives), degrees between adjacent rings
MAX_FITTED_RING_GAP_DEG = 1.6
#: the most lone returns among a window's along-ring edges (mean over its views) of the evidence
#: the mapping covers (``LidarEdges.isolated_fraction`` in a view's evidence crop: real
#: clear-weather frames of five rigs and the KITTI drive 0.05-0.29, synthetic clear 64 / 32
#: beams 0-0.01 / 0.17-0.19; synthetic fog 0.60 (64 beams) and 0.33-0.38 (32 beams), where
#: 32-beam drives, seed 300, had 3-4 of 6 windows accepted outside L2, 2 of them from within L2)
MAX_FITTED_ISOLATED_FRACTION = 0.32
#: the mapping was fitted on spinning LiDARs (full 360° sweeps): a cloud covering less of the
#: azimuths (``LidarEdges.azimuth_coverage``: a solid-state raster; a driver cropping the cloud
#: to the camera) is outside it. Synthetic 120° rasters (seed 300, 6 drives): confidence
#: 0.76-0.96 at 4-12 cm off, 4 of 6 accepted outside L2, 1 from within L2
MIN_FITTED_AZIMUTH_COVERAGE = 0.5
#: the least image contrast over noise (the window's median view; ``FrameEvidence.image_snr``)
#: of the evidence the mapping covers: real clear frames of five rigs and the KITTI drive
#: 113-440, synthetic clear 70-103 and fog 37-93; synthetic night (the scene lit at 8 %, sensor
#: noise) 4.3-5.4, where 64-beam drives (seed 300) had one of 6 windows accepted outside L2
MIN_FITTED_IMAGE_SNR = 15.0
#: updates over which the drift feature measures how far the estimate still moves
DRIFT_UPDATES = 5
#: :meth:`WindowedCalibrator.supports`: the least fraction of the window's views whose own score
#: a move must raise
SUPPORT_MIN_FRACTION = 0.5
#: the shipped, fitted mapping (``python -m projfusion_core.refine.fit_confidence``)
SHIPPED_MAPPING = Path(__file__).resolve().parents[1] / "weights" / "refine_confidence.json"


class NoEvidence(ValueError):
    """No estimate: the frame, or every frame of the window, has no alignment evidence."""


class NetworkCalibrator(Protocol):
    """What the policy needs of the learned calibrator (``projfusion_core.Calibrator``)."""

    def calibrate(self, image_rgb: np.ndarray, points: np.ndarray, K: np.ndarray,
                  T_init: np.ndarray, steps: int = 3) -> Any:
        """Return a result with ``T_cl`` (4×4)."""


@dataclass(frozen=True)
class RefineSettings:
    """The ``refine.*`` parameters (degrees, metres).

    Attributes:
        window_size: views held (>= 1).
        diversity_threshold: view-descriptor correlation above which a frame replaces its
            look-alike instead of taking a slot.
        max_rot_deg / max_trans_m: bound of one update's move from its start.
        prior_rot_deg / prior_trans_m / prior_weight: the prior around the current estimate
            (σ per axis; weight in frames' worth of the objective).
        network: when the learned calibrator is asked (:data:`NETWORK_MODES`).
        detector_margin: the window's local-optimality margin below which the current
            estimate looks far off (network + global stage).
        crop_margin_deg: edges within this many degrees of the view are kept per frame.
        starts: extra starts of the global stage.
        min_information: see :class:`SearchSettings` (constrained directions).
        information_scale: see :class:`SearchSettings` (covariance scale).
        view_std_rot_deg / view_std_trans_m: see :class:`SearchSettings` (each view's bias, of
            which ``1/√n`` stays in the window's covariance).
        level_steps: the pattern search's steps per pyramid level (see :class:`SearchSettings`).
        translation_min_views: a window of fewer views (its effective views:
            ``EvidenceWindow.effective_views``) is a few-view window (1 = none; a
            ``window_size`` of 1, single-shot use, always is one): its search covers the
            rotation only and keeps the current estimate's translation
            (``SearchSettings.hold_translation``), with the across-ring edges at
            ``cross_ring_weight``. On a drive the first views' translation moves help the
            later windows, so the default is none there. A rotation-only update verifies no
            translation: with ``network`` "auto" the network is asked again on the next one.
        cross_ring_weight: weight of the LiDAR depth edges across the rings relative to those
            along them in a few-view window's search (one view's edges along the rings leave
            the pitch loose); 0 = none. New frames get them, at this weight, when some window
            can be a few-view one; a frame keeps the weight it was added with.
        intensity_edges_weight: LiDAR reflectance edges (road markings, signs) join each new
            frame's depth edges with this fraction of the along-ring depth edges' summed
            weight; 0 = none (see :class:`FrameEvidence`).
        fine_starts: a global stage also refines the 12 fine starts (±0.3° about, ±3 cm along
            each axis of the start; the 6 rotations in a few-view window) from the second
            pyramid level on, skipping the coarsest, whose wide fall-off can prefer another
            basin than the finest level's (see :mod:`~projfusion_core.refine.search`). About
            3.5× the cost of a global stage; for offline use.
        pyramid: the evidence pyramid's pixels: ``"angular"`` (each level's pixel about the same
            angle on every camera: :data:`~projfusion_core.refine.evidence.DEFAULT_LEVELS`) or
            ``"pixel"`` (fixed factors 4, 2, 1 of the camera's pixels, as tuned on KITTI).
        edge_local_mean_deg: each image edge map minus its mean over a box this many degrees
            wide (``image_edge_map``'s ``local_mean_deg``: points moved into foliage or facades
            gain nothing on average); 0 = off.
    """

    window_size: int = 20
    diversity_threshold: float = 0.95
    max_rot_deg: float = 5.0
    max_trans_m: float = 0.5
    prior_rot_deg: float = 2.0
    prior_trans_m: float = 0.10
    prior_weight: float = 0.02
    network: str = "auto"
    detector_margin: float = 0.0
    crop_margin_deg: float = 15.0
    starts: int = 8
    min_information: float = 4.0
    information_scale: float = 200.0
    view_std_rot_deg: float = SearchSettings().view_std_rot_deg
    view_std_trans_m: float = SearchSettings().view_std_trans_m
    level_steps: tuple = SearchSettings().level_steps
    translation_min_views: int = 1
    cross_ring_weight: float = 0.3
    intensity_edges_weight: float = 0.0
    fine_starts: bool = False
    edge_local_mean_deg: float = 0.0
    pyramid: str = "angular"

    def __post_init__(self) -> None:
        if self.pyramid not in PYRAMIDS:
            raise ValueError(f"refine.pyramid: expected one of {sorted(PYRAMIDS)}, got "
                             f"{self.pyramid!r}")
        if self.window_size < 1:
            raise ValueError(f"refine.window_size: expected >= 1, got {self.window_size}")
        if self.translation_min_views < 1:
            raise ValueError(f"refine.translation_min_views: expected >= 1, got "
                             f"{self.translation_min_views}")
        if self.network not in NETWORK_MODES:
            raise ValueError(f"refine.network: expected one of {NETWORK_MODES}, got "
                             f"{self.network!r}")
        if not (self.cross_ring_weight >= 0):
            raise ValueError(f"refine.cross_ring_weight: expected >= 0, got "
                             f"{self.cross_ring_weight}")
        if not (self.intensity_edges_weight >= 0):
            raise ValueError(f"refine.intensity_edges_weight: expected >= 0, got "
                             f"{self.intensity_edges_weight}")
        if not (self.edge_local_mean_deg >= 0):
            raise ValueError(f"refine.edge_local_mean_deg: expected >= 0, got "
                             f"{self.edge_local_mean_deg}")
        if not (self.crop_margin_deg > 0):
            raise ValueError(f"refine.crop_margin_deg: expected > 0, got {self.crop_margin_deg}")
        self.search()   # the search settings check the rest

    def search(self, global_stage: bool = True, views: float | None = None) -> SearchSettings:
        """Return the :class:`SearchSettings` of an update of a window of ``views`` views.

        Of the global stage, or of the two finest levels; for a few-view window
        (:meth:`few_views`; ``views`` None: not) rotation only, with the across-ring edges.
        """
        base = SearchSettings()
        few = self.few_views(views)
        fine = self.fine_starts and global_stage
        steps = tuple(tuple(float(v) for v in lv) for lv in self.level_steps)
        first = 0 if global_stage else max(len(steps) - 2, 0)
        return SearchSettings(
            level_steps=steps[first:], first_level=first,
            max_rot_deg=self.max_rot_deg, max_trans_m=self.max_trans_m,
            prior_rot_deg=self.prior_rot_deg, prior_trans_m=self.prior_trans_m,
            prior_weight=self.prior_weight, starts=self.starts if global_stage else 0,
            keep=base.keep if global_stage else 1, min_information=self.min_information,
            information_scale=self.information_scale,
            view_std_rot_deg=self.view_std_rot_deg, view_std_trans_m=self.view_std_trans_m,
            hold_translation=few, cross_ring=few,
            fine_start_rot_deg=FINE_START_ROT_DEG if fine else 0.0,
            fine_start_trans_m=FINE_START_TRANS_M if fine else 0.0)

    @property
    def few_view_limit(self) -> int:
        """Return the view count below which a window is a few-view window.

        ``translation_min_views``; at least 2 for ``window_size`` 1, whose one view is all it
        ever has.
        """
        return max(self.translation_min_views, 2) if self.window_size == 1 \
            else self.translation_min_views

    def few_views(self, views: float | None) -> bool:
        """Tell whether a window of ``views`` views is a few-view window (None: no).

        ``views``: the window's effective views (``EvidenceWindow.effective_views``: a standing
        car's frames are one view), which may be fractional.
        """
        return views is not None and views < self.few_view_limit

    @property
    def frame_cross_ring_weight(self) -> float:
        """The across-ring weight new frames are built with (0 when no window is few-view)."""
        return self.cross_ring_weight if self.few_view_limit > 1 else 0.0


@dataclass
class WindowEstimate:
    """One frame's outcome of :meth:`WindowedCalibrator.update`.

    Attributes:
        T_cl: 4×4 refined extrinsic (``T_cl``).
        T_start: where the refinement started (the current estimate or the proposal).
        T_current: the current estimate the frame came with.
        T_network: the network's proposal, or None when it was not asked.
        network_taken: the proposal raised the window's objective and became the start.
        looked_off: the detector's verdict on ``T_current``.
        detector_margin: the window's local-optimality margin at ``T_current``.
        refinement: the :class:`RefinementResult`.
        confidence: in [0, 1] (P(L2 success) under the mapping).
        features: the confidence features (:data:`REFINE_FEATURES`) and more.
        window: ``{"frames", "outcome", "bytes"}``.
        timings: milliseconds per stage.
        confidence_capped: why ``confidence`` was capped at
            :data:`UNFITTED_EVIDENCE_CONFIDENCE` (:func:`unfitted_evidence`), "" if it was not.
    """

    T_cl: np.ndarray
    T_start: np.ndarray
    T_current: np.ndarray
    T_network: np.ndarray | None
    network_taken: bool
    looked_off: bool
    detector_margin: float
    refinement: RefinementResult
    confidence: float
    features: dict
    window: dict
    timings: dict = field(default_factory=dict)
    confidence_capped: str = ""

    @property
    def covariance(self) -> np.ndarray:
        return self.refinement.covariance


def unfitted_evidence(frames) -> str:
    """Say why the confidence mapping does not cover a window's LiDAR evidence ("" if it does).

    The first that holds, of: ``"no_rings"``: a view's edges came from the angular range image
    (a cloud without scan rings); ``"not_spinning"``: a view's cloud covers less than
    :data:`MIN_FITTED_AZIMUTH_COVERAGE` of the azimuths (a solid-state LiDAR);
    ``"sparse_rings"``: a view's rings lie more than :data:`MAX_FITTED_RING_GAP_DEG` apart;
    ``"lone_returns"``: more than :data:`MAX_FITTED_ISOLATED_FRACTION` of the views' along-ring
    edges are lone returns on average (fog, dust); ``"noisy_image"``: the median view's image
    edges stand less than :data:`MIN_FITTED_IMAGE_SNR` times above its noise (night). Such a
    window's confidence is at most :data:`UNFITTED_EVIDENCE_CONFIDENCE`.
    """
    edges = [f.edges for f in frames]
    if any(e.structure != "rings" for e in edges):
        return "no_rings"
    if any(e.azimuth_coverage < MIN_FITTED_AZIMUTH_COVERAGE for e in edges):
        return "not_spinning"
    if any(e.ring_gap_deg > MAX_FITTED_RING_GAP_DEG for e in edges):
        return "sparse_rings"
    if edges and float(np.mean([e.isolated_fraction for e in edges])) > \
            MAX_FITTED_ISOLATED_FRACTION:
        return "lone_returns"
    if frames and float(np.median([f.image_snr for f in frames])) < MIN_FITTED_IMAGE_SNR:
        return "noisy_image"
    return ""


def window_optimality(frames, T: np.ndarray, level: int = -1) -> dict:
    """Local optimality of ``T`` for a window.

    ``J`` at ``T`` against the 12 axis probes (±1° about, ±5 cm along each camera axis) at
    ``level`` (default the finest).

    Returns ``{"margin": (ΣJ(T) − mean_probes ΣJ)/ΣJ(T), "frame_fraction": the fraction of
    frames whose own score beats their probes' mean, "frame_margin_median": the median of the
    frames' own margins, "score": ΣJ(T)}``.
    """
    frames = list(frames)
    lv = level % len(frames[0].levels)
    obj = WindowObjective(frames, lv, T)
    G = np.concatenate([np.eye(4)[None], probe_perturbations((1.0,), (0.05,), 0)])
    V = obj.per_frame_values(G)                    # (13, frames)
    s0, sp = V[0], V[1:].mean(axis=0)
    total = float(s0.sum())
    with np.errstate(divide="ignore", invalid="ignore"):
        m_f = np.where(s0 > 0, (s0 - sp) / s0, 0.0)
    return {"margin": float((total - sp.sum()) / total) if total > 0 else 0.0,
            "frame_fraction": float(np.mean(s0 > sp)), "frame_margin_median": float(np.median(m_f)),
            "score": total}


def default_refine_mapping() -> ConfidenceMapping:
    """Hand-set mapping used when no fitted one is found.

    Confident when most frames are locally optimal and the predicted translation error is small.
    """
    return ConfidenceMapping(REFINE_FEATURES,
                             mean=[0.1, math.log(8.0), 0.0, -2.0, 0.0, 0.0, -1.0, -6.0],
                             std=[0.02, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
                             weights=[1.0, 0.5, -1.0, -1.0, -0.5, -0.5, -0.5, 0.5], bias=0.0,
                             threshold=0.5, fit={"kind": "hand-set default, not fitted"})


def load_refine_mapping(path: str | Path | None = None) -> ConfidenceMapping:
    """Load the fitted mapping at ``path`` (default: the shipped one), else the hand-set default."""
    p = Path(path) if path else SHIPPED_MAPPING
    if not p.is_file():
        if path:
            raise FileNotFoundError(f"refinement confidence mapping {p}: no such file")
        return default_refine_mapping()
    try:
        return ConfidenceMapping.from_dict(json.loads(p.read_text()), features=REFINE_FEATURES)
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"refinement confidence mapping {p}: {exc}") from None


class WindowedCalibrator:
    """Per-frame "network proposes, geometry decides" calibration (see the module docstring).

    Args:
        network: the learned calibrator (``calibrate(image, points, K, T_init, steps)``), or
            None (geometry only).
        settings: :class:`RefineSettings`.
        mapping: confidence mapping over :data:`REFINE_FEATURES` (default: the shipped one).
        levels: the evidence pyramid (default: ``settings.pyramid``'s).
    """

    def __init__(self, network: NetworkCalibrator | None = None,
                 settings: RefineSettings | None = None, mapping: ConfidenceMapping | None = None,
                 levels=None) -> None:
        self.network = network
        self.settings = settings or RefineSettings()
        self.mapping = mapping if mapping is not None else load_refine_mapping()
        self.levels = tuple(PYRAMIDS[self.settings.pyramid] if levels is None else levels)
        self._check_levels(self.settings)
        self.window = EvidenceWindow(self.settings.window_size, self.settings.diversity_threshold)
        self._verified = False
        self._new_since_global = 0
        self._anchor: np.ndarray | None = None
        self._history: list[np.ndarray] = []
        self._runner_up_gap = NO_RUNNER_UP_GAP
        self.last: WindowEstimate | None = None
        #: the latest :meth:`support` asked through :meth:`supports`
        self.last_support: dict | None = None

    def reset(self) -> None:
        """Forget the window and everything built on it (verification, anchor, history)."""
        self.window.clear()
        self._forget_progress()
        self.last = None

    def _check_levels(self, settings: RefineSettings) -> None:
        if len(settings.level_steps) != len(self.levels):
            raise ValueError(f"refine: {len(settings.level_steps)} level_steps for "
                             f"{len(self.levels)} pyramid levels; give one per level")

    def _forget_progress(self) -> None:
        """Forget the state built on the window's views (not the views themselves)."""
        self._verified = False
        self._new_since_global = 0
        self._anchor = None
        self._history = []
        self._runner_up_gap = NO_RUNNER_UP_GAP

    def configure(self, settings: RefineSettings) -> None:
        """Apply new settings; the window keeps its frames (trimmed to the new size)."""
        self._check_levels(settings)
        self.settings = settings
        self.window.max_frames = settings.window_size
        self.window.diversity_threshold = settings.diversity_threshold
        frames = self.window.frames
        if len(frames) > settings.window_size:
            self.window.clear()
            for f in frames[-settings.window_size:]:
                self.window.add(f)

    def evidence(self, image: np.ndarray, points: np.ndarray, K: np.ndarray,
                 T_ref: np.ndarray, stamp_ns: int,
                 rings: np.ndarray | None = None) -> FrameEvidence:
        """One frame's evidence, cropped around ``T_ref``.

        ``rings``: (N,) integer ring (laser) index of each of ``points`` (a driver's ``ring``
        field), or None: inferred from the storage order / elevations.
        """
        return FrameEvidence(image, points, K, T_ref, stamp_ns=stamp_ns, levels=self.levels,
                             crop_margin_deg=self.settings.crop_margin_deg, rings=rings,
                             intensity_weight=self.settings.intensity_edges_weight,
                             cross_ring_weight=self.settings.frame_cross_ring_weight,
                             edge_kw=({"local_mean_deg": self.settings.edge_local_mean_deg}
                                      if self.settings.edge_local_mean_deg > 0 else None))

    def _proposal_wins(self, frames: list, T_current: np.ndarray, T_net: np.ndarray,
                       views: float | None = None) -> bool:
        """Tell whether the network's proposal ``T_net`` wins over ``T_current``.

        It does when it lies within twice the move bounds of ``T_current`` and scores higher than
        it at every pyramid level of the objective the window's search maximises (a few-view
        window's with the across-ring edges).
        """
        st = self.settings
        move = relative_error(T_net[None], T_current)[0]
        if (np.linalg.norm(move[:3]) > 2.0 * math.radians(st.max_rot_deg)
                or np.linalg.norm(move[3:]) > 2.0 * st.max_trans_m):
            return False
        pair = relative_error(np.stack([T_current, T_net]), T_current)
        for level in range(len(frames[0].levels)):
            v = WindowObjective(frames, level, T_current,
                                st.few_views(len(frames) if views is None else views)
                                ).values(pair)
            if not v[1] > v[0]:
                return False
        return True

    def update(self, image: np.ndarray, points: np.ndarray, K: np.ndarray, stamp_ns: int,
               T_current: np.ndarray, steps: int = 3,
               rings: np.ndarray | None = None) -> WindowEstimate:
        """Add the frame and refine the window's estimate from ``T_current``.

        The frame: rectified ``image``, ``points`` in the LiDAR frame, ``K``, and optionally
        the points' ``rings`` (:meth:`evidence`). See the module docstring.
        """
        st = self.settings
        T_current = np.asarray(T_current, dtype=np.float64)
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        ev = self.evidence(image, points, K, T_current, stamp_ns, rings)
        outcome = self.window.add(ev)
        if outcome == "camera_changed":       # another camera: what was verified was for the old
            self._forget_progress()
        frames = self.window.frames
        timings["evidence_ms"] = (time.perf_counter() - t0) * 1e3
        timings.update(getattr(ev, "timings", {}))
        if not frames:
            raise NoEvidence("no frame of the window has LiDAR edges near the camera's view "
                             "and image edges (dark or washed-out images, or no points in view)")
        if outcome == "no_edges":  # the window did not change: no estimate from this frame
            raise NoEvidence("this frame has no LiDAR edges near the camera's view or no image "
                             f"edges; it was not added to the window ({len(frames)} views)")
        # the different viewpoints the frames give (a standing car's are one): what the
        # few-view rule and the views' bias in the covariance count
        views = self.window.effective_views()

        t1 = time.perf_counter()
        det = window_optimality(frames, T_current)
        looked_off = det["margin"] < st.detector_margin
        timings["detector_ms"] = (time.perf_counter() - t1) * 1e3

        T_start, T_net, taken = T_current, None, False
        ask = st.network == "always" or (st.network == "auto"
                                         and (looked_off or not self._verified))
        if self.network is not None and ask:
            t2 = time.perf_counter()
            try:
                res = self.network.calibrate(image, points, K, T_current, steps=steps)
                T_net = np.asarray(getattr(res, "T_cl", res), dtype=np.float64)
                for k, v in (getattr(res, "timings", None) or {}).items():
                    if k.endswith("_ms"):   # preprocess, encoders, steps (a list), total
                        timings[f"network.{k}"] = float(np.sum(v))
                if not np.all(np.isfinite(T_net)):
                    T_net = None
            except FloatingPointError:
                T_net = None
            timings["network_ms"] = (time.perf_counter() - t2) * 1e3
            if T_net is not None:
                taken = self._proposal_wins(frames, T_current, T_net, views)
                if taken:
                    T_start = T_net

        t3 = time.perf_counter()
        global_stage = (looked_off or taken or not self._verified
                        or self._new_since_global >= max(1, len(frames) // 4))
        self._new_since_global = 0 if global_stage else self._new_since_global + (
            outcome in ("added", "evicted_oldest", "replaced_similar"))
        if self._anchor is None:
            self._anchor = T_current.copy()
        extra = [self._anchor] if global_stage else []
        if T_net is not None and not taken and global_stage:
            extra.append(T_net)
        # the prior stays at the current estimate: a proposal is a start, not a belief (the
        # network answers its training rig; a prior at its answer held a one-view window there)
        search = st.search(global_stage, views)
        ref = refine_extrinsic(frames, T_start, T_current, search, extra, views=views)
        timings["refine_ms"] = (time.perf_counter() - t3) * 1e3

        t4 = time.perf_counter()
        feats = self.features(frames, ref, views)
        feats.update(self._motion_features(ref.T_cl, T_current))
        if global_stage:       # a polish has one candidate: the last global stage's verdict holds
            ru = ref.objective.get("runner_up")
            self._runner_up_gap = NO_RUNNER_UP_GAP if ru is None else max(ru["gap"], 1e-6)
        feats["log_runner_up_gap"] = math.log(self._runner_up_gap)
        conf = float(self.mapping.predict(np.array([[feats[k] for k in REFINE_FEATURES]]))[0])
        capped = unfitted_evidence(frames)
        if capped:
            conf = min(conf, UNFITTED_EVIDENCE_CONFIDENCE)
        timings["confidence_ms"] = (time.perf_counter() - t4) * 1e3
        if conf >= self.mapping.threshold and not search.hold_translation:
            self._verified = True   # (a rotation-only update verified no translation)
        feats.update({"detector_margin": det["margin"], "looked_off": looked_off,
                      "network_taken": taken, "global_stage": global_stage,
                      "rotation_only": search.hold_translation,
                      "confidence_capped": float(bool(capped)),
                      "gain": ref.gain, "constrained_directions": ref.constrained_directions})
        timings["window_update_ms"] = (time.perf_counter() - t1) * 1e3
        est = WindowEstimate(T_cl=ref.T_cl, T_start=T_start, T_current=T_current, T_network=T_net,
                             network_taken=taken, looked_off=looked_off,
                             detector_margin=det["margin"], refinement=ref, confidence=conf,
                             features=feats,
                             window={"frames": len(frames), "outcome": outcome,
                                     "bytes": self.window.nbytes},
                             timings=timings, confidence_capped=capped)
        self.last = est
        return est

    def support(self, T_new: np.ndarray, T_old: np.ndarray) -> dict:
        """Report what the window's views say of moving the extrinsic from ``T_old`` to ``T_new``.

        Both 4×4 ``T_cl``; each view on its own, at the finest pyramid level.

        Returns ``{"views", "fraction"`` (of views whose own score is higher at ``T_new``),
        ``"gain_without_newest"`` (the summed score change of all views but the newest: the
        frame an update is published on), ``"older_fraction"`` (the fraction of those views
        whose own score is higher), ``"backed"``: a fraction of at least
        :data:`SUPPORT_MIN_FRACTION` and, from two views on, a positive gain without the
        newest view and at least that fraction of the views before it}``: the newest view and
        one other of four do not move it (synthetic drive 11: three good views and one whose
        points claim 8-12 cm, 5 of 6 such moves of 2.8-4.7 cm were backed by the fraction and the
        summed gain alone once the synthetic rings stopped joining at 0° and the views' spurious
        edges there stopped holding them; none with the older views' fraction). (How many views
        an accepted estimate needs is the pipeline's ``refine.min_views``: a one-view window is
        judged by its view alone.)
        """
        frames = self.window.frames
        if not frames:
            return {"views": 0, "fraction": 0.0, "gain_without_newest": 0.0, "backed": False}
        T_old = np.asarray(T_old, dtype=np.float64)
        G = np.stack([np.eye(4), np.asarray(T_new, dtype=np.float64) @ np.linalg.inv(T_old)])
        V = WindowObjective(frames, len(frames[0].levels) - 1, T_old).per_frame_values(G)
        gain = V[1] - V[0]
        newest = int(np.argmax([f.stamp_ns for f in frames]))
        without = float(gain.sum() - gain[newest])
        fraction = float(np.mean(gain > 0))
        older = np.delete(gain, newest)
        older_fraction = float(np.mean(older > 0)) if older.size else 1.0
        return {"views": len(frames), "fraction": fraction, "gain_without_newest": without,
                "older_fraction": older_fraction,
                "backed": fraction >= SUPPORT_MIN_FRACTION and (
                    len(frames) < 2 or (without > 0
                                        and older_fraction >= SUPPORT_MIN_FRACTION))}

    def supports(self, T_new: np.ndarray, T_old: np.ndarray) -> bool:
        """Tell whether the window backs moving the extrinsic from ``T_old`` to ``T_new``.

        It does when at least :data:`SUPPORT_MIN_FRACTION` of its views score higher there, and
        the views without the newest one do too (no single frame moves it; see :meth:`support`).
        """
        self.last_support = self.support(T_new, T_old)
        return bool(self.last_support["backed"])

    def _motion_features(self, T: np.ndarray, T_current: np.ndarray) -> dict:
        """Measure how far this update moved the estimate, and over the last updates.

        The last :data:`DRIFT_UPDATES` updates (log cm / log deg, floored): an estimate still on
        the move has not converged.
        """
        move = relative_error(T, T_current)[0]
        self._history.append(T.copy())
        del self._history[:-(DRIFT_UPDATES + 1)]
        drift = relative_error(T, self._history[0])[0]
        return {"log_move_trans_cm": math.log(max(100.0 * float(np.linalg.norm(move[3:])), 0.01)),
                "log_drift_trans_cm": math.log(max(100.0 * float(np.linalg.norm(drift[3:])),
                                                   0.01)),
                "log_drift_rot_deg": math.log(max(math.degrees(float(np.linalg.norm(drift[:3]))),
                                                  0.001))}

    @staticmethod
    def features(frames, ref: RefinementResult, views: float | None = None) -> dict:
        """Return the confidence features of a refinement (:data:`REFINE_FEATURES`).

        ``effective_views``: the window's effective views (``views``; None: its frames).
        ``log_frames`` stays the log of the frames: the shipped mapping weighs it negatively
        (fitted on windows of distinct views, where both are the same), so fewer effective views
        would raise a standing window's confidence (measured: a synthetic standing window of 9
        frames, 1 effective view, 0.979 at log 20, 0.992 at log 9, 0.9995 at log 1).
        """
        views = float(len(frames)) if views is None else float(views)
        opt = window_optimality(frames, ref.T_cl)
        std_t = max(float(np.max(ref.std_curvature[:3])) * 100.0, 1e-6)
        std_r = max(math.degrees(float(np.max(ref.std_curvature[3:]))), 1e-6)
        return {"window_margin": opt["margin"], "frame_fraction": opt["frame_fraction"],
                "frame_margin_median": opt["frame_margin_median"],
                "log_frames": math.log(max(len(frames), 1)), "effective_views": views,
                "log_std_trans_cm": math.log(std_t), "log_std_rot_deg": math.log(std_r)}
