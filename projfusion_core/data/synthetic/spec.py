"""Sensor specs: a synthetic preset with its LiDAR kind, camera and condition as one string.

``"kitti"`` is the preset as it is; ``"kitti:lidar=rosette,camera=2048x1536x1200,condition=fog"``
the preset scanned by a rosette LiDAR, seen by a 2048×1536 camera of focal length 1200 px, in
fog; ``"kitti:speed=15,yaw_rate=0.2,time_offset=0.02"`` on a vehicle at 15 m/s turning at
0.2 rad/s, the image taken 20 ms after the camera trigger (``sweep``), and with ``scans=instant``
each scan taken at its image's instant (the baseline without the sweep). A string crosses
process boundaries and JSON unchanged, and the default spec is the preset name itself
(what ``projfusion-eval --preset`` always took).
"""
from __future__ import annotations

import dataclasses

from .config import SyntheticConfig

__all__ = ["PRESETS", "sensor_spec", "synthetic_config"]

PRESETS = ("kitti", "nuscenes")


def sensor_spec(preset: str = "kitti", lidar: str | None = None,
                camera: tuple[int, int, float] | None = None,
                condition: str | None = None, speed: float | None = None,
                yaw_rate: float | None = None, time_offset: float | None = None,
                instant_scans: bool = False) -> str:
    """Return the spec string of a preset with optional LiDAR kind, camera, condition and motion.

    ``camera`` = (width px, height px, fx px); ``condition`` None or "clear" adds nothing;
    ``speed`` (m/s), ``yaw_rate`` (rad/s), ``time_offset`` (s; ``SyntheticConfig.with_motion``)
    None or 0 add nothing; ``instant_scans`` adds ``scans=instant`` (every scan taken at its
    image's instant: ``SyntheticConfig.lidar_instant_scans``). ``preset`` may itself be a spec:
    the new keys are appended.
    The string is validated by building its config once.
    """
    preset, _, rest = str(preset).partition(":")
    parts = [p for p in rest.split(",") if p]
    if lidar:
        parts.append(f"lidar={lidar}")
    if camera is not None:
        w, h, fx = camera
        parts.append(f"camera={int(w)}x{int(h)}x{float(fx):g}")
    if condition and condition != "clear":
        parts.append(f"condition={condition}")
    for key, value in (("speed", speed), ("yaw_rate", yaw_rate), ("time_offset", time_offset)):
        if value is not None and float(value) != 0.0:
            parts.append(f"{key}={float(value)!r}")
    if instant_scans:
        parts.append("scans=instant")
    spec = f"{preset}:{','.join(parts)}" if parts else str(preset)
    synthetic_config(spec)
    return spec


def synthetic_config(spec: str) -> SyntheticConfig:
    """Return the :class:`SyntheticConfig` of a spec string (ValueError when malformed)."""
    preset, _, rest = str(spec).partition(":")
    if preset not in PRESETS:
        raise ValueError(f"synthetic preset {preset!r}: use one of {', '.join(PRESETS)}")
    cfg = getattr(SyntheticConfig, preset)()
    motion = {"speed": 0.0, "yaw_rate": 0.0, "time_offset": 0.0}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        if key in motion:
            try:
                motion[key] = float(value)
            except ValueError:
                raise ValueError(f"{key}={value!r}: expected a number") from None
        elif key == "scans":
            if value not in ("instant", "sweep"):
                raise ValueError(f"scans={value!r}: expected instant or sweep")
            cfg = dataclasses.replace(cfg, lidar_instant_scans=value == "instant")
        elif key == "lidar":
            cfg = cfg.with_lidar(value)
        elif key == "condition":
            cfg = cfg.with_condition(value)
        elif key == "camera":
            try:
                w, h, fx = value.split("x")
                cfg = cfg.with_camera(int(w), int(h), float(fx))
            except ValueError as exc:
                raise ValueError(f"camera={value!r}: expected WIDTHxHEIGHTxFX ({exc})") from exc
        else:
            raise ValueError(f"sensor spec {spec!r}: unknown key {key!r} (lidar, camera, "
                             "condition, speed, yaw_rate, time_offset, scans)")
    if any(motion.values()):
        cfg = cfg.with_motion(motion["speed"], motion["yaw_rate"], motion["time_offset"])
    return cfg
