"""Drives: sequences of frames taken with ONE rig, for evaluating multi-frame calibration.

* :func:`synthetic_drive` — ``frames`` synthetic street scenes seen through one rig: the
  nominal mount moved by a given offset (``rig_offset = (metres, degrees)`` in random
  directions) plus the usual per-rig jitter. Scenes are drawn from seeds disjoint from the
  training seeds (below 2**32) and from the per-frame evaluation seeds.
* :func:`spread_indices` — ``n`` frame indices spread over a real sequence, a different set
  for each random generator state (for several starts on one recorded drive).

Frames are produced lazily: a drive of 20 full-resolution synthetic frames takes ~15 s to
render.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable, Iterator, Sequence

import numpy as np

from .frame import Frame

__all__ = ["Drive", "DRIVE_SEED_OFFSET", "synthetic_drive", "spread_indices", "sequence_drive"]

#: Scene seeds of synthetic drives: offset + drive_seed·1000 + frame (disjoint from training
#: seeds, < 2**32, and from ``evaluate.EVAL_SEED_OFFSET`` + seed·100000 + i for seeds < 2**20).
DRIVE_SEED_OFFSET = 3 << 40


@dataclass
class Drive:
    """Frames of one rig, in order.

    Attributes:
        name: identifies the drive (``synthetic/drive=7``, ``kitti_odometry/00[3, 9, ...]``).
        T_gt: 4×4 ``T_cl`` of the rig (every frame's ``T_gt``), or None when unknown.
        T_nominal: the nominal extrinsic of the data's training distribution (synthetic: the
            nominal mount), or None: the "answer the training rig" baseline.
        period_s: time between frames (stamps are ``i·period_s``).
        load: ``load(i) -> Frame`` for ``i`` in ``range(len(self))``.
        previous: ``previous(i, back=1) -> Frame | None``: the recording's frame ``back``
            frames (sweeps) before frame ``i`` when it is not a frame of the drive (what a
            motion compensation registers frame ``i``'s scan onto, or accumulates), or None
            when there is none; None: not known.
    """

    name: str
    T_gt: np.ndarray | None
    T_nominal: np.ndarray | None
    length: int
    load: Callable[[int], Frame] = field(repr=False)
    period_s: float = 0.1
    previous: Callable[[int], Frame | None] | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return self.length

    def __iter__(self) -> Iterator[Frame]:
        for i in range(self.length):
            yield self.load(i)

    def stamp_ns(self, i: int) -> int:
        return int(round(i * self.period_s * 1e9))


def synthetic_drive(seed: int, frames: int, config=None,
                    rig_offset: tuple[float, float] = (0.0, 0.0), street: bool = False) -> Drive:
    """Make a synthetic drive: ``frames`` scenes, one rig.

    ``rig_offset`` = metres, degrees away from the nominal mount in random directions, plus the
    config's jitter; see ``synthetic.rig_extrinsic``. ``street``: the frames are one street
    driven through every ``period_s`` (0.1 s) at the config's speed and yaw rate
    (``synthetic.sweep.street_poses``; consecutive scans overlap, as a real drive's do) instead
    of a new street each. ``previous(i)`` is the sweep just before frame ``i`` (what a motion
    compensation registers onto): a street drive's lead-in before its first frame, else the
    sweep before each frame in its own street. Same arguments → the same drive.
    """
    from .synthetic import SyntheticConfig, SyntheticWorld, nominal_extrinsic, rig_extrinsic
    from .synthetic.sweep import DrivePose, planar_motion, street_poses

    if frames < 1:
        raise ValueError(f"synthetic_drive: needs frames >= 1, got {frames}")
    cfg = config if config is not None else SyntheticConfig()
    rng = np.random.default_rng([int(seed), 0xD121E])
    T_rig = rig_extrinsic(rng, cfg, float(rig_offset[0]), float(rig_offset[1]))
    world = SyntheticWorld(cfg)
    base = DRIVE_SEED_OFFSET + int(seed) * 1000
    period_s = 0.1
    poses = (street_poses(frames, period_s, cfg.ego_speed_mps, cfg.ego_yaw_rate_rps)
             if street else None)

    def load(i: int) -> Frame:
        if not 0 <= i < frames:
            raise IndexError(i)
        if poses is not None:
            return world.frame(base, T_rig, poses[i])
        return world.frame(base + i, T_rig)

    scans_only = SyntheticWorld(dataclasses.replace(cfg, render_image=False))

    def previous(i: int, back: int = 1) -> Frame | None:
        # the sweep ``back`` periods before frame i (its scan only): for a street drive only
        # before its first frame (the others are frames of the drive); for a drive of separate
        # streets, in frame i's own street
        v, w = cfg.ego_speed_mps, cfg.ego_yaw_rate_rps
        if poses is not None:
            j = i - back
            if j >= 0:
                return None
            x, y, yaw = planar_motion(v, w, (j - (frames - 1) / 2.0) * period_s)
            lead = DrivePose(j, float(x), float(y), float(yaw), poses[0].reach_m,
                             poses[0].bulge_m)
            return scans_only.frame(base, T_rig, lead)
        x, y, yaw = planar_motion(v, w, -back * period_s)
        return scans_only.frame(base + i, T_rig,
                                DrivePose(-back, float(x), float(y), float(yaw)))

    return Drive(name=f"synthetic/{'street' if street else 'drive'}={seed}", T_gt=T_rig.copy(),
                 T_nominal=nominal_extrinsic(cfg.cam_offset_m), length=int(frames), load=load,
                 period_s=period_s, previous=previous)


def spread_indices(total: int, n: int, rng: np.random.Generator) -> list[int]:
    """Draw ``min(n, total)`` sorted indices of ``range(total)`` spread over it.

    One drawn uniformly from each of ``n`` equal strata (all indices when ``n >= total``).
    """
    if total < 1 or n < 1:
        raise ValueError(f"spread_indices: needs total >= 1 and n >= 1, got {total}, {n}")
    if n >= total:
        return list(range(total))
    edges = np.linspace(0, total, n + 1)
    out = []
    for a, b in zip(edges[:-1], edges[1:]):
        lo, hi = int(np.ceil(a)), max(int(np.ceil(b)), int(np.ceil(a)) + 1)
        out.append(int(rng.integers(lo, min(hi, total))))
    return sorted(set(out))


def sequence_drive(dataset: Sequence[Frame], indices: Sequence[int], name: str = "",
                   T_nominal: np.ndarray | None = None, period_s: float = 0.1,
                   consecutive: bool = False) -> Drive:
    """Make a drive of some frames (``indices``, in order) of an indexable data set of one rig.

    ``consecutive``: the data set's frames follow each other every ``period_s`` (a recorded
    sequence), so the drive's ``previous(k, back)`` is frame ``indices[k] − back``.
    """
    idx = [int(i) for i in indices]
    if not idx:
        raise ValueError("sequence_drive: no frame indices")
    first = dataset[idx[0]]
    cache = {idx[0]: first}

    def load(k: int) -> Frame:
        i = idx[k]
        return cache.pop(i) if i in cache else dataset[i]

    def previous(k: int, back: int = 1) -> Frame | None:
        i = idx[k] - back
        return dataset[i] if i >= 0 and i not in idx[:k] else None

    return Drive(name=name or f"{first.frame_id.rsplit('/', 1)[0]}{idx}",
                 T_gt=None if first.T_gt is None else np.asarray(first.T_gt).copy(),
                 T_nominal=T_nominal, length=len(idx), load=load, period_s=period_s,
                 previous=previous if consecutive else None)
