"""Ray casting against the analytic primitives of a street scene.

The primitive kinds, the nearest-hit kernels of rays with a z-yawed box (``_box_t``), a vertical
cylinder (``_cyl_t``) and an axis-aligned ellipsoid (``_ell_t``), and ``_RayGrid``: a 2-D grid
of rays from one origin with its nearest-hit buffers (the ground plane z = 0 as primitive 0).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .scene import StreetScene

# primitive kinds
_K_GROUND, _K_BOX, _K_CYL, _K_ELL = 0, 1, 2, 3

_EPS_T = 1e-3
_INF = np.float32(np.inf)


# ----------------------------------------------------------------------------- ray kernels
def _box_t(o, c, h, cs, sn, dx, dy, dz, ix, iy, iz):
    """Nearest positive hit of rays o + t d with a z-yawed box (inf where missed)."""
    ox, oy, oz = o[0] - c[0], o[1] - c[1], o[2] - c[2]
    if sn != 0.0:
        lx = cs * ox + sn * oy
        oy = -sn * ox + cs * oy
        ox = lx
        ldx = cs * dx + sn * dy
        ldy = cs * dy - sn * dx
        ix = 1.0 / ldx
        iy = 1.0 / ldy
    a = (-h[0] - ox) * ix
    b = (h[0] - ox) * ix
    tn = np.minimum(a, b)
    tf = np.maximum(a, b)
    a = (-h[1] - oy) * iy
    b = (h[1] - oy) * iy
    np.maximum(tn, np.minimum(a, b), out=tn)
    np.minimum(tf, np.maximum(a, b), out=tf)
    a = (-h[2] - oz) * iz
    b = (h[2] - oz) * iz
    np.maximum(tn, np.minimum(a, b), out=tn)
    np.minimum(tf, np.maximum(a, b), out=tf)
    hit = tn <= tf
    hit &= tn > _EPS_T
    return np.where(hit, tn, _INF)


def _cyl_t(o, c, h, dx, dy, dz, iz):
    """Vertical cylinder: centre c, radius h[0], z in c[2] ± h[2]."""
    ox, oy = o[0] - c[0], o[1] - c[1]
    r = h[0]
    z0, z1 = c[2] - h[2], c[2] + h[2]
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    cc = ox * ox + oy * oy - r * r
    disc = b * b - a * cc
    t = (-b - np.sqrt(disc)) / a
    z = o[2] + t * dz
    hit = disc >= 0.0
    hit &= t > _EPS_T
    hit &= z >= z0
    hit &= z <= z1
    t = np.where(hit, t, _INF)
    if o[2] > z1:  # top cap is visible only from above
        tc = (z1 - o[2]) * iz
        px = ox + tc * dx
        py = oy + tc * dy
        cap = (px * px + py * py <= r * r) & (tc > _EPS_T)
        t = np.where(cap & (tc < t), tc, t)
    return t


def _ell_t(o, c, h, dx, dy, dz):
    """Axis-aligned ellipsoid: centre c, radii h."""
    ox, oy, oz = (o[0] - c[0]) / h[0], (o[1] - c[1]) / h[1], (o[2] - c[2]) / h[2]
    ex = dx * (1.0 / h[0])
    ey = dy * (1.0 / h[1])
    ez = dz * (1.0 / h[2])
    a = ex * ex + ey * ey + ez * ez
    b = ox * ex + oy * ey + oz * ez
    cc = ox * ox + oy * oy + oz * oz - 1.0
    disc = b * b - a * cc
    t = (-b - np.sqrt(disc)) / a
    hit = disc >= 0.0
    hit &= t > _EPS_T
    return np.where(hit, t, _INF)


class _RayGrid:
    """A 2-D grid of rays from one origin, with its nearest-hit buffers.

    ``ox``, ``oy`` (arrays of the grid's shape, world metres) give each ray its own origin in x
    and y (a LiDAR moving during its sweep); ``origin[2]`` stays the height of all of them.
    """

    def __init__(self, origin, dx, dy, dz, ox=None, oy=None):
        self.o = tuple(float(v) for v in origin)
        self.ox, self.oy = ox, oy
        self.dx, self.dy, self.dz = dx, dy, dz
        with np.errstate(divide="ignore"):
            self.ix = 1.0 / dx
            self.iy = 1.0 / dy
            self.iz = 1.0 / dz
        # ground plane z = 0
        self.t = np.where(dz < 0.0, (-self.o[2]) * self.iz, _INF).astype(np.float32)
        self.id = np.where(np.isfinite(self.t), 0, -1).astype(np.int16)

    def trace(self, scene: "StreetScene", k: int, regions):
        kind = scene.kind[k]
        c = scene.c[k]
        h = scene.h[k]
        o = self.o
        with np.errstate(divide="ignore", invalid="ignore"):
            self._trace(scene, k, kind, c, h, o, regions)

    def _trace(self, scene, k, kind, c, h, o, regions):
        for sl in regions:
            if self.ox is not None:
                o = (self.ox[sl], self.oy[sl], self.o[2])
            dx, dy, dz = self.dx[sl], self.dy[sl], self.dz[sl]
            if kind == _K_BOX:
                t = _box_t(o, c, h, scene.cos[k], scene.sin[k], dx, dy, dz,
                           self.ix[sl], self.iy[sl], self.iz[sl])
            elif kind == _K_CYL:
                t = _cyl_t(o, c, h, dx, dy, dz, self.iz[sl])
            else:
                t = _ell_t(o, c, h, dx, dy, dz)
            tb = self.t[sl]
            m = t < tb
            np.copyto(tb, t, where=m)
            np.copyto(self.id[sl], np.int16(k), where=m)
