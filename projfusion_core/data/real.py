"""Find and open real camera + LiDAR data sets by name or by folder layout.

``load_real_frames(root)`` walks a ``real/`` folder (like ``shared/data/real``) and loads every
frame it recognises: KITTI object folders (``calib/ image_2/ velodyne/``), KITTI odometry
sequences (``calib.txt image_2/ velodyne/``), nuScenes sample folders (``calib.json``) and
OpenCalib sample folders. ``open_dataset(name, root, **kw)`` opens one data set by name.
"""
from __future__ import annotations

from pathlib import Path

from .frame import Frame
from .kitti import KittiObject, KittiOdometry
from .nuscenes import NuScenesDevkit, NuScenesSample
from .opencalib import detect_opencalib_layout, OpenCalib

__all__ = ["DATASETS", "open_dataset", "find_real_datasets", "load_real_frames"]

DATASETS = ("kitti_odometry", "kitti_object", "nuscenes", "opencalib")


def open_dataset(name: str, root, **kw):
    """Open a data set: an indexable (``len``, ``[i] -> Frame``, ``frame_ids``) of frames.

    * ``"kitti_odometry"``: :class:`KittiOdometry` (``sequence=``, ``camera=``);
    * ``"kitti_object"``: :class:`KittiObject` (``camera=``);
    * ``"nuscenes"``: :class:`NuScenesSample` when ``root`` holds ``calib.json`` (``camera=``),
      else :class:`NuScenesDevkit` (``version=``, ``camera=``, ``scenes=``; needs the devkit);
    * ``"opencalib"``: :class:`OpenCalib` (``root`` = a sample folder or a folder of them).
    """
    key = name.lower().replace("-", "_")
    root = Path(root)
    if key == "kitti_odometry":
        return KittiOdometry(root, **kw)
    if key == "kitti_object":
        return KittiObject(root, **kw)
    if key in ("nuscenes", "nuscenes_sample", "nuscenes_devkit"):
        if key != "nuscenes_devkit" and (root / "calib.json").is_file():
            return NuScenesSample(root, **kw)
        return NuScenesDevkit(root, **kw)
    if key == "opencalib":
        return OpenCalib(root, **kw)
    raise ValueError(f"unknown data set {name!r}; known: {', '.join(DATASETS)}")


def _kind(d: Path) -> str | None:
    if (d / "velodyne").is_dir() and (d / "image_2").is_dir():
        if (d / "calib").is_dir():
            return "kitti_object"
        if (d / "calib.txt").is_file():
            return "kitti_odometry"
    if (d / "calib.json").is_file():
        return "nuscenes"
    if detect_opencalib_layout(d):
        return "opencalib"
    return None


def find_real_datasets(root, max_depth: int = 4) -> list[tuple[str, Path]]:
    """``[(kind, folder)]`` of every recognised data-set folder under ``root`` (sorted).

    If ``root`` has a ``real/`` sub-folder, that is searched instead. Recognised folders are not
    searched further.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such folder")
    if _kind(root) is None and (root / "real").is_dir():
        root = root / "real"
    found: list[tuple[str, Path]] = []

    def walk(d: Path, depth: int):
        kind = _kind(d)
        if kind is not None:
            found.append((kind, d))
            return
        if depth >= max_depth:
            return
        for sub in sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith(".")):
            walk(sub, depth + 1)

    walk(root, 0)
    return found


def load_real_frames(root, nuscenes_cameras=None, kinds=None) -> list[Frame]:
    """Load every real frame under a ``real/`` folder.

    ``nuscenes_cameras``: the nuScenes cameras to include (default: all in ``calib.json``).
    ``kinds``: restrict to some of ``DATASETS``. For ``shared/data/real`` this is 3 KITTI object
    frames, 6 nuScenes cameras and 2 OpenCalib frames, in that (sorted-folder) order.
    """
    frames: list[Frame] = []
    for kind, folder in find_real_datasets(root):
        if kinds is not None and kind not in kinds:
            continue
        if kind == "nuscenes":
            ds = NuScenesSample(folder, camera=nuscenes_cameras if nuscenes_cameras else "all")
        elif kind == "kitti_odometry":
            ds = KittiOdometry(folder)
        else:
            ds = open_dataset(kind, folder)
        frames.extend(ds[i] for i in range(len(ds)))
    return frames
