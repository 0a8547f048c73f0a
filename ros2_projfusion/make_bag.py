"""``make_bag``: write a rosbag2 bag of the calibration node's inputs, with ground truth.

Sources: the synthetic street world (``--synthetic N --seed S``) or a folder of KITTI frames
(``--kitti DIR``: the object layout ``DIR/{calib,image_2,velodyne}`` or an odometry sequence
``DIR/{calib.txt,image_2,velodyne}``, or ``DIR/sequences/<NN>`` with ``--sequence``).

Topics (the node's defaults)::

    /camera/image_raw     sensor_msgs/msg/Image        rgb8, frame_id camera_optical
    /camera/camera_info   sensor_msgs/msg/CameraInfo   K, D, size of the image
    /lidar/points         sensor_msgs/msg/PointCloud2  x, y, z, intensity FLOAT32, frame_id lidar
                                                       (+ ring UINT16 with --lidar spinning*,
                                                       + time FLOAT32 with --speed & co.)
    /tf_static            tf2_msgs/msg/TFMessage       camera_optical <- lidar (T_cl, ground truth)
                                                       (with --odometry: base_link -> lidar and
                                                       base_link -> camera_optical)
    /tf                   tf2_msgs/msg/TFMessage       with --odometry: odom -> base_link every
                                                       10 ms (the vehicle's true poses)

Frame k is stamped ``start + k / rate`` (10 Hz by default) on the camera, the LiDAR
``--lidar-offset-ms`` later (a few milliseconds, as from two unsynchronised drivers); the log
time of every message is its header stamp. KITTI's camera fires when the LiDAR faces forward,
mid-sweep, so a KITTI bag's cloud stamp is (about) its sweep's middle: replay it with
``motion.compensation`` on and ``lidar.stamp_position: middle``. ``/tf_static`` is written once
before the first frame and again whenever the ground truth changes (KITTI object frames carry
their own calibration; ``--extrinsic per-scene`` synthetic scenes each have their own mount).

Synthetic sensors: ``--lidar spinning64|spinning32|spinning16|rosette|raster`` (default: the
preset's scanner; spinning kinds add a ``ring`` UINT16 field as Velodyne/Hesai drivers do),
``--camera WIDTH HEIGHT FX`` (the image size and focal length; with KITTI ``--camera 2|3`` picks
the camera) and ``--condition clear|fog|night`` (``projfusion_core.data.synthetic``).

A sweeping LiDAR on a moving vehicle: ``--speed M/S`` (``--yaw-rate RAD/S``, ``--time-offset
S``; ``projfusion_core.data.synthetic.sweep``) scans each column from the pose at its own time,
uncompensated, as a real spinning LiDAR; the cloud then carries a ``time`` FLOAT32 field
(seconds from the sweep start) and is stamped at the sweep start, as the Velodyne driver does,
while the image is stamped at the instant it was taken (mid-sweep plus ``--time-offset``): the
cloud stamp is the image stamp minus the frame's image time (50 ms + offset for a 0.1 s sweep),
not ``--lidar-offset-ms``.

``--odometry`` (with ``--street``, a continuous drive) adds the vehicle's odometry as a real
stack publishes it: ``/tf`` ``odom → base_link`` every 10 ms over every sweep (the true poses of
the drive) under a static ``base_link → lidar`` mount (:data:`BASE_T_LIDAR`), the camera placed
by ``base_link → camera_optical`` so that the ground truth ``camera_optical ← lidar`` is the same
chain; ``replay`` with ``motion.compensation: tf`` takes the ego-motion from it.

Storage: MCAP (default) or sqlite3 (``--storage sqlite3``), written with rosbags.
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
import sys
from typing import Iterator

import numpy as np

from .bags import (BagError, BagWriter, build_camera_info, build_image, build_pointcloud2,
                   build_tf_message, CAMERA_INFO, IMAGE, POINTCLOUD2, STORAGE_CHOICES, TF_MESSAGE)

__all__ = ["main", "build_parser", "write_bag", "synthetic_frames", "kitti_frames"]

IMAGE_TOPIC = "/camera/image_raw"
CAMERA_INFO_TOPIC = "/camera/camera_info"
POINTS_TOPIC = "/lidar/points"
TF_STATIC_TOPIC = "/tf_static"
TF_TOPIC = "/tf"
CAMERA_FRAME = "camera_optical"
LIDAR_FRAME = "lidar"
ODOM_FRAME = "odom"
BASE_FRAME = "base_link"
#: ``T_base_lidar`` of ``--odometry`` bags: the LiDAR 1.2 m ahead of and 1.73 m above base_link
BASE_T_LIDAR = np.array([[1.0, 0.0, 0.0, 1.2], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.73],
                         [0.0, 0.0, 0.0, 1.0]])
#: the odometry's sample period (ns) and how far beyond each sweep it is written
ODOMETRY_STEP_NS = 10_000_000
ODOMETRY_MARGIN_NS = 20_000_000
DEFAULT_START_S = 1_700_000_000.0


def synthetic_frames(n: int, seed: int, width: int | None = None, height: int | None = None,
                     preset: str = "kitti", azimuth_step_deg: float | None = None,
                     per_scene_extrinsic: bool = False,
                     rig_offset: tuple[float, float] | None = None,
                     rig_extrinsic: np.ndarray | None = None, lidar: str | None = None,
                     camera: tuple[int, int, float] | None = None,
                     condition: str | None = None, speed: float | None = None,
                     yaw_rate: float | None = None,
                     time_offset: float | None = None, street: bool = False,
                     period_s: float = 0.1) -> Iterator:
    """``n`` synthetic frames, scene seeds ``seed .. seed + n - 1``.

    ``street``: the frames are ONE street (scene ``seed``) driven through at ``speed`` /
    ``yaw_rate``, a frame every ``period_s`` (``synthetic.sweep.street_poses``), so consecutive
    scans overlap as a real drive's do and a replay's scan registration has true motion to find.

    ``lidar`` (a kind of ``LIDAR_KINDS``), ``camera`` (width, height, fx in pixels; not with
    ``width`` / ``height``) and ``condition`` (clear, fog, night) change the sensors; None keeps
    the preset's. ``speed`` (m/s), ``yaw_rate`` (rad/s) and ``time_offset`` (s) move the vehicle
    during the sweep (``SyntheticConfig.with_motion``).

    Without ``per_scene_extrinsic`` the rig is fixed, as one car recorded over time: the given
    ``rig_extrinsic`` (4×4 ``T_cl``), else one drawn ``rig_offset = (metres, degrees)`` away from
    the preset's nominal mount in random directions plus the usual jitter (seeded by ``seed``),
    else the nominal mount itself.
    """
    from projfusion_core.data.synthetic import generate_frame, sensor_spec, synthetic_config
    from projfusion_core.data.synthetic import rig_extrinsic as draw_rig
    if preset not in ("kitti", "nuscenes"):
        raise ValueError(f"--preset: expected kitti or nuscenes, got {preset!r}")
    if camera is not None and (width or height):
        raise ValueError("--camera WIDTH HEIGHT FX sets the image size; not with --width/--height")
    cfg = synthetic_config(sensor_spec(preset, lidar, camera, condition, speed, yaw_rate,
                                       time_offset))
    if width or height:
        cfg = cfg.with_image_size(int(width or cfg.width), int(height or cfg.height))
    if azimuth_step_deg:
        cfg = dataclasses.replace(cfg, lidar_azimuth_step_deg=float(azimuth_step_deg))
    T_rig = None
    if not per_scene_extrinsic:
        if rig_extrinsic is not None:
            T_rig = np.asarray(rig_extrinsic, dtype=np.float64)
        elif rig_offset is not None:
            T_rig = draw_rig(np.random.default_rng([int(seed), 0x816]), cfg,
                             float(rig_offset[0]), float(rig_offset[1]))
        cfg = dataclasses.replace(cfg, rot_jitter_deg=0.0, trans_jitter_m=0.0)
    if street:
        from projfusion_core.data.synthetic import SyntheticWorld
        from projfusion_core.data.synthetic.sweep import street_poses
        world = SyntheticWorld(cfg)
        for pose in street_poses(int(n), float(period_s), cfg.ego_speed_mps,
                                 cfg.ego_yaw_rate_rps):
            yield world.frame(int(seed), T_rig, pose)
        return
    for i in range(int(n)):
        yield generate_frame(int(seed) + i, cfg, T_rig)


def kitti_frames(root: str | Path, sequence: str | None = None, limit: int | None = None,
                 camera: int = 2) -> Iterator:
    """Frames of a KITTI object folder or odometry sequence (``ValueError`` when empty)."""
    from projfusion_core.data.kitti import KittiObject, KittiOdometry
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"--kitti {root}: not a folder")
    if (root / "calib").is_dir():
        ds = KittiObject(root, camera=camera)
    elif (root / "calib.txt").is_file() or (root / "sequences").is_dir() or sequence:
        ds = KittiOdometry(root, sequence=sequence, camera=camera)
    else:
        raise ValueError(f"--kitti {root}: neither the KITTI object layout (calib/, "
                         f"image_{camera}/, velodyne/) nor an odometry sequence (calib.txt, "
                         f"image_{camera}/, velodyne/; or sequences/ with --sequence)")
    if len(ds) == 0:
        raise ValueError(f"--kitti {root}: no frames (no file stem present in all of the "
                         f"calibration, image_{camera}/*.png and velodyne/*.bin)")
    n = len(ds) if limit is None else min(int(limit), len(ds))
    for i in range(n):
        yield ds[i]


def write_bag(out: str | Path, frames, storage: str = "mcap", rate_hz: float = 10.0,
              lidar_offset_ms: float = 4.0, start_s: float = DEFAULT_START_S,
              camera_frame: str = CAMERA_FRAME, lidar_frame: str = LIDAR_FRAME,
              progress: bool = False, point_times: bool = False,
              odometry: bool = False) -> dict:
    """Write ``frames`` (``projfusion_core`` Frames with ``T_gt``) into a rosbag2 bag.

    With ``point_times`` the clouds of frames that carry their sweep's timing (synthetic
    ``meta["point_time_s"]`` and ``meta["image_time_s"]``, seconds from the sweep start) get a
    ``time`` FLOAT32 field and the stamp of the sweep start (the image stamp minus the image
    time) instead of ``lidar_offset_ms`` after the image.

    With ``odometry`` (frames of one continuous synthetic drive with ``point_times``) the
    ``/tf`` odometry ``odom → base_link`` over each sweep (:func:`_odometry`) and the static
    tree ``base_link → lidar``, ``base_link → camera`` are written instead of
    ``camera ← lidar``.

    Returns ``{"frames": n, "counts": {topic: n}, "path": str}``. When a frame fails to load,
    the bag is closed with the frames written so far and the error propagates.
    """
    if not rate_hz > 0:
        raise ValueError(f"--rate: expected > 0 Hz, got {rate_hz}")
    period_ns = int(round(1e9 / rate_hz))
    offset_ns = int(round(lidar_offset_ms * 1e6))
    if abs(offset_ns) >= period_ns:
        raise ValueError(f"--lidar-offset-ms {lidar_offset_ms} is not below the frame period "
                         f"({period_ns * 1e-6:g} ms)")
    t0 = int(round(start_s * 1e9))
    n = 0
    last_gt = None
    with BagWriter(out, storage=storage) as bag:
        ts = bag.ts
        for k, frame in enumerate(frames):
            t_cam = t0 + k * period_ns
            t_lidar = t_cam + offset_ns
            times = _time_field(frame) if point_times else None
            if times is not None:
                t_lidar = t_cam - int(round(float(frame.meta["image_time_s"]) * 1e9))
            if odometry and times is None:
                raise ValueError(f"frame {frame.frame_id}: --odometry needs the sweep's timing "
                                 "(a synthetic drive with --speed)")
            if frame.T_gt is not None and (last_gt is None
                                           or not np.array_equal(last_gt, frame.T_gt)):
                t_tf = min(t_cam, t_lidar) - 1_000_000 if n else t0 - period_ns // 2
                tree = ([(BASE_FRAME, lidar_frame, BASE_T_LIDAR),
                         (BASE_FRAME, camera_frame, BASE_T_LIDAR @ np.linalg.inv(frame.T_gt))]
                        if odometry else [(camera_frame, lidar_frame, frame.T_gt)])
                bag.write(TF_STATIC_TOPIC, TF_MESSAGE, t_tf, build_tf_message(ts, tree, t_tf))
                last_gt = np.array(frame.T_gt, copy=True)
            h, w = frame.image.shape[:2]
            D = np.asarray(frame.D, dtype=np.float64).reshape(-1)
            info = build_camera_info(ts, frame.K, w, h, camera_frame, t_cam, D=D,
                                     distortion_model=frame.distortion_model or "plumb_bob")
            events = [(t_cam, CAMERA_INFO_TOPIC, CAMERA_INFO, info),
                      (t_cam, IMAGE_TOPIC, IMAGE, build_image(ts, frame.image, camera_frame,
                                                              t_cam)),
                      (t_lidar, POINTS_TOPIC, POINTCLOUD2,
                       build_pointcloud2(ts, frame.points, lidar_frame, t_lidar,
                                         ring=_ring_field(frame), time=times))]
            if odometry:
                events += [(t, TF_TOPIC, TF_MESSAGE, build_tf_message(
                    ts, [(ODOM_FRAME, BASE_FRAME, T)], t)) for t, T in _odometry(frame, t_lidar)]
            for t, topic, msgtype, msg in sorted(events, key=lambda e: e[0]):
                bag.write(topic, msgtype, t, msg)
            n += 1
            if progress:
                print(f"\rmake_bag: {n} frames", end="", file=sys.stderr, flush=True)
        counts = dict(bag.counts)
    if progress and n:
        print(file=sys.stderr)
    if n == 0:
        raise ValueError("no frames to write")
    return {"frames": n, "counts": counts, "path": str(out)}


def _ring_field(frame) -> np.ndarray | None:
    """Return the ``ring`` of a synthetic frame of an explicitly chosen spinning LiDAR, else None.

    The default scanner's bags stay as they were (x, y, z, intensity only).
    """
    meta = frame.meta if isinstance(frame.meta, dict) else {}
    if meta.get("lidar_pattern") is None or meta.get("point_ring") is None:
        return None
    return np.asarray(meta["point_ring"])


def _time_field(frame) -> np.ndarray | None:
    """Return the per-point times (s from the sweep start) of a synthetic frame, else None."""
    meta = frame.meta if isinstance(frame.meta, dict) else {}
    if meta.get("point_time_s") is None or meta.get("image_time_s") is None:
        return None
    return np.asarray(meta["point_time_s"], np.float32)


def _camera_option(values: list[str] | None) -> tuple[int | None, tuple | None]:
    """``--camera``: one value → the KITTI camera (2 or 3); three → synthetic WIDTH HEIGHT FX."""
    if values is None:
        return None, None
    if len(values) == 1:
        if values[0] not in ("2", "3"):
            raise ValueError(f"--camera {values[0]}: the KITTI camera is 2 or 3")
        return int(values[0]), None
    if len(values) == 3:
        try:
            w, h, fx = int(values[0]), int(values[1]), float(values[2])
        except ValueError as exc:
            raise ValueError(f"--camera {' '.join(values)}: expected WIDTH HEIGHT FX "
                             f"({exc})") from exc
        if not (w > 0 and h > 0 and fx > 0):
            raise ValueError(f"--camera {' '.join(values)}: expected positive values")
        return None, (w, h, fx)
    raise ValueError(f"--camera: expected 2|3 (KITTI) or WIDTH HEIGHT FX (synthetic), got "
                     f"{' '.join(values)}")


def _odometry(frame, sweep_start_ns: int) -> list[tuple[int, np.ndarray]]:
    """Return ``(stamp ns, T_odom_base)`` every :data:`ODOMETRY_STEP_NS` over a frame's sweep.

    From :data:`ODOMETRY_MARGIN_NS` before the sweep's start to as long after its end (the
    sweep lasts ``meta["sweep_period_s"]``, default 0.1 s); ``odom`` is the synthetic world.
    """
    from projfusion_core.data.synthetic.sweep import lidar_pose_at
    period_ns = int(round(float(frame.meta.get("sweep_period_s", 0.1)) * 1e9))
    offsets = np.arange(-ODOMETRY_MARGIN_NS, period_ns + ODOMETRY_MARGIN_NS + 1, ODOMETRY_STEP_NS)
    base_T_lidar_inv = np.linalg.inv(BASE_T_LIDAR)
    return [(int(sweep_start_ns + dt), lidar_pose_at(frame.meta, dt * 1e-9) @ base_T_lidar_inv)
            for dt in offsets]


def build_parser() -> argparse.ArgumentParser:
    from projfusion_core.data.synthetic import CONDITIONS, LIDAR_KINDS
    from projfusion_core.data.synthetic.sweep import add_motion_arguments
    p = argparse.ArgumentParser(
        prog="make_bag",
        description="Write a rosbag2 bag (MCAP or sqlite3) of the calibration node's inputs with "
                    "the ground truth on /tf_static, from the synthetic world or KITTI frames.",
        epilog="Topics: /camera/image_raw, /camera/camera_info, /lidar/points, /tf_static "
               "(camera_optical <- lidar = ground truth).")
    p.add_argument("out", help="output bag directory (must not exist)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--synthetic", type=int, metavar="N", help="N synthetic frames")
    p.add_argument("--street", action="store_true",
                   help="synthetic: the N frames are one street driven through at --speed / "
                        "--yaw-rate, a frame every 1/--rate s (a new street a frame without it)")
    p.add_argument("--odometry", action="store_true",
                   help="with --street: also the vehicle's odometry, /tf odom -> base_link every "
                        "10 ms, under /tf_static base_link -> lidar and -> camera_optical")
    src.add_argument("--kitti", metavar="DIR", help="a folder of KITTI frames (object layout "
                                                    "or odometry sequence)")
    p.add_argument("--seed", type=int, default=0, help="first synthetic scene seed (default 0)")
    p.add_argument("--preset", default="kitti", choices=("kitti", "nuscenes"),
                   help="synthetic sensor preset (default kitti)")
    p.add_argument("--width", type=int, default=None, help="synthetic image width (pixels; K "
                                                           "is scaled)")
    p.add_argument("--height", type=int, default=None, help="synthetic image height (pixels)")
    p.add_argument("--azimuth-step", type=float, default=None, metavar="DEG",
                   help="synthetic LiDAR azimuth step in degrees (coarser = fewer points)")
    p.add_argument("--extrinsic", choices=("fixed", "per-scene"), default="fixed",
                   help="synthetic ground truth: 'fixed' = the nominal mount for all frames "
                        "(default), 'per-scene' = each scene's own jittered mount")
    rig = p.add_mutually_exclusive_group()
    rig.add_argument("--rig-offset", type=float, nargs=2, metavar=("M", "DEG"), default=None,
                     help="synthetic, fixed extrinsic: the rig is the nominal mount moved by M "
                          "metres and DEG degrees in random directions (seeded by --seed) plus "
                          "the usual jitter (default: the nominal mount)")
    rig.add_argument("--rig-extrinsic", type=float, nargs=7, default=None,
                     metavar=("X", "Y", "Z", "QX", "QY", "QZ", "QW"),
                     help="synthetic, fixed extrinsic: this T_cl (LiDAR -> camera optical, metres "
                          "and a unit quaternion) for every frame")
    p.add_argument("--sequence", default=None, help="KITTI odometry sequence (with sequences/)")
    p.add_argument("--camera", nargs="+", default=None, metavar="V",
                   help="KITTI: the camera, 2 (default) or 3; synthetic: WIDTH HEIGHT FX, the "
                        "image size and focal length in pixels (principal point at the centre)")
    p.add_argument("--lidar", choices=LIDAR_KINDS, default=None,
                   help="synthetic LiDAR (default: the preset's, HDL-64 for kitti, HDL-32 for "
                        "nuscenes); spinning kinds add a ring UINT16 field")
    p.add_argument("--condition", choices=tuple(CONDITIONS), default=None,
                   help="synthetic conditions: clear (default), fog (LiDAR returns beyond 30 m "
                        "lost, near clutter, 50 m visibility), night (dark, noisy image)")
    add_motion_arguments(p, written="; with any of the three the clouds get the time "
                         "FLOAT32 field (s from the sweep start) and are stamped at the "
                         "sweep start")
    p.add_argument("--max-frames", type=int, default=None, help="KITTI: at most this many")
    p.add_argument("--storage", choices=STORAGE_CHOICES, default="mcap",
                   help="rosbag2 storage plugin (default mcap)")
    p.add_argument("--rate", type=float, default=10.0, help="frame rate in Hz (default 10)")
    p.add_argument("--lidar-offset-ms", type=float, default=None,
                   help="LiDAR stamp minus camera stamp, milliseconds (default 4; not with "
                        "--speed / --yaw-rate / --time-offset, whose clouds are stamped at "
                        "their sweep start)")
    p.add_argument("--start", type=float, default=DEFAULT_START_S,
                   help="stamp of the first frame, seconds since the epoch")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    try:
        if out.exists():
            raise BagError(f"output {out} already exists; remove it or choose another path")
        kitti_camera, synthetic_camera = _camera_option(args.camera)
        motion = (args.speed, args.yaw_rate, args.time_offset)
        point_times = any(v is not None for v in motion)
        for flag, v in zip(("--speed", "--yaw-rate", "--time-offset"), motion):
            if v is not None and not np.isfinite(v):
                raise ValueError(f"{flag}: expected a finite number, got {v}")
        if point_times and args.synthetic is None:
            raise ValueError("--speed, --yaw-rate and --time-offset are synthetic options")
        if point_times and args.lidar_offset_ms is not None:
            raise ValueError("--lidar-offset-ms: not with --speed / --yaw-rate / --time-offset "
                             "(the clouds are stamped at their sweep start)")
        if args.street and args.synthetic is None:
            raise ValueError("--street is a synthetic option (with --synthetic N)")
        if args.odometry and not (args.street and point_times):
            raise ValueError("--odometry needs --street and --speed (one continuous drive "
                             "whose poses the odometry gives)")
        if args.synthetic is not None:
            if not args.rate > 0:
                raise ValueError(f"--rate: expected > 0 Hz, got {args.rate}")
            if kitti_camera is not None:
                raise ValueError("--camera 2|3 picks a KITTI camera; synthetic: WIDTH HEIGHT FX")
            if args.synthetic < 1:
                raise ValueError(f"--synthetic: expected at least 1 frame, got {args.synthetic}")
            if args.extrinsic == "per-scene" and (args.rig_offset or args.rig_extrinsic):
                raise ValueError("--rig-offset / --rig-extrinsic fix the rig; not with "
                                 "--extrinsic per-scene")
            T_rig = None
            if args.rig_extrinsic is not None:
                from .params import pose_matrix
                T_rig = pose_matrix("--rig-extrinsic", list(args.rig_extrinsic))
            frames = synthetic_frames(args.synthetic, args.seed, args.width, args.height,
                                      args.preset, args.azimuth_step,
                                      per_scene_extrinsic=args.extrinsic == "per-scene",
                                      rig_offset=args.rig_offset, rig_extrinsic=T_rig,
                                      lidar=args.lidar, camera=synthetic_camera,
                                      condition=args.condition, speed=args.speed,
                                      yaw_rate=args.yaw_rate, time_offset=args.time_offset,
                                      street=args.street, period_s=1.0 / args.rate)
            rig = ("one mount per scene" if args.extrinsic == "per-scene" else
                   "the given rig" if T_rig is not None else
                   f"a rig {args.rig_offset[0]:g} m / {args.rig_offset[1]:g}° off the nominal "
                   "mount" if args.rig_offset else "the nominal mount")
            sensors = "".join(f", {v}" for v in (args.lidar, args.condition) if v)
            if point_times:
                sensors += (f", {args.speed or 0:g} m/s, {args.yaw_rate or 0:g} rad/s, "
                            f"image {args.time_offset or 0:g} s after the trigger, time field")
            if synthetic_camera is not None:
                sensors += ", camera {}×{} fx {:g}".format(*synthetic_camera)
            what = f"{args.synthetic} synthetic frames (seed {args.seed}, {rig}{sensors})"
        else:
            if synthetic_camera is not None or args.lidar or args.condition:
                raise ValueError("--lidar, --condition and --camera WIDTH HEIGHT FX are "
                                 "synthetic options")
            frames = kitti_frames(args.kitti, args.sequence, args.max_frames,
                                  2 if kitti_camera is None else kitti_camera)
            first = next(frames)  # raises for an empty / malformed folder before the bag exists
            frames = _chain(first, frames)
            what = f"KITTI frames from {args.kitti}"
        result = write_bag(out, frames, storage=args.storage, rate_hz=args.rate,
                           lidar_offset_ms=4.0 if args.lidar_offset_ms is None
                           else args.lidar_offset_ms, start_s=args.start,
                           progress=not args.quiet and sys.stderr.isatty(),
                           point_times=point_times, odometry=args.odometry)
    except (BagError, ValueError, OSError, KeyError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"make_bag: error: {msg}", file=sys.stderr)
        return 2
    counts = ", ".join(f"{t} {n}" for t, n in sorted(result["counts"].items()))
    print(f"make_bag: wrote {result['path']} ({args.storage}): {what}; messages: {counts}")
    return 0


def _chain(first, rest):
    yield first
    yield from rest


if __name__ == "__main__":
    sys.exit(main())
