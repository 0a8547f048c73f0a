"""How a per-frame estimate reaches ``~/extrinsic``: the :class:`Fusion` protocol and its gates.

:class:`ThresholdFusion` (accept a confident estimate as it is), :class:`TemporalFusionAdapter`
(``projfusion_core.fusion.TemporalFusion``: a robust sliding-window mean) and
:class:`RefinementGateAdapter` (``projfusion_core.fusion.RefinementGate``: the gate of the
windowed refinement); :data:`PRIOR_COVARIANCE`, the covariance reported without a window.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Protocol

import numpy as np


class Fusion(Protocol):
    """Temporal fusion + gating of per-frame estimates.

    Required: ``update``, ``reset``. Optional, used when present: ``min_confidence`` (set by
    ``CalibrationPipeline.min_confidence``), ``last_reason``, ``last_covariance`` (6×6, order
    x y z rot_x rot_y rot_z; copied into ``Estimate.covariance``), ``last_update`` (an object
    with ``reason``), ``bind_initial(T)`` (called with the pipeline's ``T_initial``) and
    ``forget_window()`` (empty the history but keep the accepted extrinsic; called when the
    stream jumps back in time — else ``reset``).
    """

    def update(self, estimate: np.ndarray, confidence: float,
               stamp_ns: int) -> np.ndarray | None:
        """Feed one finite estimate; return the extrinsic to accept now, or None.

        When it returns None, set ``last_reason`` to say why.
        """

    def reset(self) -> None:
        """Forget the history (called by ``CalibrationPipeline.reset`` and on time jumps)."""


#: 6×6 covariance reported without a window (:class:`ThresholdFusion`): a fixed "barely
#: known" prior, (5 cm)² on x y z and (2°)² on rot_x rot_y rot_z — the L2 success bounds and
#: ``TemporalFusion``'s default outlier thresholds.
PRIOR_COVARIANCE = np.diag([0.05 ** 2] * 3 + [math.radians(2.0) ** 2] * 3)


class ThresholdFusion:
    """No temporal fusion: accept an estimate as it is when ``confidence ≥ min_confidence``.

    ``last_covariance`` is always :data:`PRIOR_COVARIANCE` (one estimate has no spread).
    """

    def __init__(self, min_confidence: float = 0.5) -> None:
        self.min_confidence = float(min_confidence)
        self.last_reason = ""
        self.last_covariance = PRIOR_COVARIANCE.copy()

    def update(self, estimate: np.ndarray, confidence: float,
               stamp_ns: int) -> np.ndarray | None:
        if confidence >= self.min_confidence:
            self.last_reason = ""
            return np.array(estimate, dtype=np.float64, copy=True)
        self.last_reason = "low_confidence"
        return None

    def reset(self) -> None:
        self.last_reason = ""


#: ``TemporalFusion`` reasons for which the adapter returns the accepted extrinsic.
FUSION_ACCEPT_REASONS = frozenset({"initialized", "moved", "moved_rate_limited",
                                   "within_deadband"})
#: ``TemporalFusion`` reasons for which the adapter returns None (``last_reason`` says which).
FUSION_REFUSE_REASONS = frozenset({"low_confidence", "invalid_estimate", "too_few_estimates",
                                   "no_agreement", "views_disagree"})


class _FusionAdapter:
    """The part the adapters over a ``projfusion_core.fusion`` object share.

    The object is ``self.fusion``, with ``update``, ``reset(T)``, ``min_confidence`` and
    ``accepted_T``; shared are the initial extrinsic the adapters start from and return to, the
    gate threshold, and the record of the last update.
    """

    fusion: Any

    def _start(self, T_initial: np.ndarray | None) -> None:
        self._T_initial = None if T_initial is None else np.array(T_initial, dtype=np.float64)
        self.last_reason = ""
        self.last_update: Any = None
        self.last_covariance: np.ndarray | None = None

    @property
    def min_confidence(self) -> float:
        return float(self.fusion.min_confidence)

    @min_confidence.setter
    def min_confidence(self, value: float) -> None:
        self.fusion.min_confidence = float(value)

    @property
    def T_initial(self) -> np.ndarray | None:
        return None if self._T_initial is None else self._T_initial.copy()

    @property
    def accepted_T(self) -> np.ndarray | None:
        """The fusion's accepted extrinsic (``T_initial`` until an update moves it)."""
        return self.fusion.accepted_T

    def bind_initial(self, T_initial: np.ndarray) -> None:
        """Use ``T_initial`` from now on, and :meth:`reset` to it."""
        self._T_initial = np.array(T_initial, dtype=np.float64)
        self.reset()

    def _record(self, u: Any) -> np.ndarray | None:
        """Keep the ``FusionUpdate``; the accepted extrinsic for the accepting reasons."""
        self.last_update = u
        self.last_covariance = np.array(u.covariance, dtype=np.float64, copy=True)
        self.last_reason = u.reason
        if u.reason in FUSION_ACCEPT_REASONS and u.accepted_T is not None:
            return np.array(u.accepted_T, dtype=np.float64, copy=True)
        return None

    def reset(self) -> None:
        """Return the accepted extrinsic to ``T_initial`` and forget the history."""
        self.fusion.reset(self._T_initial)
        self.last_reason = ""
        self.last_update = None
        self.last_covariance = None


class TemporalFusionAdapter(_FusionAdapter):
    """:class:`Fusion` over ``projfusion_core.fusion.TemporalFusion``.

    ``TemporalFusion``: a robust sliding-window SE(3) mean, agreement hysteresis, deadband,
    rate limit.

    Args:
        T_initial: the accepted extrinsic to start from and to return to on :meth:`reset`. A
            :class:`CalibrationPipeline` binds it to its own ``T_initial`` (:meth:`bind_initial`),
            so the accepted extrinsic always starts at the pipeline's initial extrinsic.
        window_size, max_age_s, min_confidence, min_agree, agree_rot_deg, agree_trans_m,
        max_step_rot_deg, max_step_trans_m, **kwargs: ``TemporalFusion``'s (degrees, metres,
            seconds).

    :meth:`update` takes the stamp in nanoseconds (``TemporalFusion`` works in seconds) and
    returns the fusion's accepted extrinsic when its reason is one of
    :data:`FUSION_ACCEPT_REASONS` — also ``within_deadband``: the window agrees with the accepted
    extrinsic, which is confirmed without moving — else None, with ``last_reason`` the
    fusion's reason (:data:`FUSION_REFUSE_REASONS`). ``last_update`` is the whole
    ``FusionUpdate``; ``last_covariance`` its 6×6 window covariance (order x y z rot_x rot_y
    rot_z).
    """

    def __init__(self, T_initial: np.ndarray | None = None, *, window_size: int = 10,
                 max_age_s: float = 10.0, min_confidence: float = 0.5, min_agree: int = 3,
                 agree_rot_deg: float = 1.0, agree_trans_m: float = 0.03,
                 max_step_rot_deg: float = 0.5, max_step_trans_m: float = 0.02,
                 **kwargs: Any) -> None:
        from projfusion_core.fusion import TemporalFusion

        self._start(T_initial)
        self.fusion = TemporalFusion(
            window_size=int(window_size), max_age_s=float(max_age_s),
            min_confidence=float(min_confidence), min_agree=int(min_agree),
            agree_rot_deg=float(agree_rot_deg), agree_trans_m=float(agree_trans_m),
            max_step_rot_deg=float(max_step_rot_deg), max_step_trans_m=float(max_step_trans_m),
            T_initial=self._T_initial, **kwargs)

    def update(self, estimate: np.ndarray, confidence: float,
               stamp_ns: int) -> np.ndarray | None:
        return self._record(self.fusion.update(estimate, float(confidence),
                                               int(stamp_ns) * 1e-9))

    def forget_window(self) -> None:
        """Empty the window, keeping the accepted extrinsic (the stream jumped back in time)."""
        self.fusion.reset(self.fusion.accepted_T)
        self.last_update = None


class RefinementGateAdapter(_FusionAdapter):
    """:class:`Fusion` over ``projfusion_core.fusion.RefinementGate``.

    Estimates of the windowed refinement pass when confident, and move the accepted extrinsic
    only beyond the deadband (Mahalanobis, under their own covariance), rate-limited.
    ``update`` takes the estimate's covariance (order x y z rot_x rot_y rot_z);
    ``last_covariance`` is it, floored.
    """

    takes_covariance = True

    def __init__(self, T_initial: np.ndarray | None = None, *, min_confidence: float = 0.5,
                 deadband_sigma: float = 3.5, max_step_rot_deg: float = 0.5,
                 max_step_trans_m: float = 0.02, step_fraction: float = 0.25) -> None:
        from projfusion_core.fusion import RefinementGate

        self._start(T_initial)
        self.fusion = RefinementGate(min_confidence=float(min_confidence),
                                     deadband_sigma=float(deadband_sigma),
                                     max_step_rot_deg=float(max_step_rot_deg),
                                     max_step_trans_m=float(max_step_trans_m),
                                     step_fraction=float(step_fraction),
                                     T_initial=self._T_initial)

    @property
    def deadband_sigma(self) -> float:
        return float(self.fusion.deadband_sigma)

    @deadband_sigma.setter
    def deadband_sigma(self, value: float) -> None:
        self.fusion.deadband_sigma = float(value)

    @property
    def step_fraction(self) -> float:
        return float(self.fusion.step_fraction)

    @step_fraction.setter
    def step_fraction(self, value: float) -> None:
        self.fusion.set_step_fraction(value)

    def update(self, estimate: np.ndarray, confidence: float, stamp_ns: int,
               covariance: np.ndarray | None = None,
               support: Callable[[np.ndarray, np.ndarray], bool] | None = None
               ) -> np.ndarray | None:
        """Feed one estimate with its covariance; return the extrinsic to accept now, or None.

        ``support(T_new, T_accepted)``: whether the estimate's evidence backs a move (the
        refinement's :meth:`~projfusion_core.refine.WindowedCalibrator.supports`).
        """
        cov = PRIOR_COVARIANCE if covariance is None else covariance
        return self._record(self.fusion.update(estimate, float(confidence), cov,
                                               int(stamp_ns) * 1e-9, support=support))

    def forget_window(self) -> None:
        """Nothing to forget: the gate keeps no window (the refinement's window is cleared)."""
        self.last_update = None
