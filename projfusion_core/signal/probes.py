"""Probes of the local-optimality test: small perturbations ``G`` of an extrinsic.

* :func:`probe_perturbations` — the probe transforms, applied as ``G·T`` (defaults
  :data:`PROBE_DEG`, :data:`PROBE_M`, :data:`PROBE_N`).
* :func:`fixed_magnitude_perturbations` — seeded transforms of a fixed rotation and
  translation magnitude (the random probes; the miscalibrations of
  :func:`~projfusion_core.signal.detector.miscalibration_auroc`).
* ``_optimality_stats`` — a score against its probes' scores: the statistics of
  :meth:`~projfusion_core.signal.scorer.AlignmentScorer.local_optimality`.
"""
from __future__ import annotations

import math

import numpy as np

from projfusion_core.rotations import so3_exp_np
from projfusion_core.signal.sweeps import sweep_transforms

__all__ = [
    "probe_perturbations",
    "fixed_magnitude_perturbations",
]


# default probes of the local-optimality test: ±1° about each camera axis, ±5 cm along each,
# plus 24 seeded random (1° about a random axis + 5 cm in a random direction)
PROBE_DEG = (1.0,)
PROBE_M = (0.05,)
PROBE_N = 24


def _optimality_stats(s0: float, sp: np.ndarray) -> dict:
    s0 = float(s0)
    frac = float(((sp < s0).sum() + 0.5 * (sp == s0).sum()) / max(sp.size, 1))
    mean = float(sp.mean()) if sp.size else s0
    mx = float(sp.max()) if sp.size else s0
    std = float(sp.std()) if sp.size else 0.0
    denom = s0 if s0 > 0 else 1.0
    return {
        "score": s0,
        "fraction_lower": frac,
        "n": int(sp.size),
        "mean_perturbed": mean,
        "max_perturbed": mx,
        "margin": (s0 - mean) / denom,
        "max_margin": (s0 - mx) / denom,
        "zscore": (s0 - mean) / std if std > 0 else 0.0,
    }


def probe_perturbations(deltas_deg=(1.0,), deltas_m=(0.05,), n: int = 0,
                        seed: int = 0) -> np.ndarray:
    """Probe transforms ``G`` (P, 4, 4), applied as ``G·T`` (camera-frame axes).

    For each ``δ`` in ``deltas_deg``: a rotation of ±δ about each camera axis x, y, z (6 probes);
    for each ``δ`` in ``deltas_m``: a translation of ±δ along each axis (6 probes); plus ``n``
    seeded random probes: a rotation of ``max(deltas_deg)`` about a random axis combined with a
    translation of ``max(deltas_m)`` in a random direction.
    """
    Gs = [G for d in deltas_deg for axis in ("rx", "ry", "rz")
          for G in sweep_transforms(axis, [d, -d])]
    Gs += [G for d in deltas_m for axis in ("tx", "ty", "tz")
           for G in sweep_transforms(axis, [d, -d])]
    if n > 0:
        rng = np.random.default_rng(seed)
        dr = max(deltas_deg) if len(deltas_deg) else 0.0
        dt = max(deltas_m) if len(deltas_m) else 0.0
        Gs.extend(fixed_magnitude_perturbations(rng, dr, dt, n))
    return np.stack(Gs) if Gs else np.zeros((0, 4, 4))


def fixed_magnitude_perturbations(rng: np.random.Generator, deg: float, m: float,
                                  n: int) -> np.ndarray:
    """Draw ``n`` transforms ``G`` (n, 4, 4) of FIXED magnitude.

    A rotation of exactly ``deg`` degrees about a uniformly random axis and a translation of
    exactly ``m`` metres in a uniformly random direction, ``G = [R | t]`` (used as ``T = G·T_gt``,
    as the protocol's perturbations).

    Draw order: axes (n, 3) normal, then directions (n, 3) normal.
    """
    axes = rng.normal(size=(n, 3))
    dirs = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    G = np.tile(np.eye(4), (n, 1, 1))
    if n:
        G[:, :3, :3] = so3_exp_np(axes * math.radians(deg))
        G[:, :3, 3] = dirs * m
    return G
