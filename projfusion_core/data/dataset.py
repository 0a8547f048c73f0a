"""Training / evaluation samples: a frame, a perturbed initial extrinsic and the target update.

A sample is what one single-step training example needs: the model-size image, the model's
number of points (chosen with the INITIAL extrinsic's widened frustum, never the ground truth),
the scaled K, ``T_init = G · T_gt`` and the target ``ξ* = log(T_gt · T_init⁻¹)`` so that
``exp(ξ*) · T_init = T_gt``.
"""
from __future__ import annotations

from dataclasses import dataclass
import hashlib
import os
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from .frame import Frame
from .perturbation import perturb, sample_perturbation
from .preprocessing import crop_to_frustum, resize_image, sample_points, scale_K
from .rigs import move_lidar_frame, random_rigid_motion
from ..config import ModelConfig
from ..geometry import se3_log_np


@dataclass
class PreparedFrame:
    """A frame reduced to the model's input size (image at the model size, K scaled)."""

    image: np.ndarray        # h×w×3 uint8
    points: np.ndarray       # N×3 float32, metres, LiDAR frame (all finite points)
    K: np.ndarray            # 3×3 of ``image``
    T_gt: np.ndarray         # 4×4
    full_size: tuple[int, int]  # (width, height) of the original image
    K_full: np.ndarray       # 3×3 of the original image
    frame_id: str = ""


def prepare_frame(frame: Frame, config: ModelConfig, forward_only: bool = True) -> PreparedFrame:
    """Resize the image to the model size (K scaled); keep the finite xyz of the cloud."""
    h, w = config.image_size
    image, sx, sy = resize_image(frame.image, (w, h))
    xyz = np.asarray(frame.points[:, :3], dtype=np.float32)
    xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
    if forward_only:
        # The reference's filter (range > 0.1 m, x > 0): the LiDAR's forward half-space, a fact of
        # the rig, not of the ground truth. The widened frustum of any T_init within the paper's
        # ranges lies inside it, so the later crop is unchanged; it halves the work per sample.
        xyz = xyz[(xyz[:, 0] > 0) & (np.einsum("ij,ij->i", xyz, xyz) > 0.01)]
    return PreparedFrame(image=image, points=xyz, K=scale_K(frame.K, sx, sy),
                         T_gt=np.asarray(frame.T_gt, dtype=np.float64),
                         full_size=(frame.width, frame.height), K_full=np.asarray(frame.K),
                         frame_id=frame.frame_id)


def select_model_points(xyz: np.ndarray, T_init: np.ndarray, K: np.ndarray, size: tuple[int, int],
                        config: ModelConfig, rng: np.random.Generator) -> np.ndarray:
    """Select the model's points from finite xyz (metres).

    With more than needed, those in the INITIAL extrinsic's frustum widened by
    ``config.crop_widen`` (image ``size`` = (width, height) of ``K``) when enough remain; then
    exactly ``num_points`` (a cloud of that size is kept as given).
    """
    n = config.point_encoder.num_points
    if len(xyz) > n and config.crop_widen > 0:
        cropped = crop_to_frustum(xyz, T_init, K, size[0], size[1], widen=config.crop_widen)
        if len(cropped) >= config.point_encoder.num_groups * 4:
            xyz = cropped
    return sample_points(xyz, n, rng) if len(xyz) != n else xyz


def choose_points(prepared: PreparedFrame, T_init: np.ndarray, config: ModelConfig,
                  rng: np.random.Generator) -> np.ndarray:
    """Make the Calibrator's point choice for a prepared frame (see ``select_model_points``)."""
    return select_model_points(prepared.points, T_init, prepared.K_full, prepared.full_size,
                               config, rng)


def sample_seed(*parts: int | str) -> int:
    """Return a stable 63-bit seed from its parts (process- and platform-independent)."""
    digest = hashlib.sha256("/".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


class PerturbedSamples(torch.utils.data.Dataset):
    """Samples over ``frames`` with on-the-fly perturbations of the paper's protocol.

    Args:
        frames: prepared frames (a list, or anything indexable).
        config: the model config (image size, point count, crop).
        max_rot_deg, max_trans_m: the perturbation range (e.g. 10°, 0.5 m).
        length: number of items per epoch (frames are cycled).
        seed: base seed; item i of epoch e always gets the same perturbations and points.
        perturbations: extrinsic hypotheses per item. With more than one, an item holds one frame
            and ``perturbations`` initial extrinsics (``T_init`` (P, 4, 4), ``target`` (P, 6)),
            its points chosen with the first one — as ``Calibrator.calibrate_hypotheses`` does —
            so that the encoders run once for all of them.
        small_range: ``(max_rot_deg, max_trans_m)`` of a narrower range, or ``None``.
        small_count: how many of the ``perturbations`` (the last ones) are drawn from
            ``small_range`` — residuals like those the 2nd and 3rd refinement steps see.
        lidar_motion: ``(max_deg, max_m)``: each item's LiDAR frame is moved by a random rigid
            motion of up to that angle and distance (``rigs.random_rigid_motion``), its points
            and extrinsics with it (``rigs.move_lidar_frame``): the camera-frame geometry and
            the target are unchanged, ``T_gt`` differs per item. ``(0, 0)``: off.
    """

    def __init__(self, frames: Sequence[PreparedFrame], config: ModelConfig, max_rot_deg: float,
                 max_trans_m: float, length: int | None = None, seed: int = 0,
                 perturbations: int = 1, small_range: tuple[float, float] | None = None,
                 small_count: int = 0, lidar_motion: tuple[float, float] = (0.0, 0.0)) -> None:
        if small_count and small_range is None:
            raise ValueError("PerturbedSamples: small_count > 0 needs small_range "
                             "(max_rot_deg, max_trans_m)")
        if not 0 <= small_count < perturbations:
            raise ValueError(f"PerturbedSamples: small_count must be in [0, perturbations), got "
                             f"{small_count} of {perturbations} "
                             "(the first one sets the point crop)")
        if len(lidar_motion) != 2 or not all(v >= 0 for v in lidar_motion):
            raise ValueError(f"PerturbedSamples: lidar_motion must be (max_deg >= 0, max_m >= 0), "
                             f"got {lidar_motion}")
        self.small_range = small_range
        self.small_count = small_count
        self.lidar_motion = tuple(float(v) for v in lidar_motion)
        self.frames = frames
        self.config = config
        self.max_rot_deg = max_rot_deg
        self.max_trans_m = max_trans_m
        self.length = length or len(frames)
        self.seed = seed
        self.perturbations = perturbations
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng(sample_seed(self.seed, self.epoch, index))
        frame = self.frames[index % len(self.frames)]
        xi_g = sample_perturbation(rng, self.max_rot_deg, self.max_trans_m,
                                   self.perturbations - self.small_count)
        if self.small_count:
            xi_g = np.concatenate([xi_g, sample_perturbation(rng, *self.small_range,
                                                             self.small_count)])
        T_init = perturb(frame.T_gt, xi_g)                      # (P, 4, 4)
        points = choose_points(frame, T_init[0], self.config, rng)
        target = se3_log_np(frame.T_gt @ np.linalg.inv(T_init))  # (P, 6)
        T_gt = frame.T_gt
        if any(self.lidar_motion):   # drawn last: items without it are those of before
            M = random_rigid_motion(rng, *self.lidar_motion)
            points, T_init, T_gt = move_lidar_frame(M, points, T_init, T_gt)
        if self.perturbations == 1:
            T_init, target = T_init[0], target[0]
        return {"image": torch.from_numpy(np.ascontiguousarray(frame.image)),
                "points": torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)),
                "K": torch.from_numpy(frame.K.astype(np.float32)),
                "T_init": torch.from_numpy(T_init.astype(np.float32)),
                "T_gt": torch.from_numpy(T_gt.astype(np.float32)),
                "target": torch.from_numpy(target.astype(np.float32))}


def load_or_make_frames(seeds: Sequence[int], make: Callable[[int], Frame], config: ModelConfig,
                        cache_dir: str | Path | None = None, log: Callable[[str], None] = print
                        ) -> list[PreparedFrame]:
    """Load or make the prepared frames for ``seeds``.

    Generated with ``make(seed)`` and cached as .npz files.
    """
    out = []
    cache = Path(cache_dir) if cache_dir else None
    if cache:
        cache.mkdir(parents=True, exist_ok=True)
    for i, seed in enumerate(seeds):
        path = (cache / f"{config.image_size[0]}x{config.image_size[1]}_{seed}.npz" if cache
                else None)
        if path is not None and path.is_file():
            z = np.load(path)
            out.append(PreparedFrame(z["image"], z["points"], z["K"], z["T_gt"],
                                     tuple(int(v) for v in z["full_size"]), z["K_full"],
                                     str(z["frame_id"])))
            continue
        prepared = prepare_frame(make(seed), config)
        if path is not None:
            # one temporary name per process: DDP ranks (or parallel cache_scenes shards)
            # may write the same scene at once, and each replace must move a complete file
            tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
            np.savez(tmp, image=prepared.image, points=prepared.points, K=prepared.K,
                     T_gt=prepared.T_gt, full_size=np.array(prepared.full_size),
                     K_full=prepared.K_full, frame_id=prepared.frame_id)
            tmp.replace(path)
        out.append(prepared)
        if (i + 1) % 50 == 0:
            log(f"prepared {i + 1}/{len(seeds)} frames")
    return out
