"""Loaders for the two OpenCalib (PJLab SensorsCalibration) sample layouts.

* ``auto_calib`` folder: ``calib.txt`` with lines ``K: 9 numbers``, ``D: k1 k2 p1 p2 [k3]`` and
  ``T: 12 numbers`` (LiDAR → camera, 3×4 row-major), an image (``*.jpg``/``*.png``) and a
  ``*.pcd`` cloud.
* ``manual_calib`` folder: ``*-intrinsic.json`` (``param.cam_K.data`` 3×3,
  ``param.cam_dist.data``, ``param.img_dist_w/h``), ``*-extrinsic.json``
  (``param.sensor_calib.data`` 4×4 LiDAR → camera), an image and a ``*.pcd`` cloud.

The images are DISTORTED (OpenCV plumb-bob, i.e. radial-tangential): ``Frame.D`` holds the
coefficients padded to 5 (k1 k2 p1 p2 k3) and ``distortion_model`` is ``"plumb_bob"``; rectify
with :func:`projfusion_core.data.preprocessing.undistort_frame` before using a pinhole model.
When the image size disagrees with the size written in the JSON, the image wins and a warning
is recorded in ``meta["warnings"]``. Intensities (0–255 in these files) are scaled to [0, 1].
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .frame import Frame
from .pcd import load_pcd_xyzi

__all__ = ["parse_opencalib_txt", "load_opencalib_frame", "detect_opencalib_layout", "OpenCalib"]

_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp")


def parse_opencalib_txt(path) -> dict[str, np.ndarray]:
    """Parse an auto-calib ``calib.txt``: ``{"K": 3×3, "D": (4|5|8,), "T": 4×4}``."""
    path = Path(path)
    vals: dict[str, list[float]] = {}
    for line in path.read_text().splitlines():
        if ":" not in line:
            continue
        key, _, rest = line.partition(":")
        try:
            vals[key.strip()] = [float(v) for v in rest.replace(",", " ").split()]
        except ValueError:
            raise ValueError(f"{path}: line {key.strip()!r} has a non-numeric value") from None
    for key, n in (("K", (9,)), ("D", (4, 5, 8)), ("T", (12, 16))):
        if key not in vals:
            raise ValueError(f"{path}: no '{key}:' line")
        if len(vals[key]) not in n:
            raise ValueError(f"{path}: '{key}:' has {len(vals[key])} numbers, expected {n}")
    T = np.eye(4)
    T[: len(vals["T"]) // 4] = np.asarray(vals["T"]).reshape(-1, 4)
    return {"K": np.asarray(vals["K"]).reshape(3, 3), "D": np.asarray(vals["D"]), "T": T}


def _json_param(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if len(doc) != 1 or not isinstance(next(iter(doc.values())), dict):
        raise ValueError(f"{path}: expected one top-level sensor entry")
    entry = next(iter(doc.values()))
    if "param" not in entry:
        raise ValueError(f"{path}: sensor entry has no 'param'")
    return entry["param"]


def _matrix(param: dict, key: str, path: Path) -> np.ndarray:
    try:
        m = param[key]
        return np.asarray(m["data"], dtype=np.float64).reshape(int(m["rows"]), int(m["cols"]))
    except (KeyError, ValueError, TypeError) as exc:
        raise ValueError(f"{path}: bad or missing matrix {key!r} ({exc})") from None


def _pad_plumb_bob(D: np.ndarray) -> np.ndarray:
    D = np.asarray(D, dtype=np.float64).ravel()
    if D.size < 5:
        D = np.concatenate([D, np.zeros(5 - D.size)])
    return D


def _one(folder: Path, patterns, what: str) -> Path:
    found = sorted({p for pat in patterns for p in folder.glob(pat)})
    if not found:
        raise FileNotFoundError(f"{folder}: no {what} ({', '.join(patterns)})")
    if len(found) > 1:
        # prefer a file named like the folder's calibration files, else the first one
        pref = [p for p in found if p.stem in ("calib", "0")]
        return pref[0] if pref else found[0]
    return found[0]


def detect_opencalib_layout(folder) -> str | None:
    """``"auto_calib"``, ``"manual_calib"`` or None for a folder."""
    folder = Path(folder)
    if not folder.is_dir() or not any(folder.glob("*.pcd")):
        return None
    if any(folder.glob("*-intrinsic.json")) and any(folder.glob("*-extrinsic.json")):
        return "manual_calib"
    txt = folder / "calib.txt"
    if txt.is_file() and "T:" in txt.read_text(errors="replace"):
        return "auto_calib"
    return None


def load_opencalib_frame(folder) -> Frame:
    """Load the one frame of an OpenCalib sample folder (either layout)."""
    from .preprocessing import read_image_rgb

    folder = Path(folder)
    layout = detect_opencalib_layout(folder)
    if layout is None:
        raise FileNotFoundError(f"{folder}: not an OpenCalib sample folder (need a *.pcd and "
                                "calib.txt or *-intrinsic.json + *-extrinsic.json)")
    image_path = _one(folder, [f"*{e}" for e in _IMAGE_EXTS], "image")
    pcd_path = _one(folder, ["*.pcd"], "point cloud")
    image = read_image_rgb(image_path)
    H, W = image.shape[:2]
    warnings: list[str] = []
    meta: dict = {"dataset": "opencalib", "layout": layout, "image_path": str(image_path),
                  "pcd_path": str(pcd_path)}
    if layout == "auto_calib":
        c = parse_opencalib_txt(folder / "calib.txt")
        K, D, T = c["K"], c["D"], c["T"]
    else:
        ipath = _one(folder, ["*-intrinsic.json"], "intrinsic JSON")
        epath = _one(folder, ["*-extrinsic.json"], "extrinsic JSON")
        ip = _json_param(ipath)
        K = _matrix(ip, "cam_K", ipath)
        D = _matrix(ip, "cam_dist", ipath).ravel() if "cam_dist" in ip else np.zeros(5)
        T = _matrix(_json_param(epath), "sensor_calib", epath)
        if T.shape == (3, 4):
            T = np.vstack([T, [0, 0, 0, 1]])
        jw, jh = ip.get("img_dist_w"), ip.get("img_dist_h")
        meta["json_image_size"] = (jw, jh)
        if (jw is not None and int(jw) != W) or (jh is not None and int(jh) != H):
            warnings.append(f"{ipath.name} says the image is {jw}×{jh} but {image_path.name} is "
                            f"{W}×{H}; using the image's size and the JSON's K unchanged")
        meta["intrinsic_path"], meta["extrinsic_path"] = str(ipath), str(epath)
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise ValueError(f"{folder}: K must be 3×3 and the extrinsic 4×4, got {K.shape}, {T.shape}")
    meta["warnings"] = warnings
    return Frame(image=image, points=load_pcd_xyzi(pcd_path), K=K.astype(np.float64),
                 D=_pad_plumb_bob(D), T_gt=T.astype(np.float64),
                 frame_id=f"opencalib/{folder.name}", distortion_model="plumb_bob", meta=meta)


class OpenCalib:
    """Every OpenCalib sample folder under ``root`` (``root`` itself or its sub-folders)."""

    def __init__(self, root):
        self.root = Path(root)
        if detect_opencalib_layout(self.root):
            folders = [self.root]
        else:
            folders = sorted(d for d in self.root.iterdir() if detect_opencalib_layout(d)) \
                if self.root.is_dir() else []
        if not folders:
            raise FileNotFoundError(f"{self.root}: no OpenCalib sample folders found")
        self.folders = folders
        self.frame_ids = [f"opencalib/{d.name}" for d in folders]

    def __len__(self) -> int:
        return len(self.folders)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, idx) -> Frame:
        if isinstance(idx, str):
            idx = self.frame_ids.index(idx) if idx in self.frame_ids else \
                [d.name for d in self.folders].index(idx)
        i = int(idx)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"frame index {idx} out of range for {len(self)} frames")
        return load_opencalib_frame(self.folders[i])
