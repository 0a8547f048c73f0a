"""The timing of a sweeping LiDAR on a moving vehicle: per-point times and the poses they imply.

A spinning LiDAR measures its columns one after the other over ``lidar_sweep_period_s`` (0.1 s,
10 Hz) while the vehicle moves; a real one without motion compensation delivers every point in
the LiDAR frame *at the time it was measured*. The synthetic world models that:

* **Times** are seconds from the sweep start, the cloud's stamp (as the Velodyne driver stamps
  its clouds and fills its ``time`` field). Every beam of a column shares the column's time.
* **Spin**: ``"cw"`` (default) turns clockwise seen from above, as Velodyne and most spinning
  LiDARs do: the azimuth (counter-clockwise from x forward, LiDAR frame) *decreases* with time;
  ``"ccw"`` the other way.
* **Trigger**: the camera is triggered when the sweep passes ``trigger_azimuth`` (default: the
  camera's optical axis seen in the LiDAR frame, from the scene's ``T_cl``), at mid-sweep: the
  sweep starts and ends opposite it (as KITTI's scans, cut behind the car), so the trigger time
  is ``period / 2`` and the times of a sweep span [0, period).
* **Image instant**: the camera exposes ``time_offset`` seconds after the trigger (positive:
  the camera fires after the LiDAR faced the trigger azimuth), ``image_time = period / 2 +
  time_offset`` from the sweep start, and the image is stamped with that instant.
* **Motion**: a constant twist of the LiDAR frame over the sweep, ``speed`` m/s along its x
  (the vehicle's forward axis) and ``yaw_rate`` rad/s about its z (counter-clockwise seen from
  above is positive). The scene's ``T_world_lidar`` is the LiDAR pose at the image instant (so
  the image is the same at any speed); the pose at time t is ``T_world_lidar @
  planar_motion(speed, yaw_rate, t - image_time)``.

Non-spinning kinds (rosette, raster) are snapshots taken at the trigger instant: every point has
time ``period / 2``, measured from the pose at that time (no distortion within the scan; only a
``time_offset`` separates their pose from the camera's).

:func:`lidar_pose_at` gives a frame's LiDAR pose at any time from its metadata (what a test or
a motion compensation needs to undo the sweep).
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
import math

import numpy as np

__all__ = ["add_motion_arguments", "DrivePose", "street_poses",
           "SPINS", "MOTION_META_KEYS", "trigger_azimuth", "column_times", "planar_motion",
           "lidar_pose_at", "motion_meta"]

SPINS = ("cw", "ccw")

#: The frame ``meta`` keys of the sweep's timing and motion (kept by the evaluation's frames).
MOTION_META_KEYS = ("point_time_s", "image_time_s", "sweep_period_s", "ego_twist",
                    "lidar_spin", "trigger_azimuth_rad", "T_world_lidar")


def trigger_azimuth(T_cl: np.ndarray) -> float:
    """Return the azimuth (rad, LiDAR frame, CCW from x) of the camera's optical axis.

    ``T_cl`` (4×4) maps LiDAR to camera optical coordinates; the optical axis (camera z) in the
    LiDAR frame is the third row of its rotation.
    """
    z = np.asarray(T_cl, np.float64)[2, :3]
    return float(math.atan2(z[1], z[0]))


def column_times(azimuth_rad: np.ndarray, period_s: float, spin: str,
                 trigger_az_rad: float) -> np.ndarray:
    """Return the time (s from the sweep start, in [0, period)) at which each azimuth is measured.

    ``azimuth_rad``: LiDAR-frame azimuths (CCW from x). The sweep starts opposite the trigger
    azimuth and turns clockwise (``spin="cw"``) or counter-clockwise, so the trigger azimuth is
    measured at ``period / 2``.
    """
    if spin not in SPINS:
        raise ValueError(f"lidar_spin {spin!r}: expected one of {', '.join(SPINS)}")
    start = float(trigger_az_rad) + math.pi
    az = np.asarray(azimuth_rad, np.float64)
    turned = (start - az) if spin == "cw" else (az - start)
    frac = np.mod(turned, 2.0 * math.pi) / (2.0 * math.pi)
    frac = np.where(frac >= 1.0, 0.0, frac)       # mod can round up to exactly 2π
    return frac * float(period_s)


def planar_motion(speed: float, yaw_rate: float,
                  dt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (x m, y m, yaw rad) of the LiDAR after ``dt`` s (array) of a constant twist.

    Expressed in the LiDAR frame at ``dt = 0``: ``speed`` m/s along x, ``yaw_rate`` rad/s about
    z (the exponential of the twist: a circular arc, a straight line when ``yaw_rate`` is 0).
    """
    dt = np.asarray(dt, np.float64)
    yaw = yaw_rate * dt
    if yaw_rate == 0.0:
        return speed * dt, np.zeros_like(dt), yaw
    return speed * np.sin(yaw) / yaw_rate, speed * (1.0 - np.cos(yaw)) / yaw_rate, yaw


def _planar_T(x, y, yaw) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.zeros(np.shape(x) + (4, 4))
    T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1] = c, -s, s, c
    T[..., 2, 2] = T[..., 3, 3] = 1.0
    T[..., 0, 3], T[..., 1, 3] = x, y
    return T


@dataclass(frozen=True)
class DrivePose:
    """Where one frame of a street drive (:func:`street_poses`) is on its street.

    ``x``, ``y`` (m) and ``yaw`` (rad) of the LiDAR at the frame's image instant, in the LiDAR
    frame of the scene's own pose (the drive's middle); ``frame`` is the frame's index (it seeds
    the frame's sensor noise); ``reach_m`` / ``bulge_m``: the largest ``|x|`` / ``|y|`` of the
    whole drive (the scene keeps that corridor free of cars).
    """

    frame: int
    x: float
    y: float
    yaw: float
    reach_m: float = 0.0
    bulge_m: float = 0.0


def street_poses(frames: int, period_s: float, speed: float, yaw_rate: float) -> list[DrivePose]:
    """Return the poses of ``frames`` frames every ``period_s`` s along one constant-twist arc.

    The vehicle moves at ``speed`` m/s and ``yaw_rate`` rad/s (:func:`planar_motion`); the
    drive's middle instant is the scene's own pose and heading, so the arc's chord runs along
    the street and a curve bends at most ``speed·yaw_rate·(T/2)²/2`` m off it (T the drive's
    length in s: 1.4 m for 20 frames at 15 m/s and 0.2 rad/s).
    """
    if frames < 1 or not period_s > 0:
        raise ValueError(f"street_poses: needs frames >= 1 and period_s > 0, got {frames}, "
                         f"{period_s}")
    t = (np.arange(frames) - (frames - 1) / 2.0) * float(period_s)
    x, y, yaw = planar_motion(float(speed), float(yaw_rate), t)
    reach, bulge = float(np.abs(x).max()), float(np.abs(y).max())
    return [DrivePose(i, float(x[i]), float(y[i]), float(yaw[i]), reach, bulge)
            for i in range(frames)]


def lidar_pose_at(meta: dict, t_s) -> np.ndarray:
    """Return ``T_world_lidar`` (4×4, or (…, 4, 4) for an array) at ``t_s`` s from the sweep start.

    ``meta``: a synthetic frame's metadata (``T_world_lidar`` at the image instant,
    ``image_time_s``, ``ego_twist``).
    """
    v, w = float(meta["ego_twist"][0]), float(meta["ego_twist"][5])
    x, y, yaw = planar_motion(v, w, np.asarray(t_s, np.float64) - float(meta["image_time_s"]))
    return np.asarray(meta["T_world_lidar"], np.float64) @ _planar_T(x, y, yaw)


def motion_meta(meta: dict) -> dict:
    """Return the sweep timing and motion entries of a frame's ``meta`` (those present)."""
    return {k: meta[k] for k in MOTION_META_KEYS if k in meta}


def _finite_number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text}")
    return value


def add_motion_arguments(parser: argparse.ArgumentParser, written: str = "") -> None:
    """Add ``--speed`` (m/s), ``--yaw-rate`` (rad/s) and ``--time-offset`` (s) to ``parser``.

    The synthetic vehicle's motion during the sweep and the camera's stamp offset (defaults None:
    static snapshots); ``written``: what the caller writes differently with them, appended to
    the help of ``--speed``.
    """
    parser.add_argument("--speed", type=_finite_number, default=None, metavar="M/S",
                        help="synthetic: the vehicle's speed in m/s along its forward axis during "
                             "the LiDAR's 0.1 s sweep; each point is measured from the pose at "
                             "its own time and left uncompensated, as a real spinning LiDAR "
                             "delivers it (default 0: static snapshots)" + written)
    parser.add_argument("--yaw-rate", type=_finite_number, default=None, metavar="RAD/S",
                        help="synthetic: the vehicle's yaw rate in rad/s over the sweep, "
                             "counter-clockwise seen from above positive (default 0)")
    parser.add_argument("--time-offset", type=_finite_number, default=None, metavar="S",
                        help="synthetic: the camera fires (and stamps its image) this many "
                             "seconds after the LiDAR passes the trigger azimuth (the camera's "
                             "optical axis); positive = camera later (default 0)")
