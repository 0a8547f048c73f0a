"""nuScenes loaders.

* :class:`NuScenesSample` reads an exported sample folder (the ``calib.json`` layout of
  ``shared/data/real/nuscenes_sample``): ``lidar_path`` (``.pcd.bin``), ``lidar2ego``,
  ``ego2global``, ``timestamp`` and per camera ``img_path``, ``cam2img`` (3×3), ``lidar2cam``
  (4×4, the reference ``T_cl``), ``cam2ego``, ``timestamp``.
* :class:`NuScenesDevkit` reads a full nuScenes release through the official ``nuscenes-devkit``
  (``import nuscenes``), composing the extrinsic across the two sensor timestamps:
  ``T_cl = (cam→ego)⁻¹ · (ego@cam_time→global)⁻¹ · (ego@lidar_time→global) · (lidar→ego)``.

LiDAR sweeps are float32 × 5 per point (x, y, z, intensity, ring); intensities are 0–255 and are
scaled to [0, 1]; the ring index is dropped (kept under ``meta["ring"]`` on request). The images
are rectified (nuScenes ships undistorted images): ``D`` is empty.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .frame import Frame
from ..geometry import matrix_from_quaternion_np, se3_inverse_np

__all__ = [
    "CAMERAS",
    "read_nuscenes_bin",
    "pose_matrix",
    "NuScenesSample",
    "NuScenesDevkit",
]

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT",
           "CAM_BACK_RIGHT")


def read_nuscenes_bin(path, n_fields: int = 5) -> np.ndarray:
    """Read a nuScenes ``.pcd.bin`` (float32 × ``n_fields``) → N×``n_fields`` float32 (raw)."""
    path = Path(path)
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % n_fields:
        raise ValueError(f"{path}: {raw.size * 4} bytes is not a multiple of {4 * n_fields} "
                         f"(float32 × {n_fields} per point); file truncated?")
    return raw.reshape(-1, n_fields)


def _xyzi(raw: np.ndarray) -> np.ndarray:
    pts = np.empty((raw.shape[0], 4), dtype=np.float32)
    pts[:, :3] = raw[:, :3]
    pts[:, 3] = np.clip(raw[:, 3] / 255.0, 0.0, 1.0)
    return pts


def pose_matrix(translation, rotation) -> np.ndarray:
    """4×4 transform from a nuScenes record's ``translation`` and ``rotation`` (w, x, y, z)."""
    T = np.eye(4)
    w, x, y, z = np.asarray(rotation, dtype=np.float64)
    T[:3, :3] = matrix_from_quaternion_np([x, y, z, w])
    T[:3, 3] = np.asarray(translation, dtype=np.float64)
    return T


def _read_rgb(path) -> np.ndarray:
    from .preprocessing import read_image_rgb
    return read_image_rgb(path)


def _camera_list(camera) -> list[str]:
    if camera is None or camera == "all":
        return list(CAMERAS)
    if isinstance(camera, str):
        return [camera]
    return list(camera)


class NuScenesSample:
    """The frames of one exported nuScenes sample folder (``calib.json`` layout).

    Args:
        root: the folder holding ``calib.json`` (paths inside it are relative to it).
        camera: a camera name (default ``"CAM_FRONT"``), a list of names, or ``None`` / ``"all"``
            for every camera in the file. One :class:`Frame` per camera, all sharing the sweep.
    """

    def __init__(self, root, camera="CAM_FRONT"):
        self.root = Path(root)
        calib_path = self.root / "calib.json"
        try:
            self.calib = json.loads(calib_path.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(
                f"{self.root}: no calib.json (nuScenes sample layout)") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"{calib_path}: not valid JSON ({exc})") from None
        cams = self.calib.get("cameras", {})
        wanted = list(cams) if camera is None or camera == "all" else _camera_list(camera)
        missing = [c for c in wanted if c not in cams]
        if missing:
            raise KeyError(f"{calib_path}: no camera(s) {missing}; available: {sorted(cams)}")
        self.cameras = wanted
        self.frame_ids = [f"nuscenes/{self.calib.get('token', self.root.name)}/{c}" for c in wanted]
        self._points: np.ndarray | None = None
        self._raw: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def points(self) -> np.ndarray:
        """Return the sweep as N×4 float32 (x, y, z, intensity/255), read once and cached."""
        if self._points is None:
            self._raw = read_nuscenes_bin(self.root / self.calib["lidar_path"])
            self._points = _xyzi(self._raw)
        return self._points

    def __getitem__(self, idx) -> Frame:
        if isinstance(idx, str):
            if idx not in self.cameras:
                raise KeyError(f"no camera {idx!r}; have {self.cameras}")
            i = self.cameras.index(idx)
        else:
            i = int(idx)
            if i < 0:
                i += len(self)
            if not 0 <= i < len(self):
                raise IndexError(f"camera index {idx} out of range for {len(self)} cameras")
        cam = self.cameras[i]
        c = self.calib["cameras"][cam]
        K = np.asarray(c["cam2img"], dtype=np.float64)[:3, :3]
        T = np.asarray(c["lidar2cam"], dtype=np.float64).reshape(4, 4)
        meta = {"dataset": "nuscenes", "camera": cam, "sample_token": self.calib.get("token"),
                "lidar_stamp": self.calib.get("timestamp"), "stamp": c.get("timestamp"),
                "sample_data_token": c.get("sample_data_token")}
        for key in ("lidar2ego", "ego2global"):
            if key in self.calib:
                meta[key] = np.asarray(self.calib[key], dtype=np.float64)
        if "cam2ego" in c:
            meta["cam2ego"] = np.asarray(c["cam2ego"], dtype=np.float64)
        return Frame(image=_read_rgb(self.root / c["img_path"]), points=self.points().copy(),
                     K=K, D=np.zeros(0), T_gt=T, frame_id=self.frame_ids[i],
                     distortion_model="", meta=meta)


class NuScenesDevkit:
    """Frames of a nuScenes release read through the official devkit.

    ``pip install nuscenes-devkit``; it is not a dependency of this project.

    Args:
        dataroot: the nuScenes root (holding ``samples/``, ``sweeps/``, ``v1.0-*``).
        version: e.g. ``"v1.0-mini"``, ``"v1.0-trainval"``.
        camera: the camera channel (default ``"CAM_FRONT"``).
        scenes: optional scene names (``"scene-0061"``...) to restrict to, in the given order.
        nusc: an already constructed ``NuScenes`` object (then ``dataroot``/``version`` are only
            used for paths); the devkit is not imported in that case.

    One frame per keyframe sample (LIDAR_TOP keyframe + the camera keyframe of that sample).
    ``T_gt = (cam→ego)⁻¹ · (ego(t_cam)→global)⁻¹ · (ego(t_lidar)→global) · (lidar→ego)``.
    """

    def __init__(self, dataroot, version: str = "v1.0-mini", camera: str = "CAM_FRONT",
                 scenes=None, nusc=None, lidar: str = "LIDAR_TOP"):
        if nusc is None:
            try:
                from nuscenes.nuscenes import NuScenes  # type: ignore
            except ImportError as exc:
                raise ImportError(
                    "NuScenesDevkit needs the nuScenes devkit (package 'nuscenes-devkit', "
                    "module 'nuscenes'), which is not installed; install it with "
                    "`pip install nuscenes-devkit`, or use NuScenesSample for an exported "
                    f"sample folder ({exc})") from exc
            nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
        self.nusc = nusc
        self.dataroot = Path(getattr(nusc, "dataroot", dataroot))
        self.version = version
        self.camera = camera
        self.lidar = lidar
        if scenes is None:
            scene_recs = list(nusc.scene)
        else:
            by_name = {s["name"]: s for s in nusc.scene}
            missing = [s for s in scenes if s not in by_name]
            if missing:
                raise KeyError(f"unknown scene(s) {missing}")
            scene_recs = [by_name[s] for s in scenes]
        self.sample_tokens: list[str] = []
        self.scene_names: list[str] = []
        for sc in scene_recs:
            tok = sc["first_sample_token"]
            while tok:
                self.sample_tokens.append(tok)
                self.scene_names.append(sc["name"])
                tok = nusc.get("sample", tok)["next"]
        self.frame_ids = [f"nuscenes/{s}/{t}/{camera}" for s, t in zip(self.scene_names,
                                                                       self.sample_tokens)]

    def __len__(self) -> int:
        return len(self.sample_tokens)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def extrinsic(self, lidar_sd: dict, cam_sd: dict) -> np.ndarray:
        """``T_cl`` between two ``sample_data`` records, through the global frame."""
        g = self.nusc.get
        cs_l = g("calibrated_sensor", lidar_sd["calibrated_sensor_token"])
        cs_c = g("calibrated_sensor", cam_sd["calibrated_sensor_token"])
        ep_l = g("ego_pose", lidar_sd["ego_pose_token"])
        ep_c = g("ego_pose", cam_sd["ego_pose_token"])
        lidar2ego = pose_matrix(cs_l["translation"], cs_l["rotation"])
        ego2global_l = pose_matrix(ep_l["translation"], ep_l["rotation"])
        ego2global_c = pose_matrix(ep_c["translation"], ep_c["rotation"])
        cam2ego = pose_matrix(cs_c["translation"], cs_c["rotation"])
        return se3_inverse_np(cam2ego) @ se3_inverse_np(ego2global_c) @ ego2global_l @ lidar2ego

    def __getitem__(self, idx) -> Frame:
        i = int(idx)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"sample index {idx} out of range for {len(self)} samples")
        g = self.nusc.get
        sample = g("sample", self.sample_tokens[i])
        lidar_sd = g("sample_data", sample["data"][self.lidar])
        cam_sd = g("sample_data", sample["data"][self.camera])
        cs_c = g("calibrated_sensor", cam_sd["calibrated_sensor_token"])
        K = np.asarray(cs_c["camera_intrinsic"], dtype=np.float64)[:3, :3]
        points = _xyzi(read_nuscenes_bin(self.dataroot / lidar_sd["filename"]))
        meta = {"dataset": "nuscenes", "camera": self.camera, "scene": self.scene_names[i],
                "sample_token": sample["token"] if "token" in sample else self.sample_tokens[i],
                "lidar_stamp": lidar_sd["timestamp"] * 1e-6, "stamp": cam_sd["timestamp"] * 1e-6}
        return Frame(image=_read_rgb(self.dataroot / cam_sd["filename"]), points=points, K=K,
                     D=np.zeros(0), T_gt=self.extrinsic(lidar_sd, cam_sd),
                     frame_id=self.frame_ids[i], distortion_model="", meta=meta)
