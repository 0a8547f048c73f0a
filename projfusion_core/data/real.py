"""Find and open real camera + LiDAR data sets by name or by folder layout.

``load_real_frames(root)`` walks a folder (like ``shared/data`` or ``shared/data/real``) and loads
every frame it recognises: KITTI object folders (``calib/ image_2/ velodyne/``), KITTI odometry
sequences (``calib.txt image_2/ velodyne/``), nuScenes sample folders (``calib.json``) and
OpenCalib sample folders. ``open_dataset(name, root, **kw)`` opens one data set by name.
"""
from __future__ import annotations

from pathlib import Path

from .frame import Frame
from .kitti import KittiObject, KittiOdometry
from .nuscenes import NuScenesDevkit, NuScenesSample
from .opencalib import detect_opencalib_layout, OpenCalib

__all__ = ["DATASETS", "SEQUENCE_KINDS", "open_dataset", "find_real_datasets", "load_real_frames",
           "rig_key", "frame_rig"]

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


#: layouts of a drive (many frames of one rig): left out of a search unless asked for
SEQUENCE_KINDS = ("kitti_odometry",)


def find_real_datasets(root, max_depth: int = 4,
                       sequences: bool | None = None) -> list[tuple[str, Path]]:
    """``[(kind, folder)]`` of every recognised data-set folder under ``root`` (sorted).

    Every sub-folder is searched (``shared/data``: ``real/`` and ``rigs/``; folders without
    frames, like ``projfusion_protocol/``, give nothing). Recognised folders are not searched
    further. Sequence layouts (``SEQUENCE_KINDS``: a KITTI odometry drive, e.g.
    ``sequences/kitti_raw_2011_09_26``, 39 frames of one rig that would dominate a
    single-view run) are left out unless ``sequences`` is True; with ``None`` (default) only
    when ``root`` is itself the sequence folder.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such folder")
    found: list[tuple[str, Path]] = []

    def walk(d: Path, depth: int):
        kind = _kind(d)
        if kind is not None:
            if kind not in SEQUENCE_KINDS or sequences or (sequences is None and d == root):
                found.append((kind, d))
            return
        if depth >= max_depth:
            return
        try:
            subs = sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith("."))
        except OSError:         # an unreadable folder holds no data set we can load
            return
        for sub in subs:
            walk(sub, depth + 1)

    walk(root, 0)
    return found


def rig_key(folder, root) -> str:
    """Name a data-set folder by its path relative to the searched ``root``.

    ``rigs/dgp_ddad_scene_01`` for ``root`` = ``shared/data``; the folder's own name when it is
    ``root`` itself, so a single data-set folder gives the same ids as its parent would.
    """
    folder, root = Path(folder), Path(root)
    return folder.name if folder == root else folder.relative_to(root).as_posix()


def frame_rig(frame: Frame) -> str:
    """Return a frame's data-set folder, e.g. ``rigs/dgp_ddad_scene_01``.

    ``meta["rig"]`` (set by :func:`load_real_frames`), else the frame id without its last part.
    """
    meta = frame.meta if isinstance(frame.meta, dict) else {}
    return str(meta.get("rig") or str(frame.frame_id).rsplit("/", 1)[0])


def _frame_part(kind: str, frame: Frame) -> str:
    """Return the frame's name in its data-set folder: the KITTI index or the nuScenes camera."""
    if kind == "nuscenes":
        return str(frame.meta["camera"])
    return str(frame.meta["index"])


def load_real_frames(root, nuscenes_cameras=None, kinds=None,
                     sequences: bool | None = None) -> list[Frame]:
    """Load every real frame under ``root`` (see :func:`find_real_datasets`).

    A frame's id is its data-set folder's :func:`rig_key` plus the frame:
    ``rigs/dgp_ddad_scene_01/000000``, ``real/nuscenes_sample/CAM_FRONT`` (``root`` =
    ``shared/data``) or ``kitti_object/000001`` (``root`` = ``shared/data/real``), and
    ``meta["rig"]`` holds the folder's key. The OpenCalib sample folders of one parent are one
    data-set folder (``real/opencalib/auto_calib_1``; a sample folder given as ``root`` is
    named alone). ``nuscenes_cameras``: the nuScenes cameras to include (default: all in
    ``calib.json``). ``kinds``: restrict to some of ``DATASETS`` (naming ``kitti_odometry``
    asks for sequence folders too). ``sequences``: as in :func:`find_real_datasets`. For
    ``shared/data/real`` this is 3 KITTI object frames, 6 nuScenes cameras and 2 OpenCalib
    frames, in that (sorted-folder) order; ``shared/data`` adds 3 + 3 frames of ``rigs/``.
    """
    root = Path(root)
    if sequences is None and kinds is not None and any(k in SEQUENCE_KINDS for k in kinds):
        sequences = True
    frames: list[Frame] = []
    for kind, folder in find_real_datasets(root, sequences=sequences):
        if kinds is not None and kind not in kinds:
            continue
        if kind == "nuscenes":
            ds = NuScenesSample(folder, camera=nuscenes_cameras if nuscenes_cameras else "all")
        elif kind == "kitti_odometry":
            ds = KittiOdometry(folder)
        else:
            ds = open_dataset(kind, folder)
        for i in range(len(ds)):
            f = ds[i]
            if kind == "opencalib":
                key = rig_key(folder.parent, root) if folder != root else folder.name
                fid = f"{key}/{folder.name}" if folder != root else key
            else:
                key = rig_key(folder, root)
                fid = f"{key}/{_frame_part(kind, f)}"
            f.frame_id = fid
            f.meta["rig"] = key
            frames.append(f)
    return frames
