"""Motion compensation of a sweeping LiDAR: per-point times, de-skewing, ego-motion.

A spinning LiDAR measures its points over a sweep (~100 ms) while the camera exposes at one
instant; on a moving vehicle each point must be moved to where the LiDAR was at the image's
stamp before the two are compared.

Frames and conventions (``projfusion_core.geometry``: twists are ``[ω (rad), v (m)]``, rotation
first; transforms are named ``T_<to><from>``):

* ``L(t)`` is the LiDAR frame at time ``t`` (seconds on any one clock; the functions here only
  use differences of times).
* The ego-motion is a constant **body-frame** twist ``xi = [ω (rad/s), v (m/s)]`` expressed in
  the LiDAR frame: the LiDAR's pose in a fixed (odometry) frame ``W`` evolves as
  ``T_WL(t) = T_WL(t0) · exp((t − t0)·xi^)``. So ``v`` is the LiDAR's velocity in its own axes
  (a car driving forward along the LiDAR's +x has ``v = [s, 0, 0]``) and ``ω`` its angular rate
  (a left turn about +z up has ``ω_z > 0``).
* Then ``T_{L(a) L(b)} = T_WL(a)⁻¹ · T_WL(b) = exp((b − a)·xi^)`` exactly, for any ``a``, ``b``.
  :func:`deskew` applies ``T_{L(target) L(t_i)} = exp((t_i − target)·xi^)`` to point ``i``.
* :func:`register_scans` returns ``T_prev_curr`` (``p_prev = T_prev_curr · p_curr``): the pose
  of the current scan's LiDAR frame in the previous one, i.e. ``T_WL(t_prev)⁻¹ · T_WL(t_curr)``,
  so :func:`twist_from_poses` ``(I, T_prev_curr, dt)`` is the twist between the scans.

:class:`PoseEgoMotion` takes the ego-motion from poses instead (the ROS shell's TF
``odom_frame ← LiDAR``): the twist between the LiDAR's poses at the first and last point times.

No ROS import; numpy only, plus ``small_gicp`` (MIT, imported when a registration runs) for
scan-to-scan registration.
"""
from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Callable

import numpy as np

from projfusion_core.rotations import se3_exp_np, se3_inverse_np, se3_log_np

__all__ = ["azimuth_times", "deskew", "twist_from_poses", "register_scans", "EgoMotion",
           "EgoMotionEstimator", "PoseEgoMotion", "PoseLookupError", "RegistrationError",
           "DIRECTIONS", "translation_conditioning", "MIN_TRANSLATION_CONDITIONING"]

#: Sweep directions of :func:`azimuth_times`: ``"ccw"`` (azimuth ``atan2(y, x)`` grows with
#: time, counter-clockwise seen from +z, e.g. Ouster, Hesai) and ``"cw"`` (azimuth falls with
#: time, clockwise seen from above, e.g. Velodyne).
DIRECTIONS = {"ccw": 1.0, "cw": -1.0}

# below this |θ| (rad) the closed forms of (1 − cos θ)/θ and (θ − sin θ)/θ are Taylor series
_SERIES_THETA = 1e-3


def azimuth_times(points: np.ndarray, sweep_period_s: float, direction: str = "cw",
                  start_azimuth: float = math.pi) -> np.ndarray:
    """Return each point's time (N,) float64 s after the sweep start, from its azimuth.

    For a cloud without a per-point time field: the beam is taken to turn uniformly once per
    ``sweep_period_s`` seconds, passing ``start_azimuth`` (radians, ``atan2(y, x)`` in the
    LiDAR frame) at time 0, in ``direction`` (:data:`DIRECTIONS`). Times lie in
    ``[0, sweep_period_s)``; a point at the start azimuth is at 0. The caller relates time 0 to
    the cloud's stamp (drivers differ: sweep start, end or the trigger direction).

    Args:
        points: (N, ≥2) points, metres, LiDAR frame (columns x, y used).
        sweep_period_s: one revolution, seconds (0.1 at 10 Hz); > 0.
        direction: ``"cw"`` or ``"ccw"``.
        start_azimuth: azimuth of the sweep start, radians.
    """
    if not (np.isfinite(sweep_period_s) and sweep_period_s > 0):
        raise ValueError(f"sweep_period_s is {sweep_period_s}; expected a finite period > 0 s")
    if direction not in DIRECTIONS:
        raise ValueError(f"direction is {direction!r}; expected one of {sorted(DIRECTIONS)}")
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(f"points has shape {pts.shape}; expected (N, >=2)")
    az = np.arctan2(pts[:, 1].astype(np.float64), pts[:, 0].astype(np.float64))
    frac = np.mod(DIRECTIONS[direction] * (az - float(start_azimuth)), 2.0 * math.pi)
    frac /= 2.0 * math.pi
    frac[frac >= 1.0] = 0.0      # mod of a tiny negative number rounds up to 2π
    return frac * float(sweep_period_s)


def _twist(twist) -> np.ndarray:
    xi = np.asarray(twist, dtype=np.float64).reshape(-1)
    if xi.shape != (6,) or not np.isfinite(xi).all():
        raise ValueError(f"twist is {np.asarray(twist).tolist()}; expected 6 finite numbers "
                         "[wx, wy, wz (rad/s), vx, vy, vz (m/s)] in the LiDAR frame")
    return xi


def deskew(points_xyz: np.ndarray, times_s: np.ndarray, target_time_s: float,
           twist) -> np.ndarray:
    """Move each point from ``L(t_i)`` into ``L(target_time_s)`` under a constant twist.

    ``p_i' = T_{L(target) L(t_i)} · p_i = exp((t_i − target)·xi^) · p_i`` (see the module's
    conventions), in closed form per point — exact for a constant twist, whatever its size.
    Since every point's rotation is about the same axis ``ω/|ω|``, the SE(3) exponential is
    evaluated with Rodrigues' formula on signed angles ``θ_i = (t_i − target)·|ω|`` (series for
    ``|θ_i| < 1e-3``), O(N) without N 4×4 matrices; ``test_motion`` holds it to
    ``geometry.se3_exp_np``.

    Args:
        points_xyz: (N, 3) (or (N, ≥3): columns beyond z are returned as they are) metres,
            each point in the LiDAR frame at its own time.
        times_s: (N,) each point's time, seconds (same clock as ``target_time_s``).
        target_time_s: the time to move the points to (the image's stamp), seconds.
        twist: ``[ω (rad/s), v (m/s)]`` (6,), LiDAR frame, body twist.

    Returns:
        (N, same columns) float64 points in ``L(target_time_s)``.
    """
    pts = np.asarray(points_xyz)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points_xyz has shape {pts.shape}; expected (N, >=3)")
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    if t.shape[0] != pts.shape[0]:
        raise ValueError(f"times_s has {t.shape[0]} values for {pts.shape[0]} points")
    if not np.isfinite(t).all() or not np.isfinite(target_time_s):
        raise ValueError("times_s and target_time_s must be finite seconds")
    xi = _twist(twist)
    out = np.array(pts, dtype=np.float64)
    p = out[:, :3]
    s = t - float(target_time_s)                     # (N,) seconds from the target
    w, v = xi[:3], xi[3:]
    rate = float(np.linalg.norm(w))
    if rate == 0.0:
        p += s[:, None] * v
        return out
    k = w / rate
    th = s * rate                                    # signed angle of each point's rotation
    small = np.abs(th) < _SERIES_THETA
    ths = np.where(small, 1.0, th)
    sin, cos = np.sin(th), np.cos(th)
    th2 = th * th
    # R p = p + sin θ (k × p) + (1 − cos θ) k × (k × p)
    kp = _cross(k, p)
    kkp = _cross(k, kp)
    one_m_cos = np.where(small, th2 / 2.0 - th2 * th2 / 24.0, 1.0 - cos)
    # V(θ k)·(s v) with V = I + ((1 − cos θ)/θ) K + ((θ − sin θ)/θ) K²
    a = np.where(small, th / 2.0 - th * th2 / 24.0 + th * th2 * th2 / 720.0, (1.0 - cos) / ths)
    b = np.where(small, th2 / 6.0 - th2 * th2 / 120.0 + th2 ** 3 / 5040.0, (th - sin) / ths)
    kv = np.cross(k, v)
    kkv = np.cross(k, kv)
    trans = s[:, None] * (v + a[:, None] * kv + b[:, None] * kkv)
    p += sin[:, None] * kp + one_m_cos[:, None] * kkp + trans
    return out


def _cross(k: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Return ``k × p_i`` for a vector ``k`` (3,) and points ``p`` (N, 3)."""
    out = np.empty_like(p)
    out[:, 0] = k[1] * p[:, 2] - k[2] * p[:, 1]
    out[:, 1] = k[2] * p[:, 0] - k[0] * p[:, 2]
    out[:, 2] = k[0] * p[:, 1] - k[1] * p[:, 0]
    return out


def twist_from_poses(T_prev: np.ndarray, T_curr: np.ndarray, dt: float) -> np.ndarray:
    """Return the constant body twist ``[ω (rad/s), v (m/s)]`` (6,) from ``T_prev`` to ``T_curr``.

    ``T_prev``, ``T_curr`` are the LiDAR's poses ``T_WL`` (4×4, LiDAR → a fixed frame) at two
    times ``dt`` seconds apart; the twist is ``se3_log(T_prev⁻¹ · T_curr) / dt`` in the LiDAR
    frame, so ``T_curr = T_prev · exp(dt·xi^)`` (rotations up to π over ``dt``).
    """
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt is {dt}; expected a finite time step > 0 s")
    A, B = np.asarray(T_prev, np.float64), np.asarray(T_curr, np.float64)
    if A.shape != (4, 4) or B.shape != (4, 4):
        raise ValueError(f"T_prev, T_curr have shapes {A.shape}, {B.shape}; expected 4x4")
    rel = se3_inverse_np(A) @ B
    return se3_log_np(rel) / float(dt)


#: Least :func:`translation_conditioning` of a registration that is used. Measured: the shared
#: KITTI drive's scan pairs give 0.05–0.10 (all points or beyond 15 m), a synthetic plane 0.001,
#: a synthetic corridor (ground and two walls) 0.002 — whose translation along it came out
#: 1 cm for a true 30 cm.
MIN_TRANSLATION_CONDITIONING = 0.01


def translation_conditioning(H: np.ndarray) -> float:
    """Return the smallest / largest eigenvalue of the translation information of a 6×6 ``H``.

    ``H`` is the Gauss-Newton information of a registration in ``[ω, v]`` order; the
    translation block is its Schur complement ``H_vv − H_vω H_ωω⁻¹ H_ωv`` (the rotation left
    free). 1 when every direction is constrained alike, → 0 along a direction the scene does
    not constrain.
    """
    Hrr, Hrt, Htt = H[:3, :3], H[:3, 3:], H[3:, 3:]
    try:
        S = Htt - Hrt.T @ np.linalg.solve(Hrr, Hrt)
    except np.linalg.LinAlgError:
        return 0.0
    ev = np.linalg.eigvalsh(0.5 * (S + S.T))
    return float(ev[0] / ev[-1]) if ev[-1] > 0 else 0.0


#: forward speeds (m/s, along the LiDAR's x) a registration without a previous twist starts
#: from when the one from rest fails: GICP from rest can stall short of the motion in a street
#: of parallel façades (synthetic streets at 15 m/s: 2 of 6 scan pairs, both registered from
#: 15 m/s); a vehicle moves along its x
START_SPEEDS_MPS = (10.0, 20.0, 30.0)


class RegistrationError(RuntimeError):
    """Scan-to-scan registration failed (too few points, no convergence, library missing)."""


def register_scans(prev_xyz: np.ndarray, curr_xyz: np.ndarray, initial_twist=None,
                   dt: float = 0.1, *, voxel_m: float = 0.5, max_corr_m: float = 1.0,
                   min_range_m: float = 15.0, threads: int = 2,
                   min_points: int = 200, times=None,
                   deskew_twist=None) -> tuple[np.ndarray, float]:
    """Register the current scan onto the previous one: ``(T_prev_curr, fitness)``.

    GICP of ``small_gicp`` (both scans voxel-downsampled at ``voxel_m``, correspondences up to
    ``max_corr_m`` metres), on the points beyond ``min_range_m`` (horizontal range) when both
    scans keep ``min_points`` there and they constrain the motion, else on all: near objects
    that move with the vehicle (traffic beside and ahead) pull a scan-to-scan registration
    towards standing still — on the shared KITTI drive all points gave 4.7 m of travel over 38
    intervals, beyond 15 m 6.7 m, which kiss-icp's scan-to-map odometry (6.75 m) confirms.
    ``T_prev_curr`` (4×4) maps current-scan points into the previous scan's frame
    (``p_prev = T·p_curr``; see the module's conventions). ``fitness`` is the fraction of the
    current scan's downsampled points with a correspondence (0..1).

    Args:
        prev_xyz, curr_xyz: (N, ≥3) metres, each in its LiDAR frame (columns x, y, z used).
        initial_twist: the twist expected between the scans (6,), e.g. the last estimate: the
            start is ``exp(dt·initial_twist)``; None starts at the identity.
        dt: seconds between the scans (only used with ``initial_twist``).
        times, deskew_twist: ``(prev_times, curr_times)`` (s relative to each scan's stamp)
            and a twist: each scan is first de-skewed to its stamp under that twist — only the
            points the registration uses (the far ones are a sixth of a street scan).

    Raises:
        RegistrationError: too few finite points, the optimiser did not converge, the scene
            leaves a translation direction unconstrained (:data:`MIN_TRANSLATION_CONDITIONING`),
            or ``small_gicp`` is not installed.
    """
    try:
        import small_gicp
    except ImportError as e:                       # a clear reason instead of a traceback
        raise RegistrationError(f"scan registration needs the small_gicp package ({e})") from e
    clouds, clocks = [], []
    for k, (name, xyz) in enumerate((("prev_xyz", prev_xyz), ("curr_xyz", curr_xyz))):
        a = np.asarray(xyz)
        if a.ndim != 2 or a.shape[1] < 3:
            raise ValueError(f"{name} has shape {a.shape}; expected (N, >=3)")
        a = np.asarray(a[:, :3], dtype=np.float64)
        ok = np.isfinite(a).all(axis=1)
        a = a[ok]
        if len(a) < min_points:
            raise RegistrationError(f"{name} has {len(a)} finite points; registration needs "
                                    f"at least {min_points}")
        clouds.append(np.ascontiguousarray(a))
        if deskew_twist is not None and times is not None:
            clocks.append(np.asarray(times[k], dtype=np.float64).reshape(-1)[ok])

    def straight(sel):            # the chosen points, de-skewed to their stamps when asked
        if not clocks:
            return [clouds[k][sel[k]] for k in (0, 1)]
        return [np.ascontiguousarray(deskew(clouds[k][sel[k]], clocks[k][sel[k]], 0.0,
                                            deskew_twist)) for k in (0, 1)]

    init = np.eye(4) if initial_twist is None else se3_exp_np(float(dt) * _twist(initial_twist))
    if min_range_m > 0:
        far = [np.hypot(a[:, 0], a[:, 1]) > min_range_m for a in clouds]
        if min(int(m.sum()) for m in far) >= min_points:
            try:
                return _gicp(straight(far), init, voxel_m, max_corr_m, threads, min_points,
                             small_gicp)
            except RegistrationError:
                # the far points alone leave the motion open (a street of parallel façades:
                # what constrains it along the street is near, poles and parked cars): all
                pass
    every = [slice(None), slice(None)]
    return _gicp(straight(every), init, voxel_m, max_corr_m, threads, min_points, small_gicp)


def _gicp(clouds: list, init: np.ndarray, voxel_m: float, max_corr_m: float, threads: int,
          min_points: int, small_gicp) -> tuple[np.ndarray, float]:
    """GICP of ``clouds[1]`` onto ``clouds[0]`` from ``init``: ``(T, fitness)`` (see above)."""
    target, target_tree = small_gicp.preprocess_points(clouds[0], downsampling_resolution=voxel_m,
                                                       num_threads=threads)
    source, _ = small_gicp.preprocess_points(clouds[1], downsampling_resolution=voxel_m,
                                             num_threads=threads)
    if target.size() < min_points or source.size() < min_points:
        raise RegistrationError(f"after {voxel_m} m voxels the scans keep {target.size()} and "
                                f"{source.size()} points; registration needs {min_points}")
    result = small_gicp.align(target, source, target_tree, init_T_target_source=init,
                              registration_type="GICP", max_correspondence_distance=max_corr_m,
                              num_threads=threads, max_iterations=30)
    T = np.array(result.T_target_source, dtype=np.float64)
    if not result.converged or not np.isfinite(T).all():
        raise RegistrationError(f"registration did not converge in {result.iterations} "
                                "iterations")
    cond = translation_conditioning(np.asarray(result.H, dtype=np.float64))
    if cond < MIN_TRANSLATION_CONDITIONING:
        raise RegistrationError(f"the scans constrain translation in one direction "
                                f"{1.0 / max(cond, 1e-12):.0f}x less than in another "
                                "(a featureless scene: a plane, a corridor); the motion along "
                                "it is unknown")
    fitness = float(result.num_inliers) / float(source.size())
    return T, fitness


@dataclass(frozen=True)
class EgoMotion:
    """The LiDAR's motion over one scan interval, as a constant body twist.

    Attributes:
        twist: ``[ω (rad/s), v (m/s)]`` (6,), LiDAR frame (see the module's conventions).
        dt: seconds between the two scans it was estimated from.
        fitness: registration inlier fraction (0..1); 1.0 for a twist from TF poses.
        source: ``"registration"`` or ``"tf"``.
    """

    twist: np.ndarray
    dt: float
    fitness: float = 1.0
    source: str = "registration"

    @property
    def speed(self) -> float:
        """Return the LiDAR's speed ``|v|``, m/s."""
        return float(np.linalg.norm(self.twist[3:]))

    @property
    def angular_rate(self) -> float:
        """Return the LiDAR's angular rate ``|ω|``, rad/s."""
        return float(np.linalg.norm(self.twist[:3]))


class EgoMotionEstimator:
    """Ego-motion from consecutive scans by scan-to-scan registration (:func:`register_scans`).

    ``update(xyz, stamp_s, times_s)`` registers each scan onto the one before (from the last
    twist; without one from rest, and where that fails from :data:`START_SPEEDS_MPS` forward)
    and returns the twist between them (None for the first scan, a gap longer than
    ``max_gap_s``, a time step ≤ 0, or a failed / poor registration: ``last_problem`` then
    says why). The last good twist
    starts the next registration. With per-point ``times_s`` (seconds relative to
    ``stamp_s``) both scans are first de-skewed to their stamps with the last twist — the same
    twist for both: de-skewing them with different twists makes the estimate oscillate (on
    the shared KITTI drive, ±1 m/s about its 2 m/s).
    """

    def __init__(self, max_gap_s: float = 0.5, min_fitness: float = 0.3,
                 max_speed_mps: float = 70.0, **register_kw) -> None:
        self.max_gap_s = float(max_gap_s)
        self.min_fitness = float(min_fitness)
        self.max_speed_mps = float(max_speed_mps)
        self.register_kw = register_kw
        self._prev: np.ndarray | None = None
        self._prev_times: np.ndarray | None = None
        self._prev_stamp: float | None = None
        self.last: EgoMotion | None = None
        self.last_problem = ""

    def reset(self) -> None:
        """Forget the previous scan and the last twist."""
        self._prev, self._prev_times, self._prev_stamp = None, None, None
        self.last, self.last_problem = None, ""

    def update(self, xyz: np.ndarray, stamp_s: float,
               times_s: np.ndarray | None = None) -> EgoMotion | None:
        """Register ``xyz`` (N, ≥3, metres, LiDAR frame) stamped ``stamp_s`` onto the last scan."""
        pts = np.asarray(np.asarray(xyz)[:, :3], dtype=np.float64)
        times = None if times_s is None else np.asarray(times_s, dtype=np.float64)
        prev, prev_times, prev_stamp = self._prev, self._prev_times, self._prev_stamp
        self._prev, self._prev_times, self._prev_stamp = pts, times, float(stamp_s)
        self.last_problem = ""
        if prev is None:
            return None
        straighten = {}
        if self.last is not None and times is not None and prev_times is not None:
            # (register_scans de-skews only the points it uses)
            straighten = {"times": (prev_times, times), "deskew_twist": self.last.twist}
        dt = float(stamp_s) - prev_stamp
        if not (0.0 < dt <= self.max_gap_s):
            self.last_problem = (f"scan interval {dt:.3f} s is outside (0, {self.max_gap_s}] s; "
                                 "ego-motion restarts")
            self.last = None
            return None
        # without a previous twist: from rest, and if that fails from a few forward speeds
        # (the one of best fitness)
        guesses = ([self.last.twist] if self.last is not None
                   else [None] + [np.array([0.0, 0.0, 0.0, v, 0.0, 0.0]) for v in START_SPEEDS_MPS])
        found, failure = None, None
        for guess in guesses:
            try:
                T, fitness = register_scans(prev, pts, guess, dt, **straighten,
                                            **self.register_kw)
            except RegistrationError as e:
                failure = failure or e
                continue
            if found is None or fitness > found[1]:
                found = (T, fitness)
            if guess is None:
                break
        if found is None:
            self.last_problem = f"registration failed: {failure}"
            self.last = None
            return None
        T, fitness = found
        twist = twist_from_poses(np.eye(4), T, dt)
        if not straighten and times is not None and prev_times is not None:
            # registered without a twist to de-skew the scans with: once more, both scans
            # de-skewed by the twist just found (at 15 m/s, 0.2 rad/s the first pass is 0.2-0.7 %
            # off in speed, the second within 0.3 %)
            try:
                T2, fit2 = register_scans(prev, pts, twist, dt, times=(prev_times, times),
                                          deskew_twist=twist, **self.register_kw)
                T, fitness = T2, fit2
                twist = twist_from_poses(np.eye(4), T, dt)
            except RegistrationError:
                pass                        # the first pass stands
        motion = EgoMotion(twist, dt, fitness, "registration")
        if fitness < self.min_fitness:
            self.last_problem = (f"registration fitness {fitness:.2f} is below "
                                 f"{self.min_fitness}")
            self.last = None
            return None
        if motion.speed > self.max_speed_mps:
            self.last_problem = (f"registration gives {motion.speed:.1f} m/s, above "
                                 f"{self.max_speed_mps} m/s")
            self.last = None
            return None
        self.last = motion
        return motion


class PoseLookupError(LookupError):
    """A pose source has no pose of the LiDAR at a time (no data yet, beyond it, no such frame)."""


#: least time span (s) between the two poses of :class:`PoseEgoMotion` (shorter spans, e.g. a
#: cloud whose points share one time, use ``span_s`` before the last point instead)
MIN_POSE_SPAN_S = 1e-3


class PoseEgoMotion:
    """Ego-motion from a pose source: the LiDAR's poses in a fixed frame at two times.

    ``pose_at(t_s)`` returns ``T_WL`` (4×4, LiDAR → the fixed frame, e.g. TF's ``odom``) at
    ``t_s`` seconds (the clock of the stamps), or raises :class:`PoseLookupError`. ``update``
    has :class:`EgoMotionEstimator`'s interface: the twist is
    :func:`twist_from_poses` between the poses at the scan's first and last point time
    (``stamp_s + min/max(times_s)``; without times, or all at one instant, the ``span_s``
    seconds up to the last one), so it is the motion over the very sweep it de-skews. Returns
    None, with ``last_problem`` saying why, when a pose is missing or the speed is above
    ``max_speed_mps``.
    """

    def __init__(self, pose_at: Callable[[float], np.ndarray], span_s: float = 0.1,
                 max_speed_mps: float = 70.0) -> None:
        if not (math.isfinite(span_s) and span_s > 0):
            raise ValueError(f"span_s is {span_s}; expected a time span > 0 s")
        self.pose_at = pose_at
        self.span_s = float(span_s)
        self.max_speed_mps = float(max_speed_mps)
        self.last: EgoMotion | None = None
        self.last_problem = ""

    def reset(self) -> None:
        """Forget the last twist (poses are looked up afresh each time)."""
        self.last, self.last_problem = None, ""

    def update(self, xyz: np.ndarray, stamp_s: float,
               times_s: np.ndarray | None = None) -> EgoMotion | None:
        """Return the twist over the sweep of a scan stamped ``stamp_s`` (``xyz`` is not used)."""
        self.last_problem = ""
        t = None if times_s is None else np.asarray(times_s, dtype=np.float64).reshape(-1)
        t = None if t is None else t[np.isfinite(t)]
        if t is not None and t.size and float(t.max() - t.min()) >= MIN_POSE_SPAN_S:
            t_lo, t_hi = float(stamp_s) + float(t.min()), float(stamp_s) + float(t.max())
        else:
            t_hi = float(stamp_s) + (float(t.max()) if t is not None and t.size else 0.0)
            t_lo = t_hi - self.span_s
        try:
            T_lo, T_hi = self.pose_at(t_lo), self.pose_at(t_hi)
        except PoseLookupError as exc:
            self.last_problem = f"pose lookup failed: {exc}"
            self.last = None
            return None
        motion = EgoMotion(twist_from_poses(T_lo, T_hi, t_hi - t_lo), t_hi - t_lo, 1.0, "tf")
        if not np.all(np.isfinite(motion.twist)) or motion.speed > self.max_speed_mps:
            self.last_problem = (f"the poses give {motion.speed:.1f} m/s, above "
                                 f"{self.max_speed_mps} m/s")
            self.last = None
            return None
        self.last = motion
        return motion
