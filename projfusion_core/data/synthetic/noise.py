"""Hash and value-noise helpers of the procedural surface patterns.

A lattice hash of integer cells (``_hash``, ``_cell``, ``_cell3``), smooth 2-D value noise
(``_vnoise``) and the fractional part (``_frac``), all vectorised over hit points.
"""
from __future__ import annotations

import numpy as np


# ----------------------------------------------------------------------------- noise
def _hash(ix, iy, salt: int) -> np.ndarray:
    """Integer lattice hash → float32 in [0, 1).  ix, iy: int32 arrays."""
    h = ix.view(np.uint32) * np.uint32(0x9E3779B1)
    h ^= iy.view(np.uint32) * np.uint32(0x85EBCA77)
    h ^= np.uint32(salt & 0xFFFFFFFF)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / 16777216.0)


def _ifloor(x) -> np.ndarray:
    return np.floor(x).astype(np.int32)


def _cell(x, y, salt: int) -> np.ndarray:
    return _hash(_ifloor(x), _ifloor(y), salt)


def _cell3(x, y, z, salt: int) -> np.ndarray:
    iz = _ifloor(z)
    return _hash(_ifloor(x) ^ (iz * np.int32(7919)), _ifloor(y) + iz * np.int32(104729), salt)


def _vnoise(x, y, salt: int) -> np.ndarray:
    """Smooth 2-D value noise in [0, 1)."""
    xf = np.floor(x)
    yf = np.floor(y)
    fx = x - xf
    fy = y - yf
    ix = xf.astype(np.int32)
    iy = yf.astype(np.int32)
    fx = fx * fx * (3.0 - 2.0 * fx)
    fy = fy * fy * (3.0 - 2.0 * fy)
    ix1 = ix + np.int32(1)
    iy1 = iy + np.int32(1)
    a = _hash(ix, iy, salt)
    b = _hash(ix1, iy, salt)
    c = _hash(ix, iy1, salt)
    d = _hash(ix1, iy1, salt)
    return a + (b - a) * fx + (c - a) * fy + (a - b - c + d) * (fx * fy)


def _frac(x):
    return x - np.floor(x)
