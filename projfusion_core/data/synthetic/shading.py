"""The surface shaders of a street scene: albedo, normal, material and reflectivity at hits.

One shader per surface class (ground with its painted road, sidewalk, building façade, car body
and cabin, pole, trunk, tree crown, hedge, sign), dispatched through ``_SHADERS``; fine patterns
fade out with the pixel footprint instead of aliasing.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .materials import (MAT_CAR, MAT_CAR_GLASS, MAT_CAR_LIGHT, MAT_FACADE, MAT_FOLIAGE,
                        MAT_MARKING, MAT_POLE, MAT_ROAD, MAT_ROOF, MAT_SIDEWALK, MAT_SIGN,
                        MAT_TRUNK, MAT_VERGE, MAT_WINDOW)
from .noise import _cell, _cell3, _frac, _hash, _vnoise

if TYPE_CHECKING:
    from .scene import StreetScene

# surface classes (pattern functions)
_C_GROUND, _C_SIDEWALK, _C_BUILDING, _C_CAR, _C_CABIN, _C_POLE, _C_TRUNK, _C_CROWN, \
    _C_SIGN, _C_HEDGE = range(10)


# ----------------------------------------------------------------------------- shaders
# Each shader: (scene, hit points (n,3) world, primitive ids (n,), fpd) → albedo, normal, material,
# reflectivity.  fpd is None (full detail, used by the LiDAR) or (pixel footprint, unit ray dirs).
def _fade(fpd, nrm, period, n):
    """Contrast weight in [0, 1] of a pattern with the given period (m) at this pixel footprint."""
    if fpd is None:
        return None
    fp, d = fpd
    cos = np.abs(np.einsum("ij,ij->i", nrm, d))
    fpe = fp / np.maximum(cos, 0.2)
    return np.clip(1.6 - fpe * (2.0 / period), 0.0, 1.0)


def _mix(w, a, mean):
    """Blend a detailed pattern a towards its mean by weight w (None → a)."""
    if w is None:
        return a
    if a.ndim == 2:
        w = w[:, None]
    return mean + (a - mean) * w


def _lum(c):
    return 0.3 * c[:, 0] + 0.59 * c[:, 1] + 0.11 * c[:, 2]


def _shade_ground(sc: StreetScene, p, ids, fpd):
    n = len(ids)
    x, y = p[:, 0], p[:, 1]
    alb = np.empty((n, 3), np.float32)
    mat = np.full(n, MAT_VERGE, np.uint8)
    refl = np.empty(n, np.float32)
    nrm = np.zeros((n, 3), np.float32)
    nrm[:, 2] = 1.0
    yr, yl, y0, y1 = sc.g_road
    salt = sc.g_salt
    road = (y >= yr) & (y <= yl)
    ri = np.flatnonzero(road)
    w_fine = _fade(fpd, nrm, 0.08, n)
    if len(ri):
        xr, yrr = x[ri], y[ri]
        wf = None if w_fine is None else w_fine[ri]
        nz = 0.55 * _vnoise(xr * 0.35, yrr * 0.35, salt) \
            + 0.25 * _vnoise(xr * 3.0, yrr * 3.0, salt + 1) \
            + 0.2 * _mix(wf, _cell(xr * 25.0, yrr * 25.0, salt + 2), 0.5)
        patch = _cell(xr * 0.2 + 0.37, yrr * 0.25, salt + 3) < 0.12
        shade = (0.75 + 0.5 * nz) * np.where(patch, 0.78, 1.0)
        a = shade[:, None] * np.asarray(sc.g_asphalt, np.float32)
        mark = np.zeros(len(ri), bool)
        yellow = np.zeros(len(ri), bool)
        on, off, ph = sc.g_dash
        dash = _frac((xr + ph) / (on + off)) < on / (on + off)
        for yb, kind in sc.g_lines:
            dy = np.abs(yrr - yb)
            if kind == 0:
                mark |= (dy < 0.075) & dash
            elif kind == 1:
                m = np.abs(dy - 0.1) < 0.06
                mark |= m
                if sc.g_centre_yellow:
                    yellow |= m
            else:
                mark |= dy < 0.075
        if sc.g_cross is not None:
            xc, wc = sc.g_cross
            mark |= (xr > xc) & (xr < xc + wc) & (yrr > y0) & (yrr < y1) & (_frac(yrr / 1.0) < 0.5)
        mark &= _cell(xr * 12.0, yrr * 12.0, salt + 4) > 0.06  # worn paint
        mcol = np.where(yellow[:, None], np.float32([0.88, 0.7, 0.16]),
                        np.float32([0.88, 0.88, 0.85]))
        alb[ri] = np.where(mark[:, None], mcol * (0.9 + 0.15 * nz[:, None]), a)
        mat[ri] = np.where(mark, MAT_MARKING, MAT_ROAD)
        refl[ri] = np.where(mark, 0.72 + 0.15 * nz, 0.07 + 0.1 * nz)
    vi = np.flatnonzero(~road)
    if len(vi):
        xv, yv = x[vi], y[vi]
        wf = None if w_fine is None else w_fine[vi]
        nz = 0.6 * _vnoise(xv * 0.8, yv * 0.8, salt + 5) \
            + 0.4 * _mix(wf, _cell(xv * 10.0, yv * 10.0, salt + 6), 0.5)
        base = np.where((yv > 0)[:, None], np.float32(sc.g_verge[1]), np.float32(sc.g_verge[0]))
        alb[vi] = base * (0.65 + 0.6 * nz)[:, None]
        refl[vi] = 0.18 + 0.2 * nz
    return alb, nrm, mat, refl


def _shade_sidewalk(sc, p, ids, fpd):
    pl, h, ax, sgn, nrm = sc._box_local(p, ids)
    ts = sc.par[ids, 0]
    gx = _frac(p[:, 0] / ts)
    gy = _frac(p[:, 1] / ts)
    grout = (gx < 0.04) | (gy < 0.04)
    var = _cell(p[:, 0] / ts, p[:, 1] / ts, 77)
    top = ax == 2
    w = _fade(fpd, nrm, 0.12, len(ids))
    f = _mix(w, np.where(grout, 0.72, 0.88 + 0.2 * var), 0.96)
    col = np.where(top[:, None], sc.col[ids] * f[:, None],
                   sc.col2[ids] * (0.9 + 0.1 * var)[:, None])
    refl = np.where(top, 0.25 + 0.1 * var, 0.35)
    return col, nrm, np.full(len(ids), MAT_SIDEWALK, np.uint8), refl


_MORTAR = np.float32([0.72, 0.7, 0.66])


def _shade_building(sc, p, ids, fpd):
    pl, h, ax, sgn, nrm = sc._box_local(p, ids)
    n = len(ids)
    par = sc.par[ids]
    fh, ws, wf, hf, off, variant, tint, shop = (par[:, i] for i in range(8))
    z = p[:, 2]
    side = ax != 2
    s = np.where(ax == 0, pl[:, 1], pl[:, 0])
    half_len = np.where(ax == 0, h[:, 1], h[:, 0])
    top = 2 * h[:, 2] - 0.2
    fz = z / fh
    fi = np.floor(fz)
    zf = fz - fi
    cs = (s + off) / ws
    ci = np.floor(cs)
    ds = np.abs(cs - ci - 0.5)
    inner = (np.abs(s) < half_len - 0.6) & (z < top - 0.6) & side
    upper = fi >= 1
    shop_w = (shop > 0.5) & ~upper
    w_lo = np.where(shop_w, 0.12, 0.3)
    w_hi = np.where(shop_w, 0.85, 0.3 + hf)
    w_half = np.where(shop_w, 0.44, wf / 2)
    opening = inner & (upper | shop_w)
    win = opening & (ds < w_half) & (zf > w_lo) & (zf < w_hi)
    frame = opening & (ds < w_half + 0.06 / ws) & (zf > w_lo - 0.04) & (zf < w_hi + 0.04) & ~win
    # wall textures, each variant on its own hits
    base = sc.col[ids]
    wall = np.empty((n, 3), np.float32)
    vi = variant.astype(np.int8)
    for v in np.flatnonzero(np.bincount(vi, minlength=3)):
        sel = np.flatnonzero(vi == v)
        sv, zv, bv = s[sel], z[sel], base[sel]
        if v == 1:  # brick
            w = _fade(None if fpd is None else (fpd[0][sel], fpd[1][sel]), nrm[sel], 0.077,
                      len(sel))
            mean = bv * 0.82 + 0.18 * _MORTAR
            if w is not None and not w.any():
                wall[sel] = mean
                continue
            row = np.floor(zv * (1 / 0.077))
            bs = sv * (1 / 0.23) + np.mod(row, 2.0) * 0.5
            mortar = (zv * (1 / 0.077) - row < 0.14) | (_frac(bs) < 0.06)
            br = bv * (0.78 + 0.4 * _hash(np.floor(bs).astype(np.int32), row.astype(np.int32),
                                          12))[:, None]
            wall[sel] = _mix(w, np.where(mortar[:, None], _MORTAR, br), mean)
        elif v == 2:  # concrete panels
            seam = (_frac(sv / 1.5) < 0.02) | (zf[sel] < 0.03)
            w = _fade(None if fpd is None else (fpd[0][sel], fpd[1][sel]), nrm[sel], 0.6, len(sel))
            f = _mix(w, np.where(seam, 0.7, 0.92 + 0.12 * _cell(sv / 1.5, fz[sel], 13)), 0.97)
            wall[sel] = bv * f[:, None]
        else:  # plaster
            wall[sel] = bv * (0.9 + 0.14 * _vnoise(sv * 1.7, zv * 1.7, 11))[:, None]
    wall *= (0.88 + 0.14 * _vnoise(s * 0.25, z * 0.35, 14))[:, None]
    wall[~upper & side & (shop > 0.5)] *= 0.8
    gl = _hash(ci.astype(np.int32), fi.astype(np.int32), 15 + int(sc.seed & 0xFFFF))
    glass = np.float32([0.10, 0.13, 0.18]) * (0.6 + 1.2 * gl)[:, None] \
        + (tint * 0.25)[:, None] * np.asarray(sc.sky_horizon, np.float32)
    col = np.where(win[:, None], glass, np.where(frame[:, None], sc.col2[ids], wall))
    col[~side] = (0.25, 0.24, 0.24)
    mat = np.where(win, MAT_WINDOW, np.where(side, MAT_FACADE, MAT_ROOF)).astype(np.uint8)
    refl = np.where(win, 0.05, 0.15 + 0.35 * _lum(col))
    return col, nrm, mat, refl


def _shade_car(sc, p, ids, fpd):
    pl, h, ax, sgn, nrm = sc._box_local(p, ids)
    z = p[:, 2]
    body = sc.col[ids]
    mat = np.full(len(ids), MAT_CAR, np.uint8)
    hx, hy = h[:, 0], h[:, 1]
    top = sc.c[ids, 2].astype(np.float32) + h[:, 2]
    side = ax == 1
    wx = hx - 0.85
    dw = np.minimum((pl[:, 0] - wx) ** 2, (pl[:, 0] + wx) ** 2) + (z - 0.33) ** 2
    tyre = side & (dw < 0.33 ** 2)
    rim = side & (dw < 0.18 ** 2)
    col = np.where((z < 0.32)[:, None], body * 0.45, body)
    col[tyre] = (0.05, 0.05, 0.05)
    col[rim] = (0.5, 0.5, 0.52)
    ends = ax == 0
    ay = np.abs(pl[:, 1])
    front = sgn > 0
    lamp = ends & (ay > hy - 0.45) & (ay < hy - 0.08) & (z > top - 0.32) & (z < top - 0.12)
    plate = ends & (ay < 0.26) & (z > 0.3) & (z < 0.42)
    grille = ends & front & (ay < 0.45) & (z > top - 0.35) & (z < top - 0.12)
    col[grille] = (0.08, 0.08, 0.08)
    col[lamp & front] = (0.92, 0.92, 0.85)
    col[lamp & ~front] = (0.75, 0.06, 0.05)
    col[plate] = (0.9, 0.9, 0.88)
    mat[lamp | plate] = MAT_CAR_LIGHT
    refl = np.where(lamp | plate, 0.92, 0.12 + 0.35 * _lum(col))
    return col, nrm, mat, refl.astype(np.float32)


def _shade_cabin(sc, p, ids, fpd):
    pl, h, ax, sgn, nrm = sc._box_local(p, ids)
    z = p[:, 2]
    zb = sc.c[ids, 2].astype(np.float32) - h[:, 2]
    pillar = np.where(ax == 1, (np.abs(pl[:, 0]) > h[:, 0] - 0.12) | (np.abs(pl[:, 0]) < 0.05),
                      np.abs(pl[:, 1]) > h[:, 1] - 0.1)
    pillar |= (z < zb + 0.05) | (ax == 2)
    col = np.where(pillar[:, None], sc.col[ids], sc.col2[ids])
    mat = np.where(pillar, MAT_CAR, MAT_CAR_GLASS).astype(np.uint8)
    refl = np.where(pillar, 0.12 + 0.35 * _lum(col), 0.05)
    return col, nrm, mat, refl.astype(np.float32)


def _cyl_normal(sc, p, ids):
    c = sc.c[ids].astype(np.float32)
    h = sc.h[ids].astype(np.float32)
    rx = p[:, 0] - c[:, 0]
    ry = p[:, 1] - c[:, 1]
    rr = np.sqrt(rx * rx + ry * ry) + np.float32(1e-12)
    cap = p[:, 2] >= c[:, 2] + h[:, 2] - 1e-3
    nrm = np.stack([np.where(cap, 0, rx / rr), np.where(cap, 0, ry / rr), cap],
                   1).astype(np.float32)
    return nrm, rx, ry


def _shade_pole(sc, p, ids, fpd):
    nrm, rx, ry = _cyl_normal(sc, p, ids)
    band = _cell(p[:, 2] * 1.5, np.zeros_like(p[:, 2]), 21)
    col = sc.col[ids] * (0.9 + 0.15 * band)[:, None]
    return col, nrm, np.full(len(ids), MAT_POLE, np.uint8), np.full(len(ids), 0.45, np.float32)


def _shade_trunk(sc, p, ids, fpd):
    nrm, rx, ry = _cyl_normal(sc, p, ids)
    v = _cell(np.arctan2(ry, rx) * (8.0 / np.pi), p[:, 2] * 6.0, 22)
    col = sc.col[ids] * (0.65 + 0.5 * v)[:, None]
    return col, nrm, np.full(len(ids), MAT_TRUNK, np.uint8), (0.15 + 0.1 * v).astype(np.float32)


def _foliage(sc, p, ids, nrm, fpd):
    w = _fade(fpd, nrm, 0.25, len(ids))
    v = _mix(w, _cell3(p[:, 0] * 4.0, p[:, 1] * 4.0, p[:, 2] * 4.0, 23), 0.5)
    m = _vnoise(p[:, 0] * 0.9 + p[:, 2] * 0.7, p[:, 1] * 0.9 - p[:, 2] * 0.4, 24)
    col = sc.col[ids] * (1.0 - m)[:, None] + sc.col2[ids] * m[:, None]
    col *= (0.6 + 0.6 * v)[:, None]
    bump = (_cell3(p[:, 0] * 3.0 + 0.5, p[:, 1] * 3.0, p[:, 2] * 3.0, 25) - 0.5) * 0.8
    nrm = nrm + bump[:, None] * np.float32([0.6, -0.4, 0.7])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return (col, nrm.astype(np.float32), np.full(len(ids), MAT_FOLIAGE, np.uint8),
            (0.2 + 0.2 * v).astype(np.float32))


def _shade_crown(sc, p, ids, fpd):
    c = sc.c[ids].astype(np.float32)
    h = sc.h[ids].astype(np.float32)
    g = (p - c) / (h * h)
    nrm = g / np.linalg.norm(g, axis=1, keepdims=True)
    return _foliage(sc, p, ids, nrm, fpd)


def _shade_hedge(sc, p, ids, fpd):
    return _foliage(sc, p, ids, sc._box_local(p, ids)[4], fpd)


def _shade_sign(sc, p, ids, fpd):
    pl, h, ax, sgn, nrm = sc._box_local(p, ids)
    face = (ax == 0) & (sgn < 0)
    border = (np.abs(pl[:, 1]) > h[:, 1] * 0.85) | (np.abs(pl[:, 2]) > h[:, 2] * 0.85)
    col = np.where(face[:, None],
                   np.where(border[:, None], np.float32([0.92, 0.92, 0.92]), sc.col[ids]),
                   sc.col2[ids])
    mat = np.where(face, MAT_SIGN, MAT_POLE).astype(np.uint8)
    refl = np.where(face, 0.95, 0.4).astype(np.float32)
    return col, nrm, mat, refl


_SHADERS = {_C_GROUND: _shade_ground, _C_SIDEWALK: _shade_sidewalk, _C_BUILDING: _shade_building,
            _C_CAR: _shade_car, _C_CABIN: _shade_cabin, _C_POLE: _shade_pole,
            _C_TRUNK: _shade_trunk, _C_CROWN: _shade_crown, _C_SIGN: _shade_sign,
            _C_HEDGE: _shade_hedge}
