"""Temporal fusion and gating of per-frame extrinsic estimates (no ROS).

Per-frame estimates ``(T_cl 4×4, confidence, stamp_s)`` go through :meth:`TemporalFusion.update`:

1. **Gating** — non-finite or non-rigid estimates and estimates with ``confidence <
   min_confidence`` never enter the window.
2. **Window** — the last ``window_size`` accepted-for-fusion estimates no older than
   ``max_age_s`` (relative to the newest stamp). A stamp that goes back by more than
   ``max_age_s`` (a replay restarted) empties the window first.
3. **Robust SE(3) mean** — start at the weighted *medoid* (the estimate with the least
   confidence-weighted sum of normalised distances to the others, which a minority of outliers
   cannot move); mark as outliers the estimates whose residual to the current mean exceeds
   ``outlier_rot_deg`` or ``outlier_trans_m``; re-estimate from the inliers — rotation: the
   confidence-weighted geodesic (Karcher) mean, initialised with the chordal L2 mean (weighted
   sum of matrices projected on SO(3) by SVD); translation: a confidence-weighted Huber
   M-estimate (scale ``agree_trans_m``) started at the weighted median — and repeat until the
   inlier set stops changing.
4. **Hysteresis** — the accepted extrinsic moves only when at least ``min_agree`` inliers lie
   within ``agree_rot_deg`` / ``agree_trans_m`` of the robust mean AND the mean differs from the
   accepted extrinsic by more than the deadband (``deadband_rot_deg`` / ``deadband_trans_m``).
5. **Rate limit** — it then moves along the SE(3) geodesic towards the mean,
   ``A ← exp(s·log(M·A⁻¹))·A``, with the largest ``s ∈ (0, 1]`` that keeps the step within
   ``max_step_rot_deg`` and ``max_step_trans_m``.

Distances follow the project's error convention (DESIGN.md): between ``T1`` and ``T2`` they are
the rotation angle and the translation norm of ``ΔT = T1·T2⁻¹`` (camera optical frame).

Covariance (:attr:`FusionUpdate.covariance`): the confidence-weighted spread of the window's
inliers about the robust mean, 6×6 in the order of ``geometry_msgs/PoseWithCovariance``:
``[x, y, z, rot_x, rot_y, rot_z]`` — translation residuals ``t_i − t_mean`` (m, in the camera
optical frame, the TransformStamped's ``header.frame_id``) then rotation residuals
``log(R_i·R_meanᵀ)`` (rad, about the fixed camera axes). Units m², m·rad, rad². With fewer than
two inliers it is ``diag(outlier_trans_m², …, outlier_rot², …)`` (a "barely known" value).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
import math
from typing import Callable

import numpy as np

from projfusion_core.rotations import (rigidity_problem, se3_exp_np, se3_inverse_np,
                                       se3_log_np, so3_exp_np, so3_log_np)

__all__ = ["FusionUpdate", "TemporalFusion", "RefinementGate", "robust_se3_mean",
           "karcher_mean_rotation", "chordal_mean_rotation", "weighted_median", "huber_mean",
           "transform_distance", "step_towards", "error_vector"]

# reasons reported by TemporalFusion.update
REASON_LOW_CONFIDENCE = "low_confidence"
REASON_INVALID = "invalid_estimate"
REASON_TOO_FEW = "too_few_estimates"
REASON_NO_AGREEMENT = "no_agreement"
REASON_DEADBAND = "within_deadband"
REASON_INITIALIZED = "initialized"
REASON_MOVED = "moved"
REASON_MOVED_LIMITED = "moved_rate_limited"
# reported by RefinementGate.update when the views of the estimate's window do not back a move
REASON_VIEWS_DISAGREE = "views_disagree"


# ---------------------------------------------------------------------------------------------
# SE(3) helpers (numpy float64)
# ---------------------------------------------------------------------------------------------

def transform_distance(T1: np.ndarray, T2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(rotation angle in rad, translation norm in m)`` of ``ΔT = T1·T2⁻¹``.

    Broadcasts over leading dimensions.
    """
    D = np.asarray(T1, dtype=np.float64) @ se3_inverse_np(np.asarray(T2, dtype=np.float64))
    R = D[..., :3, :3]
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    a = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                        R[..., 1, 0] - R[..., 0, 1]], -1)
    ang = np.arctan2(np.linalg.norm(a, axis=-1), c)
    return ang, np.linalg.norm(D[..., :3, 3], axis=-1)


def _project_so3(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    S = np.eye(3)
    S[2, 2] = np.sign(np.linalg.det(U @ Vt)) or 1.0
    return U @ S @ Vt


def chordal_mean_rotation(R: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Weighted chordal L2 mean of rotations (n, 3, 3): ``Σ wᵢ Rᵢ`` projected on SO(3) (SVD)."""
    R = np.asarray(R, dtype=np.float64)
    w = np.ones(R.shape[0]) if w is None else np.asarray(w, dtype=np.float64)
    return _project_so3(np.einsum("n,nij->ij", w, R))


def karcher_mean_rotation(R: np.ndarray, w: np.ndarray | None = None, iters: int = 50,
                          tol: float = 1e-12) -> np.ndarray:
    """Weighted geodesic (Karcher) mean of rotations (n, 3, 3).

    The minimiser of ``Σ wᵢ ‖log(Rᵢ·Mᵀ)‖²``, by the fixed-point iteration
    ``M ← exp(Σ wᵢ log(Rᵢ Mᵀ) / Σ wᵢ)·M`` started at the chordal mean. For rotations about one
    axis (angles within π of each other) it is the rotation by the weighted mean angle.
    """
    R = np.asarray(R, dtype=np.float64)
    w = np.ones(R.shape[0]) if w is None else np.asarray(w, dtype=np.float64)
    w = w / w.sum()
    M = chordal_mean_rotation(R, w)
    for _ in range(iters):
        d = so3_log_np(R @ M.T)  # (n, 3) residuals in the fixed (left) frame
        step = (w[:, None] * d).sum(0)
        M = so3_exp_np(step) @ M
        if float(step @ step) < tol:
            break
    return _project_so3(M)


def weighted_median(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Per-column weighted median of ``x`` (n, d) with weights ``w`` (n,).

    The lower weighted median; the average of the two middle values when the cumulative weight
    hits exactly ½.
    """
    x = np.asarray(x, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    out = np.empty(x.shape[1])
    for j in range(x.shape[1]):
        o = np.argsort(x[:, j], kind="mergesort")
        cw = np.cumsum(w[o]) / w.sum()
        k = int(np.searchsorted(cw, 0.5))
        if k < len(o) - 1 and abs(cw[k] - 0.5) < 1e-12:
            out[j] = 0.5 * (x[o[k], j] + x[o[k + 1], j])
        else:
            out[j] = x[o[min(k, len(o) - 1)], j]
    return out


def huber_mean(x: np.ndarray, w: np.ndarray, delta: float, iters: int = 20) -> np.ndarray:
    """Weighted Huber M-estimate of the centre of points ``x`` (n, d).

    On the Euclidean norm of the residual, scale ``delta``; by iteratively reweighted least
    squares from the weighted median.
    """
    x = np.asarray(x, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    c = weighted_median(x, w)
    for _ in range(iters):
        r = np.linalg.norm(x - c, axis=1)
        hw = w * np.where(r <= delta, 1.0, delta / np.maximum(r, 1e-300))
        c_new = (hw[:, None] * x).sum(0) / hw.sum()
        if np.linalg.norm(c_new - c) < 1e-12:
            c = c_new
            break
        c = c_new
    return c


@dataclass
class RobustMean:
    """Result of :func:`robust_se3_mean`: the mean ``T`` and a boolean inlier mask."""

    T: np.ndarray
    inliers: np.ndarray


def robust_se3_mean(Ts: np.ndarray, w: np.ndarray | None = None,
                    outlier_rot_rad: float = math.radians(2.0),
                    outlier_trans_m: float = 0.05, huber_m: float = 0.03,
                    max_iters: int = 10) -> RobustMean:
    """Robust confidence-weighted mean of transforms ``Ts`` (n, 4, 4).

    See the module docstring (medoid start, threshold outlier rejection, Karcher rotation mean,
    Huber translation mean, iterated until the inlier set is stable).
    """
    Ts = np.asarray(Ts, dtype=np.float64)
    n = Ts.shape[0]
    w = np.ones(n) if w is None else np.asarray(w, dtype=np.float64)
    if n == 0:
        raise ValueError("robust_se3_mean: no transforms")
    # weighted medoid under the normalised L1 distance rot/θ_r + trans/θ_t
    dr, dt = transform_distance(Ts[:, None], Ts[None, :])
    cost = (w[None, :] * (dr / outlier_rot_rad + dt / outlier_trans_m)).sum(1)
    M = Ts[int(np.argmin(cost))].copy()
    inl = np.zeros(n, bool)
    for _ in range(max_iters):
        r_rot, r_tr = transform_distance(Ts, M[None])
        new = (r_rot <= outlier_rot_rad) & (r_tr <= outlier_trans_m)
        if not new.any():  # keep at least the medoid
            new = np.zeros(n, bool)
            new[int(np.argmin(cost))] = True
        if np.array_equal(new, inl):
            break
        inl = new
        M = np.eye(4)
        M[:3, :3] = karcher_mean_rotation(Ts[inl, :3, :3], w[inl])
        M[:3, 3] = huber_mean(Ts[inl, :3, 3], w[inl], huber_m)
    return RobustMean(M, inl)


# ---------------------------------------------------------------------------------------------
# temporal fusion
# ---------------------------------------------------------------------------------------------

def step_towards(A: np.ndarray, M: np.ndarray, max_rot_deg: float,
                 max_trans_m: float, fraction: float = 0.0) -> tuple[np.ndarray, bool]:
    """Step from ``A`` along the SE(3) geodesic towards ``M``.

    Returns ``(exp(s·log(M·A⁻¹))·A, limited)`` with the largest ``s ≤ 1`` whose step
    ``ΔT = A'·A⁻¹`` stays within the rotation (degrees) and translation (metres) limits;
    ``limited`` when ``s < 1``. With ``fraction`` > 0 each limit is at least that fraction of
    the rotation / translation of ``M·A⁻¹`` (far targets are approached geometrically).
    """
    if fraction > 0:
        ang, tr = transform_distance(M, A)
        max_rot_deg = max(max_rot_deg, fraction * math.degrees(ang))
        max_trans_m = max(max_trans_m, fraction * float(tr))
    xi = se3_log_np(M @ se3_inverse_np(A))
    max_r = math.radians(max_rot_deg)
    max_t = max_trans_m

    def within(s: float) -> bool:
        D = se3_exp_np(s * xi)
        ang, tr = transform_distance(D, np.eye(4))
        return ang <= max_r * (1 + 1e-9) and tr <= max_t * (1 + 1e-9)

    if within(1.0):
        return np.array(M, dtype=np.float64, copy=True), False
    # rotation angle of exp(s·ξ) is s·θ exactly; its translation grows ~linearly in s:
    # try s0 and a few smaller values in one batched evaluation, largest admissible wins
    th = float(np.linalg.norm(xi[:3]))
    vn = float(np.linalg.norm(xi[3:]))
    s0 = min(1.0, max_r / th if th > 0 else 1.0, max_t / vn if vn > 0 else 1.0)
    cand = s0 * np.linspace(1.0, 0.5, 51)
    ang, tr = transform_distance(se3_exp_np(cand[:, None] * xi[None]), np.eye(4)[None])
    ok = (ang <= max_r * (1 + 1e-9)) & (tr <= max_t * (1 + 1e-9))
    s = float(cand[int(np.argmax(ok))]) if ok.any() else 0.0
    return se3_exp_np(s * xi) @ A, True


@dataclass
class FusionUpdate:
    """What :meth:`TemporalFusion.update` decided.

    ``accepted_T``: the accepted extrinsic after this update (4×4 copy; None until one is known —
    no ``T_initial`` and no agreeing window yet); ``changed``: whether this update moved it;
    ``reason``: one of ``low_confidence``, ``invalid_estimate``, ``too_few_estimates``,
    ``no_agreement``, ``within_deadband``, ``initialized``, ``moved``, ``moved_rate_limited``
    (and :class:`RefinementGate`'s ``views_disagree``);
    ``covariance``: 6×6 window spread (module docstring; order x y z rot_x rot_y rot_z);
    ``inliers``: number of window inliers; ``window``: number of estimates in the window;
    ``mean_T``: the window's robust mean (None when the window is empty); ``agree``: inliers
    within the agreement thresholds of the mean.
    """

    accepted_T: np.ndarray | None
    changed: bool
    reason: str
    covariance: np.ndarray
    inliers: int
    window: int
    mean_T: np.ndarray | None = None
    agree: int = 0


@dataclass
class _Entry:
    T: np.ndarray
    confidence: float
    stamp_s: float


@dataclass
class TemporalFusion:
    """Sliding-window fusion of per-frame extrinsic estimates with gating and hysteresis.

    See the module docstring. Thresholds in degrees / metres; ``T_initial`` (optional) is the
    accepted extrinsic to start from (else the first agreeing window's mean is adopted as is).
    """

    window_size: int = 10
    max_age_s: float = 10.0
    min_confidence: float = 0.5
    min_agree: int = 3
    agree_rot_deg: float = 1.0
    agree_trans_m: float = 0.03
    max_step_rot_deg: float = 0.5
    max_step_trans_m: float = 0.02
    outlier_rot_deg: float = 2.0
    outlier_trans_m: float = 0.05
    deadband_rot_deg: float = 0.1
    deadband_trans_m: float = 0.005
    T_initial: np.ndarray | None = None
    _window: deque = field(init=False, repr=False)
    _accepted: np.ndarray | None = field(init=False, repr=False, default=None)
    _last_stamp: float | None = field(init=False, repr=False, default=None)

    def __post_init__(self):
        if self.window_size < 1:
            raise ValueError(f"window_size must be >= 1, got {self.window_size}")
        if self.min_agree < 1:
            raise ValueError(f"min_agree must be >= 1, got {self.min_agree}")
        if self.max_step_rot_deg <= 0 or self.max_step_trans_m <= 0:
            raise ValueError("max_step_rot_deg and max_step_trans_m must be positive")
        self._window = deque(maxlen=int(self.window_size))
        self.reset(self.T_initial)

    # -- state -------------------------------------------------------------------------------
    def reset(self, T_initial: np.ndarray | None = None) -> None:
        """Empty the window and set the accepted extrinsic to ``T_initial`` (or to unknown)."""
        self._window.clear()
        self._last_stamp = None
        if T_initial is None:
            self._accepted = None
        else:
            T = np.array(T_initial, dtype=np.float64)
            if rigidity_problem(T) is not None:
                raise ValueError("reset: T_initial must be a finite 4x4 rigid transform")
            self._accepted = T

    @property
    def accepted_T(self) -> np.ndarray | None:
        """The accepted extrinsic (a copy), or None while unknown."""
        return None if self._accepted is None else self._accepted.copy()

    @property
    def window(self) -> list[tuple[np.ndarray, float, float]]:
        """The window's ``(T, confidence, stamp_s)`` entries, oldest first (copies)."""
        return [(e.T.copy(), e.confidence, e.stamp_s) for e in self._window]

    # -- update ------------------------------------------------------------------------------
    def _prior_covariance(self) -> np.ndarray:
        return np.diag([self.outlier_trans_m ** 2] * 3
                       + [math.radians(self.outlier_rot_deg) ** 2] * 3)

    def _result(self, changed: bool, reason: str, cov: np.ndarray | None = None, inliers: int = 0,
                mean_T: np.ndarray | None = None, agree: int = 0) -> FusionUpdate:
        return FusionUpdate(self.accepted_T, changed, reason,
                            self._prior_covariance() if cov is None else cov, inliers,
                            len(self._window), None if mean_T is None else mean_T.copy(), agree)

    def _expire(self, stamp_s: float) -> None:
        while self._window and self._window[0].stamp_s < stamp_s - self.max_age_s:
            self._window.popleft()

    def update(self, T: np.ndarray, confidence: float = 1.0,
               stamp_s: float | None = None) -> FusionUpdate:
        """Feed one estimate; returns the :class:`FusionUpdate`.

        ``stamp_s`` defaults to the previous stamp + 1 s (or 0).
        """
        if stamp_s is None:
            stamp_s = 0.0 if self._last_stamp is None else self._last_stamp + 1.0
        stamp_s = float(stamp_s)
        if self._last_stamp is not None and stamp_s < self._last_stamp - self.max_age_s:
            self._window.clear()  # time went backwards (replay restarted): start over
        self._last_stamp = stamp_s if self._last_stamp is None else max(self._last_stamp, stamp_s)
        self._expire(self._last_stamp)

        T = np.asarray(T, dtype=np.float64)
        conf = float(confidence)
        if rigidity_problem(T) is not None or not math.isfinite(conf):
            return self._evaluate(gated=REASON_INVALID)
        if conf < self.min_confidence:
            return self._evaluate(gated=REASON_LOW_CONFIDENCE)
        self._window.append(_Entry(T.copy(), conf, stamp_s))
        return self._evaluate()

    def _evaluate(self, gated: str | None = None) -> FusionUpdate:
        """Take the robust mean of the window; move the accepted extrinsic if the window agrees.

        Never when this call's estimate was gated: then the state is reported unchanged.
        """
        if not self._window:
            return self._result(False, gated or REASON_TOO_FEW)
        Ts = np.stack([e.T for e in self._window])
        w = np.array([e.confidence for e in self._window])
        rm = robust_se3_mean(Ts, w, math.radians(self.outlier_rot_deg), self.outlier_trans_m,
                             huber_m=self.agree_trans_m)
        M, inl = rm.T, rm.inliers
        n_in = int(inl.sum())
        cov = self._covariance(Ts[inl], w[inl], M) if n_in >= 2 else None
        r_rot, r_tr = transform_distance(Ts[inl], M[None])
        agree = int(((r_rot <= math.radians(self.agree_rot_deg))
                     & (r_tr <= self.agree_trans_m)).sum())
        res = {"cov": cov, "inliers": n_in, "mean_T": M, "agree": agree}
        if gated is not None:
            return self._result(False, gated, **res)
        if len(self._window) < self.min_agree:
            return self._result(False, REASON_TOO_FEW, **res)
        if agree < self.min_agree:
            return self._result(False, REASON_NO_AGREEMENT, **res)
        if self._accepted is None:
            self._accepted = M.copy()
            return self._result(True, REASON_INITIALIZED, **res)
        d_rot, d_tr = transform_distance(M, self._accepted)
        if d_rot <= math.radians(self.deadband_rot_deg) and d_tr <= self.deadband_trans_m:
            return self._result(False, REASON_DEADBAND, **res)
        new, limited = self._step_towards(M)
        self._accepted = new
        return self._result(True, REASON_MOVED_LIMITED if limited else REASON_MOVED, **res)

    def _step_towards(self, M: np.ndarray) -> tuple[np.ndarray, bool]:
        return step_towards(self._accepted, M, self.max_step_rot_deg, self.max_step_trans_m)

    @staticmethod
    def _covariance(Ts: np.ndarray, w: np.ndarray, M: np.ndarray) -> np.ndarray:
        """Weighted covariance of ``[t_i − t_M, log(R_i·R_Mᵀ)]`` (order x y z rot_x rot_y rot_z)."""
        dt = Ts[:, :3, 3] - M[:3, 3]
        dr = so3_log_np(Ts[:, :3, :3] @ M[:3, :3].T)
        X = np.concatenate([dt, dr], axis=1)
        wn = w / w.sum()
        return np.einsum("n,ni,nj->ij", wn, X, X)


# ---------------------------------------------------------------------------------------------
# gating of windowed refinements
# ---------------------------------------------------------------------------------------------

def error_vector(T: np.ndarray, T_ref: np.ndarray) -> np.ndarray:
    """Return ``[x, y, z, rot_x, rot_y, rot_z]`` (m, rad) of ``ΔT = T·T_ref⁻¹``.

    Its translation and the rotation vector of its rotation (the covariance order of
    ``geometry_msgs``).
    """
    D = np.asarray(T, dtype=np.float64) @ se3_inverse_np(np.asarray(T_ref, dtype=np.float64))
    return np.concatenate([D[:3, 3], so3_log_np(D[:3, :3]).reshape(3)])


@dataclass
class RefinementGate:
    """Gating of estimates that already integrate a window of frames (the windowed refinement).

    No second averaging — consecutive window estimates share most of their frames.

    An estimate with ``confidence < min_confidence`` (or non-rigid, or without a finite
    covariance) changes nothing. A passing one moves the accepted extrinsic — which starts at
    ``T_initial`` — only when it differs from it by more than ``deadband_sigma`` (Mahalanobis
    distance under the estimate's covariance; else ``within_deadband``: the accepted extrinsic
    is confirmed as it is), by at most ``max_step_rot_deg`` / ``max_step_trans_m`` per update,
    or ``step_fraction`` of the way to the estimate where that is more (``moved_rate_limited``;
    a move goes on, deadband or not, until a step reaches the estimate; a far estimate is
    approached geometrically, a near one at the fixed rate): a correct initial extrinsic is
    kept, not replaced by an estimate
    that agrees with it within its uncertainty. Once a window's estimate has moved the accepted
    extrinsic (or set it: no ``T_initial``), the deadband is ``moved_deadband_sigma`` (at most
    ``deadband_sigma``): a fuller window replaces what a partly filled one set when they disagree
    by more than that (on the KITTI drive a window at 10–14 views was accepted 7.5 cm off, and
    its 16-view estimate, 3.7 cm off, lay within the 3.5σ deadband: ≈ 9 cm there). A move is
    made only when the ``support`` given to :meth:`update` (if any) backs it (else
    ``views_disagree``: nothing moves). Without ``T_initial`` the first passing estimate is
    adopted (``initialized``). The reported covariance is the accepted
    extrinsic's (see :meth:`update`), the estimate's part floored at ``min_std_trans_m`` /
    ``min_std_rot_deg`` per axis; before any estimate passed, a "barely known" 5 cm / 2°.
    """

    min_confidence: float = 0.5
    deadband_sigma: float = 3.5
    max_step_rot_deg: float = 0.5
    max_step_trans_m: float = 0.02
    min_std_trans_m: float = 0.002
    min_std_rot_deg: float = 0.02
    T_initial: np.ndarray | None = None
    step_fraction: float = 0.25
    moved_deadband_sigma: float = 1.0
    _accepted: np.ndarray | None = field(init=False, repr=False, default=None)
    _moving: bool = field(init=False, repr=False, default=False)
    _left_initial: bool = field(init=False, repr=False, default=False)
    _report: np.ndarray | None = field(init=False, repr=False, default=None)

    def __post_init__(self):
        if self.max_step_rot_deg <= 0 or self.max_step_trans_m <= 0 or self.deadband_sigma < 0 \
                or not self.moved_deadband_sigma >= 0:
            raise ValueError("RefinementGate: max steps must be > 0, deadband_sigma and "
                             "moved_deadband_sigma >= 0")
        self.set_step_fraction(self.step_fraction)
        self.reset(self.T_initial)

    def set_step_fraction(self, value: float) -> None:
        """Set ``step_fraction`` (checked: in [0, 1])."""
        value = float(value)
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"RefinementGate: step_fraction must be in [0, 1], got {value}")
        self.step_fraction = value

    def reset(self, T_initial: np.ndarray | None = None) -> None:
        self._accepted = None if T_initial is None else np.array(T_initial, dtype=np.float64)
        self._moving = False
        self._left_initial = False
        self._report = None

    @property
    def accepted_T(self) -> np.ndarray | None:
        return None if self._accepted is None else self._accepted.copy()

    def floored(self, cov: np.ndarray) -> np.ndarray:
        """``cov`` (6×6) with each axis' variance at least the floor's (and symmetric)."""
        c = 0.5 * (np.asarray(cov, dtype=np.float64) + np.asarray(cov, dtype=np.float64).T)
        floor = np.array([self.min_std_trans_m] * 3 + [math.radians(self.min_std_rot_deg)] * 3) ** 2
        d = np.diag(c)
        return c + np.diag(np.maximum(floor - d, 0.0))

    def update(self, T: np.ndarray, confidence: float, covariance: np.ndarray,
               stamp_s: float | None = None,
               support: Callable[[np.ndarray, np.ndarray], bool] | None = None) -> FusionUpdate:
        """Gate one estimate ``T`` with its ``confidence`` and 6×6 ``covariance``.

        The returned covariance is that of the ACCEPTED extrinsic: the estimate's (floored) widened
        by the outer product of what still separates the two (inside the deadband, or while a
        rate-limited move goes on); after a refused estimate, the last one reported.

        ``support(T_new, T_accepted)``: whether the evidence behind ``T`` backs moving the
        accepted extrinsic to ``T_new`` (the rate-limited step); a move it does not back is
        refused (``views_disagree``).
        """
        T = np.asarray(T, dtype=np.float64)
        cov = np.asarray(covariance, dtype=np.float64).reshape(6, 6)
        ok = (rigidity_problem(T) is None and math.isfinite(float(confidence))
              and np.isfinite(cov).all())
        if not ok:
            return FusionUpdate(self.accepted_T, False, REASON_INVALID, self._last_report(), 0, 1)
        if confidence < self.min_confidence:
            return FusionUpdate(self.accepted_T, False, REASON_LOW_CONFIDENCE,
                                self._last_report(), 0, 1)
        est_cov = self.floored(cov)
        if self._accepted is None:
            self._accepted = T.copy()
            self._left_initial = True
            return self._done(True, REASON_INITIALIZED, est_cov, T)
        e = error_vector(T, self._accepted)
        d2 = float(e @ np.linalg.solve(est_cov, e))
        band = (min(self.moved_deadband_sigma, self.deadband_sigma) if self._left_initial
                else self.deadband_sigma)
        if d2 <= band ** 2 and not self._moving:
            return self._done(False, REASON_DEADBAND, est_cov, T)
        # once it moves, it follows the estimates until a step reaches one (hysteresis: a move
        # does not stop at the deadband's edge)
        new, limited = step_towards(self._accepted, T, self.max_step_rot_deg,
                                    self.max_step_trans_m, self.step_fraction)
        if support is not None and not support(new, self._accepted):
            return FusionUpdate(self.accepted_T, False, REASON_VIEWS_DISAGREE,
                                self._last_report(), 0, 1, T.copy(), 0)
        self._accepted = new
        self._moving = limited
        self._left_initial = True
        return self._done(True, REASON_MOVED_LIMITED if limited else REASON_MOVED, est_cov, T)

    def _done(self, changed: bool, reason: str, est_cov: np.ndarray,
              T: np.ndarray) -> FusionUpdate:
        gap = error_vector(T, self._accepted)
        self._report = est_cov + np.outer(gap, gap)
        return FusionUpdate(self.accepted_T, changed, reason, self._report.copy(), 1, 1,
                            T.copy(), 1)

    def _last_report(self) -> np.ndarray:
        if self._report is not None:
            return self._report.copy()
        return np.diag([0.05 ** 2] * 3 + [math.radians(2.0) ** 2] * 3)
