"""``results.csv``: its columns, the row of a frame, and the writer that flushes every row."""
from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from ..params import pose_values

POSE_FIELDS = ("x", "y", "z", "qx", "qy", "qz", "qw")
ERROR_FIELDS = ("rot_err_deg", "trans_err_cm")

RESULTS_COLUMNS = (
    ["bag", "frame", "image_stamp_ns", "points_stamp_ns", "dt_ms", "camera_frame", "lidar_frame"]
    + [f"init_{f}" for f in POSE_FIELDS] + [f"est_{f}" for f in POSE_FIELDS]
    + ["confidence", "accepted", "reason", "latency_ms"]
    + [f"gt_{f}" for f in POSE_FIELDS]
    + [f"init_{f}" for f in ERROR_FIELDS] + [f"est_{f}" for f in ERROR_FIELDS]
    + ["est_L1", "est_L2"] + [f"accepted_{f}" for f in ERROR_FIELDS]
    + ["fusion_reason", "changed"] + [f"accepted_{f}" for f in POSE_FIELDS]
    + ["camera_model", "rectified"]
)


def _pose(T: np.ndarray | None) -> list:
    return [""] * 7 if T is None else pose_values(T)


def results_row(bag: str, index: int, pair: Any, est: Any, latency: float | None,
                T_gt: np.ndarray | None, init_err: dict | None, est_err: dict | None,
                acc_err: dict | None, T_acc: np.ndarray) -> list:
    """Return the row of frame ``index`` (:data:`RESULTS_COLUMNS`).

    ``pair``: the synchronised image/cloud pair, ``est``: the pipeline's estimate, ``*_err``:
    the ``calibration_errors`` of the initial, estimated and accepted extrinsics (None without
    ground truth), ``T_acc``: the accepted extrinsic in effect after the frame. The last two
    columns: the CameraInfo's distortion model and whether the image was undistorted with it
    (1) before the network saw it.
    """
    def err(e, key):
        return "" if e is None else float(e[key][0])

    return ([bag, index, int(pair.image_stamp_ns), int(pair.points_stamp_ns),
             (pair.points_stamp_ns - pair.image_stamp_ns) * 1e-6, est.camera_frame,
             est.lidar_frame]
            + _pose(est.T_init) + _pose(est.T_raw)
            + ["" if est.confidence is None else float(est.confidence), int(bool(est.accepted)),
               est.reason, "" if latency is None else float(latency)]
            + _pose(T_gt)
            + [err(init_err, "rot_rmse_deg"), err(init_err, "trans_rmse_cm"),
               err(est_err, "rot_rmse_deg"), err(est_err, "trans_rmse_cm"),
               "" if est_err is None else int(bool(est_err["L1"][0])),
               "" if est_err is None else int(bool(est_err["L2"][0])),
               err(acc_err, "rot_rmse_deg"), err(acc_err, "trans_rmse_cm"),
               est.fusion_reason, int(bool(est.changed))]
            + _pose(T_acc)
            + [est.camera_model, int(bool(est.rectified))])


class ResultsCsv:
    """``results.csv`` written as it goes: the header, then every row flushed."""

    def __init__(self, path: Path) -> None:
        self._csv = open(path, "w", newline="")
        self._writer = csv.writer(self._csv)
        self._writer.writerow(RESULTS_COLUMNS)
        self._csv.flush()

    def write_row(self, row: list) -> None:
        self._writer.writerow(["" if v is None else v for v in row])
        self._csv.flush()

    def close(self) -> None:
        self._csv.close()
