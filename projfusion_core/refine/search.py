"""Maximise the windowed alignment objective over SE(3): coarse to fine, several starts, a prior.

:func:`refine_extrinsic` maximises

    Φ(T) = Σ_f J_f(T) − ½·w·‖ξ(T)/σ‖²,   ξ(T) = the error [ω, δt] of T against T_prior,

(``J_f``: frame f's normalised edge score at the current pyramid level, ``σ = (σ_rot ×3,
σ_trans ×3)`` and ``w`` = ``prior_weight``, in frames' worth) from ``T_start``:

1. **Global stage** at the coarsest level: the start and ``starts`` perturbations of it
   (fixed-magnitude rotations and translations in seeded directions) are scored in one batch;
   the best ``keep`` are each refined by a pattern search.
2. **Coarse to fine**: every kept candidate, and the start itself, is refined again at each
   finer level (the pattern search's steps shrink level by level); the best by the finest
   level's Φ wins (a coarse level's optimum can lie in another basin than the finest's). The
   optional *fine starts* — ``T_start`` moved by ``±fine_start_rot_deg`` about and
   ``±fine_start_trans_m`` along each axis — join them at the second level, skipping the
   coarsest: its wide fall-off can hold every start in another basin than the finest's best
   (on the shared KITTI drive the coarse levels preferred a pitch / vertical-translation
   optimum 0.3–0.4° / 5.5–7 cm off, which the finest level scores lower than one ~3 cm off).
3. **Pattern search** (per level): the 12 moves ±step along each axis of ``[ω, δt]`` (camera
   frame) are scored in one batch; the best improving move, or the sum of the improving ones
   when that is better, is taken; with none, the steps halve until the level's end steps.
   Moves beyond ``max_rot_deg`` / ``max_trans_m`` from ``T_start`` are refused (bounded moves).
4. **Curvature**: the 6×6 Hessian of ``Σ_f J_f`` at the result by central differences (one
   batch of 73 candidates), in the coordinates ``[ω, δt]``.
5. **Constrained directions**: in prior-whitened coordinates, the eigen-directions of the
   data's information whose curvature is below ``min_information`` × the prior's are not
   constrained by the window: the result keeps T_prior's value along them.

The covariance (order x y z rot_x rot_y rot_z, m and rad, as ``geometry_msgs``) is
``(κ·(−H_data⁺ + w·diag(σ⁻²)))⁻¹`` with ``−H_data⁺`` the data information with negative
eigenvalues clipped to 0 and ``κ`` = ``information_scale`` (objective units → log-likelihood),
plus, per axis in quadrature, a systematic ``min_std`` and a per-view bias ``view_std / √n`` (``n``
the window's views; ``WindowedCalibrator`` passes its effective views: a standing car's frames
count once).
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math
from typing import Sequence

import numpy as np

from projfusion_core.geometry import so3_log_np
from .evidence import FrameEvidence
from .objective import perturbation_matrices, WindowObjective

__all__ = ["SearchSettings", "RefinementResult", "refine_extrinsic", "relative_error",
           "hessian_stencil"]

AXES = ("rot_x", "rot_y", "rot_z", "x", "y", "z")


@dataclass(frozen=True)
class SearchSettings:
    """Settings of :func:`refine_extrinsic` (degrees, metres, unitless weights).

    Attributes:
        level_steps: per pyramid level, ``(rot_start_deg, trans_start_m, rot_end_deg,
            trans_end_m)``: the pattern search's first and last step sizes.
        max_rot_deg / max_trans_m: bound of the result's distance from ``T_start``.
        prior_rot_deg / prior_trans_m: σ of the prior around ``T_prior``.
        prior_weight: ``w``, the prior's weight in frames' worth of objective.
        starts: extra starts of the global stage (0 = only ``T_start``).
        start_rot_deg / start_trans_m: their distance from ``T_start``.
        keep: candidates of the global stage carried to the finer levels.
        fine_start_rot_deg / fine_start_trans_m: the fine starts (see the module docstring;
            12, or the 6 rotations when the translation is held), for a search of two levels or
            more; 0 = none (the default: they cost ~3.5× a global stage; a polish has none).
            They do not count for ``runner_up`` (the confidence's ambiguity feature keeps the
            coarse stage's meaning it was fitted with).
        curvature_rot_deg / curvature_trans_m: central-difference steps of the Hessian.
        min_information: a direction is constrained when its data curvature is at least this
            many times the prior's (prior-whitened coordinates).
        information_scale: κ, objective units → log-likelihood, for the covariance. Fitted
            (``refine.fit_confidence``) so that the errors of evaluated windows match the
            reported variances; see ``projfusion_core/weights/README.md``.
        min_std_rot_deg / min_std_trans_m: a systematic error added in quadrature to every
            axis: the objective's optimum itself lies ~1 cm / ~0.1° from the truth on the
            drives measured (synthetic and real), which no curvature shows.
        view_std_rot_deg / view_std_trans_m: each view's own optimum lies a random offset of
            about this much from the truth (edges of the image that are not where the LiDAR's
            depth discontinuities are: beam footprint, motion during the scan, texture); the
            window's optimum keeps ``view_std / √n`` of it for ``n`` views, added in quadrature.
            No curvature shows it, and it is what makes a partly filled window's estimate
            wander: on the shared KITTI drive, 10 views put the optimum 7 cm from the reference
            calibration with every view agreeing, 20 views 3 cm; single real frames' optima lie
            0.16-1.7° from it. 0 = none.
        seed: of the global stage's start directions.
        first_level: the pyramid level ``level_steps[0]`` belongs to (a polish skips the
            coarse levels).
        hold_translation: search the rotation only (left rotations about the camera centre):
            the translation keeps ``T_start``'s and counts as not constrained by the window,
            so the result keeps ``T_prior``'s translation. A left rotation leaves the norm of
            the translation error ``t(T·T_gt⁻¹)`` unchanged. For windows of too few views, whose
            edges fix the rotation but trade translation for it.
        cross_ring: score the frames' few-view selection (their across-ring edges too, which
            pin the pitch where a view's edges along the rings do not; see
            :meth:`FrameEvidence.selection`).
    """

    level_steps: tuple[tuple[float, float, float, float], ...] = (
        (1.0, 0.08, 0.25, 0.02), (0.25, 0.02, 0.06, 0.005), (0.06, 0.005, 0.015, 0.00125))
    max_rot_deg: float = 4.0
    max_trans_m: float = 0.30
    prior_rot_deg: float = 2.0
    prior_trans_m: float = 0.10
    prior_weight: float = 0.02
    starts: int = 8
    start_rot_deg: float = 1.5
    start_trans_m: float = 0.08
    keep: int = 2
    fine_start_rot_deg: float = 0.0
    fine_start_trans_m: float = 0.0
    curvature_rot_deg: float = 0.1
    curvature_trans_m: float = 0.01
    min_information: float = 4.0
    information_scale: float = 200.0
    min_std_rot_deg: float = 0.1
    min_std_trans_m: float = 0.01
    view_std_rot_deg: float = 0.5
    view_std_trans_m: float = 0.10
    seed: int = 0
    first_level: int = 0
    hold_translation: bool = False
    cross_ring: bool = False

    def __post_init__(self) -> None:
        for name in ("max_rot_deg", "max_trans_m", "prior_rot_deg", "prior_trans_m",
                     "curvature_rot_deg", "curvature_trans_m", "information_scale",
                     "min_std_rot_deg", "min_std_trans_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"SearchSettings.{name}: expected > 0, got {v}")
        for name in ("view_std_rot_deg", "view_std_trans_m", "fine_start_rot_deg",
                     "fine_start_trans_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"SearchSettings.{name}: expected >= 0, got {v}")
        if not self.prior_weight > 0 or self.min_information < 0 or self.starts < 0 \
                or self.keep < 1:
            raise ValueError("SearchSettings: prior_weight must be > 0, min_information and "
                             "starts >= 0, keep >= 1")
        for steps in self.level_steps:
            if len(steps) != 4 or not all(s > 0 for s in steps) or steps[2] > steps[0] \
                    or steps[3] > steps[1]:
                raise ValueError(f"SearchSettings.level_steps: each level needs (rot_start, "
                                 f"trans_start, rot_end, trans_end) > 0, end <= start; got {steps}")

    def systematic_std(self, views: float) -> tuple[float, float]:
        """Return the systematic error of a window of ``views`` views: (metres, degrees) per axis.

        ``min_std`` and ``view_std / √views`` in quadrature (``views`` may be an effective,
        fractional count; at least 1).
        """
        n = max(float(views), 1.0)
        return (math.hypot(self.min_std_trans_m, self.view_std_trans_m / math.sqrt(n)),
                math.hypot(self.min_std_rot_deg, self.view_std_rot_deg / math.sqrt(n)))

    def steps(self, level: int) -> tuple[np.ndarray, np.ndarray]:
        """Return the first and last pattern-search step, each `[ω (rad), δt (m)]` (6,), at a level.

        Held axes have step 0 (the search does not move along them).
        """
        r0, t0, r1, t1 = self.level_steps[level]
        if self.hold_translation:
            t0 = t1 = 0.0
        return (np.array([math.radians(r0)] * 3 + [t0] * 3),
                np.array([math.radians(r1)] * 3 + [t1] * 3))

    @property
    def prior_sigma(self) -> np.ndarray:
        """σ (6,) in ``[ω (rad), δt (m)]`` order."""
        return np.array([math.radians(self.prior_rot_deg)] * 3 + [self.prior_trans_m] * 3)


@dataclass
class RefinementResult:
    """What :func:`refine_extrinsic` found.

    Attributes:
        T_cl: 4×4 refined extrinsic (constrained directions from the data, the others from
            ``T_prior``).
        covariance: 6×6, order x y z rot_x rot_y rot_z (m², m·rad, rad²), camera frame, of the
            error ``T_cl·T_true⁻¹``.
        std: per-axis standard deviations (6,) in that order (m, rad).
        std_curvature: the part of ``std`` that the curvature gives (without the systematic
            term): what the window's data determine.
        constrained: (6,) bool per axis x y z rot_x rot_y rot_z: the window determines it
            (its standard deviation is below half the prior's).
        information: eigenvalues (6,) of the data information in prior-whitened coordinates,
            descending, in units of the prior's (1 = as informative as the prior).
        constrained_directions: how many eigen-directions the window constrains.
        objective: Φ data term Σ_f J_f at the finest level: ``start`` (at T_start), ``final``
            (at T_cl), ``prior`` (at T_prior); ``gain`` = final − start; ``candidates``
            refined to the finest level and ``runner_up``: the best of them in another basin
            (farther than 0.1° / 1 cm) with ``gap`` (Φ below the best, per frame), ``rot_deg``,
            ``trans_m`` (its distance), or None.
        frames: frames in the window.
        evaluations: candidate extrinsics scored.
        hessian: 6×6 data Hessian in ``[ω, δt]`` coordinates (objective units per rad², m²).
    """

    T_cl: np.ndarray
    covariance: np.ndarray
    std: np.ndarray
    constrained: np.ndarray
    information: np.ndarray
    constrained_directions: int
    objective: dict
    frames: int
    evaluations: int
    hessian: np.ndarray = field(repr=False)
    std_curvature: np.ndarray = field(default_factory=lambda: np.zeros(6))

    @property
    def gain(self) -> float:
        return float(self.objective["final"] - self.objective["start"])


def relative_error(T: np.ndarray, T_ref: np.ndarray) -> np.ndarray:
    """``[ω (rad), δt (m)]`` (B, 6) of ``ΔT = T·T_ref⁻¹`` (the project's error convention)."""
    T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
    Ri = np.asarray(T_ref, dtype=np.float64)[:3, :3].T
    dR = T[:, :3, :3] @ Ri
    dt = T[:, :3, 3] - (dR @ np.asarray(T_ref, dtype=np.float64)[:3, 3][:, None])[..., 0]
    return np.concatenate([so3_log_np(dR).reshape(-1, 3), dt], axis=1)


def hessian_stencil(h: np.ndarray) -> np.ndarray:
    """Perturbations (73, 6) for a central-difference Hessian with steps ``h`` (6,).

    The centre, ±h_i (12), then (±h_i, ±h_j) for i < j (60).
    """
    n = len(h)
    rows = [np.zeros(n)]
    for i in range(n):
        for s in (1.0, -1.0):
            d = np.zeros(n)
            d[i] = s * h[i]
            rows.append(d)
    for i in range(n):
        for j in range(i + 1, n):
            for si, sj in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                d = np.zeros(n)
                d[i], d[j] = si * h[i], sj * h[j]
                rows.append(d)
    return np.array(rows)


def _hessian_from(values: np.ndarray, h: np.ndarray) -> np.ndarray:
    n = len(h)
    f0 = values[0]
    H = np.zeros((n, n))
    for i in range(n):
        H[i, i] = (values[1 + 2 * i] - 2 * f0 + values[2 + 2 * i]) / h[i] ** 2
    k = 1 + 2 * n
    for i in range(n):
        for j in range(i + 1, n):
            pp, pm, mp, mm = values[k:k + 4]
            H[i, j] = H[j, i] = (pp - pm - mp + mm) / (4 * h[i] * h[j])
            k += 4
    return H


class _Problem:
    """Φ at one level for candidates given as perturbations of the level's base extrinsic."""

    def __init__(self, frames, level, T_base, T_start, T_prior, settings: SearchSettings):
        self.obj = WindowObjective(frames, level, T_base, settings.cross_ring)
        self.T_base = T_base
        self.sigma = settings.prior_sigma
        self.w = settings.prior_weight
        # ΔT against the prior and against the start: G(δ)·(T_base·T⁻¹)
        self.B_prior = T_base @ np.linalg.inv(T_prior)
        self.B_start = T_base @ np.linalg.inv(T_start)
        self.max_rot = math.radians(settings.max_rot_deg)
        self.max_trans = settings.max_trans_m

    def data(self, delta: np.ndarray) -> np.ndarray:
        return self.obj.values(delta)

    def phi(self, delta: np.ndarray) -> np.ndarray:
        delta = np.asarray(delta, dtype=np.float64).reshape(-1, 6)
        G = perturbation_matrices(delta)
        out = np.full(len(delta), -np.inf)
        n = len(G)
        # one rotation log for the bound (against the start) and the prior: each costs ~0.4 ms
        # of torch dispatch for a dozen matrices, a sizeable part of a polish
        rt = _rt_of(np.concatenate([G @ self.B_start, G @ self.B_prior]))
        to_start, to_prior = rt[:n], rt[n:]
        ok = (np.linalg.norm(to_start[:, :3], axis=1) <= self.max_rot + 1e-12) & \
             (np.linalg.norm(to_start[:, 3:], axis=1) <= self.max_trans + 1e-12)
        if ok.any():
            v = self.obj.values_of(G[ok])
            if self.w > 0:
                xi = to_prior[ok] / self.sigma
                v = v - 0.5 * self.w * np.einsum("bi,bi->b", xi, xi)
            out[ok] = v
        return out


def _rt_of(D: np.ndarray) -> np.ndarray:
    """``[rotation vector, translation]`` (B, 6) of transforms D (B, 4, 4)."""
    return np.concatenate([so3_log_np(D[:, :3, :3]).reshape(-1, 3), D[:, :3, 3]], axis=1)


def _pattern_search(prob: _Problem, x: np.ndarray, f: float, step: np.ndarray,
                    end: np.ndarray) -> tuple[np.ndarray, float]:
    x = np.array(x, dtype=np.float64)
    step = np.array(step, dtype=np.float64)
    axes = np.flatnonzero(step > 0)            # the others are held
    eye = np.eye(6)[axes]
    n = len(axes)
    for _ in range(200):                       # a bound; convergence takes far fewer rounds
        if n == 0 or np.any(step[axes] < end[axes] * (1 - 1e-9)):
            break
        C = np.concatenate([x + eye * step, x - eye * step])   # (2n, 6): +axis k, then −axis k
        v = prob.phi(C)
        best = int(np.argmax(v))
        if not v[best] > f:
            step = step * 0.5
            continue
        plus, minus = v[:n], v[n:]
        move = np.zeros(6)
        move[axes] = np.where((plus > f) & (plus >= minus), step[axes],
                              np.where(minus > f, -step[axes], 0.0))
        cand, cval = C[best], v[best]
        if np.count_nonzero(move) > 1:
            vc = prob.phi(x + move)[0]
            if vc > cval:
                cand, cval = x + move, vc
        x, f = cand, float(cval)
    return x, f


def _start_offsets(settings: SearchSettings) -> np.ndarray:
    """Return ``starts`` perturbations (n, 6) of fixed magnitude in seeded directions."""
    n = settings.starts
    if n == 0:
        return np.zeros((0, 6))
    rng = np.random.default_rng([settings.seed, 0x57A7])
    a = rng.normal(size=(n, 3))
    b = rng.normal(size=(n, 3))
    a *= math.radians(settings.start_rot_deg) / np.linalg.norm(a, axis=1, keepdims=True)
    b *= (0.0 if settings.hold_translation else settings.start_trans_m) / np.linalg.norm(
        b, axis=1, keepdims=True)
    return np.concatenate([a, b], axis=1)


def _fine_starts(T_start: np.ndarray, settings: SearchSettings) -> list[np.ndarray]:
    """Return ``T_start`` moved ± the fine-start step along each searched axis (4×4 each)."""
    steps = [math.radians(settings.fine_start_rot_deg)] * 3
    if not settings.hold_translation:
        steps += [settings.fine_start_trans_m] * 3
    offsets = [sign * step * np.eye(6)[k] for k, step in enumerate(steps) if step > 0
               for sign in (1.0, -1.0)]
    if not offsets:
        return []
    return list(perturbation_matrices(np.array(offsets)) @ T_start)


def refine_extrinsic(frames: Sequence[FrameEvidence], T_start: np.ndarray,
                     T_prior: np.ndarray | None = None,
                     settings: SearchSettings | None = None,
                     extra_starts: Sequence[np.ndarray] = (),
                     views: float | None = None) -> RefinementResult:
    """Maximise the windowed objective from ``T_start`` (see the module docstring).

    ``T_prior`` (default ``T_start``): the centre of the prior, and the value kept along the
    directions the window does not constrain. ``extra_starts``: further 4×4 hypotheses (e.g.
    the extrinsic the window started from) searched like the global stage's best ones; the
    bounds stay relative to ``T_start``. ``views``: the ``n`` of the views' bias
    ``view_std / √n`` (the window's effective views,
    :meth:`~projfusion_core.refine.window.EvidenceWindow.effective_views`); None: the frames.
    """
    st = settings or SearchSettings()
    frames = list(frames)
    if not frames:
        raise ValueError("refine_extrinsic: no frames")
    T_start = np.asarray(T_start, dtype=np.float64)
    T_prior = T_start if T_prior is None else np.asarray(T_prior, dtype=np.float64)
    first = st.first_level
    n_levels = min(len(st.level_steps), len(frames[0].levels) - first)
    if n_levels < 1:
        raise ValueError(f"refine_extrinsic: first_level {first} beyond the frames' "
                         f"{len(frames[0].levels)} pyramid levels")
    evaluations = 0

    # 1. global stage at the coarsest level, around T_start
    prob = _Problem(frames, first, T_start, T_start, T_prior, st)
    starts = np.concatenate([np.zeros((1, 6)), _start_offsets(st)])
    v0 = prob.phi(starts)
    order = list(np.argsort(-v0, kind="stable")[:st.keep])
    if len(extra_starts):
        extra = relative_error(np.stack([np.asarray(T, dtype=np.float64) for T in extra_starts]),
                               T_start)
        starts = np.concatenate([starts, extra])
        v0 = np.concatenate([v0, prob.phi(extra)])
        order += list(range(len(starts) - len(extra), len(starts)))
    step0, end0 = st.steps(0)
    # the start itself goes on to the finer levels as it is too: the coarse level's optimum
    # may lie in another basin than the finer levels' (the finest Φ decides between them)
    # candidates: (T, whether a fine start: those are not runner-ups)
    candidates = [(T_start, False)] if n_levels > 1 else []
    found = []
    for k in order:
        if not np.isfinite(v0[k]):
            continue
        x, f = _pattern_search(prob, starts[k], float(v0[k]), step0, end0)
        found.append((f, perturbation_matrices(x)[0] @ T_start))
    found.sort(key=lambda t: -t[0])        # with one level, the best of the searches wins
    candidates += [(T, False) for _, T in found]
    evaluations += prob.obj.evaluations
    if n_levels > 1:                       # the fine starts skip the coarsest level
        candidates += [(T, True) for T in _fine_starts(T_start, st)]

    # 2. coarse to fine
    for level in range(1, n_levels):
        step, end = st.steps(level)
        refined = []
        for T, is_fine in candidates:
            prob = _Problem(frames, first + level, T, T_start, T_prior, st)
            f = float(prob.phi(np.zeros(6))[0])
            x, f = _pattern_search(prob, np.zeros(6), f, step, end)
            refined.append((f, perturbation_matrices(x)[0] @ T, is_fine))
            evaluations += prob.obj.evaluations
        refined.sort(key=lambda t: -t[0])
        candidates = [(T, is_fine) for _, T, is_fine in refined]
    T_best = candidates[0][0]
    fine = first + n_levels - 1
    # the best candidate of another basin: how much worse it is, per frame (an ambiguous window
    # has two optima of nearly the same value)
    runner_up = None
    if n_levels > 1:
        for f, T, is_fine in refined[1:]:
            if is_fine:
                continue
            d = relative_error(T, T_best)[0]
            if np.linalg.norm(d[:3]) > math.radians(0.1) or np.linalg.norm(d[3:]) > 0.01:
                runner_up = {"gap": (refined[0][0] - f) / len(frames),
                             "rot_deg": math.degrees(float(np.linalg.norm(d[:3]))),
                             "trans_m": float(np.linalg.norm(d[3:]))}
                break

    # 3. curvature of the data term at the result (finest level)
    h = np.array([math.radians(st.curvature_rot_deg)] * 3 + [st.curvature_trans_m] * 3)
    obj = WindowObjective(frames, fine, T_best, st.cross_ring)
    vals = obj.values(hessian_stencil(h))
    H = _hessian_from(vals, h)
    evaluations += obj.evaluations

    # 4. constrained directions (prior-whitened), covariance
    sigma = st.prior_sigma
    S = np.diag(sigma)
    A = -S @ H @ S                                  # data information, whitened
    A = 0.5 * (A + A.T)
    if st.hold_translation:                         # no information on the held axes
        A[3:, :] = 0.0
        A[:, 3:] = 0.0
    lam, V = np.linalg.eigh(A)
    lam = np.clip(lam, 0.0, None)
    w_prior = st.prior_weight
    keep_dir = lam >= st.min_information * w_prior
    # the result: data along constrained directions, the prior's value along the others
    z = relative_error(T_best, T_prior)[0] / sigma            # whitened offset from the prior
    z_c = V[:, keep_dir] @ (V[:, keep_dir].T @ z)
    T_final = perturbation_matrices(z_c * sigma)[0] @ T_prior
    info_w = V @ np.diag(lam + w_prior) @ V.T                  # posterior precision, whitened
    cov_w = np.linalg.inv(info_w) / st.information_scale
    cov_rt = S @ cov_w @ S                                     # [ω, δt] order
    perm = [3, 4, 5, 0, 1, 2]                                   # → x y z rot_x rot_y rot_z
    std_curvature = np.sqrt(np.diag(cov_rt))[perm]
    floor = st.systematic_std(len(frames) if views is None else views)
    cov_rt = cov_rt + np.diag(np.array([math.radians(floor[1])] * 3 + [floor[0]] * 3) ** 2)
    cov = cov_rt[np.ix_(perm, perm)]
    std = np.sqrt(np.diag(cov))
    prior_std = np.sqrt(np.diag(S @ S / (w_prior * st.information_scale)))[perm]
    # what the window's data pins down: the curvature and the constant systematic term (the views'
    # bias widens the covariance, it does not make a direction less constrained)
    pinned = np.hypot(std_curvature,
                      [st.min_std_trans_m] * 3 + [math.radians(st.min_std_rot_deg)] * 3)
    constrained = pinned < 0.5 * prior_std

    obj_final = WindowObjective(frames, fine, T_final, st.cross_ring)
    start_prior = relative_error(np.stack([T_start, T_prior]), T_final)
    f_final, f_start, f_prior = obj_final.values(np.concatenate([np.zeros((1, 6)), start_prior]))
    evaluations += obj_final.evaluations
    return RefinementResult(
        T_cl=T_final, covariance=0.5 * (cov + cov.T), std=std, constrained=constrained,
        information=lam[::-1] / w_prior, constrained_directions=int(keep_dir.sum()),
        objective={"start": float(f_start), "final": float(f_final), "prior": float(f_prior),
                   "candidates": len(candidates), "runner_up": runner_up},
        frames=len(frames), evaluations=int(evaluations), hessian=H,
        std_curvature=std_curvature)
