"""Score sweeps: the alignment score along sweeps about a reference extrinsic.

:func:`score_profile` moves a reference ``T_cl`` by left perturbations ``G·T`` (camera-frame
axes, as the project's error convention) about each camera axis (rotation sweeps, degrees) and
along each (translation sweeps, metres), scores every extrinsic with one
:class:`~projfusion_core.signal.scorer.AlignmentScorer` and reports where each sweep peaks. A
score that measures alignment peaks at (or near) a correct reference on every sweep; one that
rewards image texture drifts towards the textured side (trees, facades) whatever the alignment.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from projfusion_core.rotations import so3_exp_np

__all__ = ["SWEEP_AXES", "Sweep", "sweep_transforms", "score_profile"]

#: the six sweeps: rotation about the camera's x (pitch), y (yaw), z (roll), translation along
#: x (right), y (down), z (forward)
SWEEP_AXES = ("rx", "ry", "rz", "tx", "ty", "tz")


@dataclass
class Sweep:
    """One sweep of a profile.

    ``axis`` (one of :data:`SWEEP_AXES`), ``offsets`` (S,) in degrees (rotations) or metres
    (translations), ``scores`` (S,), and the offset of the best score ``peak``.
    """

    axis: str
    offsets: np.ndarray
    scores: np.ndarray

    @property
    def peak(self) -> float:
        """Offset of the highest score (the one nearest 0 among ties)."""
        best = self.scores.max()
        ties = np.flatnonzero(self.scores >= best)
        return float(self.offsets[ties[np.argmin(np.abs(self.offsets[ties]))]])

    @property
    def is_rotation(self) -> bool:
        return self.axis.startswith("r")


def sweep_transforms(axis: str, offsets: np.ndarray) -> np.ndarray:
    """Left perturbations ``G`` (S, 4, 4) of one sweep.

    ``axis`` in :data:`SWEEP_AXES`; ``offsets`` in degrees for rotations (``rx``, ``ry``,
    ``rz``), metres for translations.
    """
    if axis not in SWEEP_AXES:
        raise ValueError(f"sweep_transforms: axis must be one of {SWEEP_AXES}, got {axis!r}")
    k = SWEEP_AXES.index(axis) % 3
    off = np.asarray(offsets, dtype=np.float64).ravel()
    G = np.tile(np.eye(4), (off.size, 1, 1))
    if axis.startswith("r"):
        w = np.zeros((off.size, 3))
        w[:, k] = np.radians(off)
        G[:, :3, :3] = so3_exp_np(w)
    else:
        G[:, k, 3] = off
    return G


def score_profile(scorer, T_ref: np.ndarray, max_deg: float = 6.0, step_deg: float = 0.25,
                  max_m: float = 0.20, step_m: float = 0.01) -> list[Sweep]:
    """Return the six :class:`Sweep` of ``scorer`` (an ``AlignmentScorer``) about ``T_ref``.

    Rotations from ``−max_deg`` to ``+max_deg`` degrees in steps of ``step_deg``, translations
    from ``−max_m`` to ``+max_m`` metres in steps of ``step_m`` (0 is always a sample).
    """
    T = np.asarray(T_ref, dtype=np.float64)
    n_r = int(round(max_deg / step_deg))
    n_t = int(round(max_m / step_m))
    out = []
    for axis in SWEEP_AXES:
        if axis.startswith("r"):
            off = np.arange(-n_r, n_r + 1) * step_deg
        else:
            off = np.arange(-n_t, n_t + 1) * step_m
        scores = scorer.scores(sweep_transforms(axis, off) @ T)
        out.append(Sweep(axis, off, scores))
    return out
