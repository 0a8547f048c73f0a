"""KITTI loaders: the odometry benchmark (sequences) and the object benchmark (single frames).

Both give :class:`~projfusion_core.data.frame.Frame` objects whose ``T_gt`` is the LiDAR →
camera-2 (left colour camera, rectified optical frame) extrinsic and whose ``K`` is ``P2[:, :3]``.

* Odometry (``<root>/sequences/SS/{calib.txt, image_2/*.png, velodyne/*.bin, times.txt}``): the
  ``Tr`` line maps velodyne → rectified camera 0, and ``P2 = K·[I | t₂]``, so
  ``T_cam2_velo = [I | K⁻¹·P2[:, 3]] · Tr``.
* Object (``<root>/{calib/*.txt, image_2/*.png, velodyne/*.bin}``): ``x_img = P2 · R0_rect ·
  Tr_velo_to_cam · x``, so
  ``T_cam2_velo = [I | K⁻¹·P2[:, 3]] · R0_rect(4×4) · Tr_velo_to_cam(4×4)``.

The velodyne ``.bin`` files are float32 ``x, y, z, reflectance`` (reflectance already in [0, 1]).
The images are rectified (no distortion): ``Frame.D`` is empty and ``distortion_model`` is "".
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .frame import Frame

__all__ = [
    "parse_kitti_calib",
    "kitti_cam_from_projection",
    "kitti_odometry_extrinsic",
    "kitti_object_extrinsic",
    "read_velodyne_bin",
    "KittiOdometry",
    "KittiObject",
]


def parse_kitti_calib(path) -> dict[str, np.ndarray]:
    """Parse a KITTI calibration text file (``KEY: v1 v2 ...`` lines) into float64 arrays.

    Values with 12 numbers are returned as 3×4 matrices (``P0..P3``, ``Tr``, ``Tr_velo_to_cam``,
    ...), with 9 numbers as 3×3 (``R0_rect``, ``R_rect_00``, ``K_00`` ...), anything else as a
    flat vector. Lines whose values are not numbers (e.g. ``calib_time: 09-Jan-2012 14:00``) and
    blank lines are skipped. Raises ``ValueError`` naming the file when nothing could be parsed.
    """
    path = Path(path)
    out: dict[str, np.ndarray] = {}
    with open(path, "r", encoding="ascii", errors="replace") as f:
        for line in f:
            line = line.strip()
            if not line or ":" not in line:
                continue
            key, _, rest = line.partition(":")
            try:
                vals = np.array([float(v) for v in rest.split()], dtype=np.float64)
            except ValueError:
                continue
            if vals.size == 12:
                vals = vals.reshape(3, 4)
            elif vals.size == 9:
                vals = vals.reshape(3, 3)
            out[key.strip()] = vals
    if not out:
        raise ValueError(f"{path}: no KITTI calibration entries found")
    return out


def _to4x4(m: np.ndarray) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    out = np.eye(4)
    out[: m.shape[0], : m.shape[1]] = m
    return out


def kitti_cam_from_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a 3×4 rectified projection ``P = K·[I | t]`` into ``K`` (3×3) and ``[I | t]`` (4×4)."""
    P = np.asarray(P, dtype=np.float64).reshape(3, 4)
    K = P[:, :3].copy()
    T = np.eye(4)
    T[:3, 3] = np.linalg.solve(K, P[:, 3])
    return K, T


def kitti_odometry_extrinsic(calib: dict[str, np.ndarray],
                             camera: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """``(K, T_cam_velo)`` from an odometry ``calib.txt`` dict: ``[I | K⁻¹·P[:, 3]] · Tr``."""
    P = calib[f"P{camera}"]
    tr = calib.get("Tr", calib.get("Tr_velo_to_cam"))
    if tr is None:
        raise KeyError("calibration has no 'Tr' (velodyne → camera 0) entry")
    K, T_cam_cam0 = kitti_cam_from_projection(P)
    return K, T_cam_cam0 @ _to4x4(np.asarray(tr).reshape(3, 4))


def kitti_object_extrinsic(calib: dict[str, np.ndarray],
                           camera: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(K, T_cam_velo)`` from an object ``calib/*.txt`` dict.

    ``[I | K⁻¹·P[:, 3]] · R0_rect · Tr_velo_to_cam`` (R0_rect and Tr padded to 4×4).
    """
    P = calib[f"P{camera}"]
    R0 = calib.get("R0_rect", calib.get("R_rect"))
    tr = calib.get("Tr_velo_to_cam", calib.get("Tr_velo_cam"))
    if R0 is None or tr is None:
        raise KeyError("calibration needs 'R0_rect' and 'Tr_velo_to_cam'")
    K, T_cam_rect = kitti_cam_from_projection(P)
    return K, (T_cam_rect @ _to4x4(np.asarray(R0).reshape(3, 3))
               @ _to4x4(np.asarray(tr).reshape(3, 4)))


def read_velodyne_bin(path) -> np.ndarray:
    """Read a KITTI velodyne scan: float32 ``x, y, z, reflectance`` → N×4 float32."""
    path = Path(path)
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 4:
        raise ValueError(f"{path}: size {raw.size * 4} bytes is not a multiple of 16 "
                         "(float32 x, y, z, reflectance); file truncated?")
    return raw.reshape(-1, 4)


def _read_rgb(path) -> np.ndarray:
    from .preprocessing import read_image_rgb
    return read_image_rgb(path)


class _IndexedFrames:
    """Shared sequence behaviour: ``len``, integer (also negative) indexing, iteration."""

    frame_ids: list[str]

    def __len__(self) -> int:
        return len(self.frame_ids)

    def _index(self, idx) -> int:
        if isinstance(idx, str):
            try:
                return self.frame_ids.index(idx)
            except ValueError:
                raise KeyError(f"no frame {idx!r}") from None
        i = int(idx)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"frame index {idx} out of range for {len(self)} frames")
        return i

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]


class KittiOdometry(_IndexedFrames):
    """One KITTI odometry sequence.

    Args:
        root: the odometry ``dataset`` folder (holding ``sequences/``), the ``sequences`` folder
            itself, or the sequence folder (holding ``calib.txt``).
        sequence: sequence number (``13`` or ``"13"``); ignored when ``root`` is the sequence
            folder.
        camera: 2 (left colour, default) or 3 (right colour).

    ``frame_ids`` are the file stems (``"000000"``...) present in both the image and velodyne
    folders. ``meta`` holds ``dataset``, ``sequence``, ``index``, ``stamp`` (from ``times.txt``,
    seconds, when present) and ``P`` (the 3×4 projection).
    """

    def __init__(self, root, sequence=None, camera: int = 2):
        root = Path(root)
        if (root / "calib.txt").is_file():
            seq_dir = root
        else:
            if sequence is None:
                raise ValueError(f"{root}: no calib.txt here; pass the sequence number")
            name = f"{int(sequence):02d}" if str(sequence).isdigit() else str(sequence)
            seq_dir = next((d for d in (root / "sequences" / name, root / name) if d.is_dir()),
                           None)
            if seq_dir is None:
                raise FileNotFoundError(f"{root}: no sequence folder {name!r} "
                                        f"(looked in {root / 'sequences'} and {root})")
        self.seq_dir = seq_dir
        self.sequence = seq_dir.name
        self.camera = int(camera)
        self.calib = parse_kitti_calib(seq_dir / "calib.txt")
        self.K, self.T_gt = kitti_odometry_extrinsic(self.calib, self.camera)
        self.image_dir = seq_dir / f"image_{self.camera}"
        self.velo_dir = seq_dir / "velodyne"
        for d in (self.image_dir, self.velo_dir):
            if not d.is_dir():
                raise FileNotFoundError(f"{seq_dir}: missing folder {d.name}/")
        images = {p.stem: p for p in self.image_dir.glob("*.png")}
        velo = {p.stem: p for p in self.velo_dir.glob("*.bin")}
        self.frame_ids = sorted(set(images) & set(velo))
        self._images, self._velo = images, velo
        times = seq_dir / "times.txt"
        self._times = np.loadtxt(times, ndmin=1) if times.is_file() else None

    def __getitem__(self, idx) -> Frame:
        i = self._index(idx)
        fid = self.frame_ids[i]
        meta = {"dataset": "kitti_odometry", "sequence": self.sequence, "index": fid,
                "P": self.calib[f"P{self.camera}"].copy(), "camera": f"image_{self.camera}"}
        if self._times is not None and fid.isdigit() and int(fid) < len(self._times):
            meta["stamp"] = float(self._times[int(fid)])
        return Frame(image=_read_rgb(self._images[fid]), points=read_velodyne_bin(self._velo[fid]),
                     K=self.K.copy(), D=np.zeros(0), T_gt=self.T_gt.copy(),
                     frame_id=f"kitti_odometry/{self.sequence}/{fid}", distortion_model="",
                     meta=meta)


class KittiObject(_IndexedFrames):
    """KITTI object benchmark frames (``<root>/{calib,image_2,velodyne}``; e.g. ``training/``).

    Every frame has its own ``calib/<id>.txt`` (recordings of different days differ).
    ``frame_ids`` are the stems present in ``calib``, ``image_N`` and ``velodyne``.
    """

    def __init__(self, root, camera: int = 2):
        root = Path(root)
        self.root = root
        self.camera = int(camera)
        self.calib_dir = root / "calib"
        self.image_dir = root / f"image_{self.camera}"
        self.velo_dir = root / "velodyne"
        for d in (self.calib_dir, self.image_dir, self.velo_dir):
            if not d.is_dir():
                raise FileNotFoundError(f"{root}: missing folder {d.name}/ (KITTI object layout)")
        calib = {p.stem for p in self.calib_dir.glob("*.txt")}
        images = {p.stem: p for p in self.image_dir.glob("*.png")}
        velo = {p.stem for p in self.velo_dir.glob("*.bin")}
        self.frame_ids = sorted(calib & set(images) & velo)
        self._images = images

    def calibration(self, idx) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """``(K, T_gt, raw calib dict)`` of one frame, without reading image or scan."""
        fid = self.frame_ids[self._index(idx)]
        calib = parse_kitti_calib(self.calib_dir / f"{fid}.txt")
        K, T = kitti_object_extrinsic(calib, self.camera)
        return K, T, calib

    def __getitem__(self, idx) -> Frame:
        i = self._index(idx)
        fid = self.frame_ids[i]
        K, T, calib = self.calibration(i)
        meta = {"dataset": "kitti_object", "index": fid, "P": calib[f"P{self.camera}"].copy(),
                "camera": f"image_{self.camera}"}
        return Frame(image=_read_rgb(self._images[fid]),
                     points=read_velodyne_bin(self.velo_dir / f"{fid}.bin"),
                     K=K, D=np.zeros(0), T_gt=T, frame_id=f"kitti_object/{fid}",
                     distortion_model="", meta=meta)
