"""The windowed alignment objective at one pyramid level, for batches of candidate extrinsics.

Candidates are perturbations ``δ = [ω (rad, 3), δt (m, 3)]`` of a base extrinsic ``T_base``,
applied on the left in the camera frame as in the project's error convention:

    T(δ) = G(δ)·T_base,   G(δ) = [exp(ω^) | δt],

so that ``δ`` is exactly the error ``ΔT = T(δ)·T_base⁻¹`` (rotation vector, translation) of
``T(δ)`` against ``T_base``. The value of a candidate is the sum over the window's frames of
each frame's normalised edge score ``J_f`` (``Σ_i w_i·D(π(T·p_i)) / Σ_i w_i`` over its LiDAR
edge points, see ``projfusion_core.signal.scorer``), so every frame counts equally and more
frames give more curvature.
"""
from __future__ import annotations

from collections import OrderedDict
import threading
from typing import Sequence

import numpy as np

from projfusion_core.geometry import so3_exp_np

from . import parallel
from .evidence import FrameEvidence

__all__ = ["perturbation_matrices", "WindowObjective"]

#: candidates × points from which one evaluation is split between threads (numpy releases the
#: GIL in the projection and the look-ups: 1.2-1.6× on 2 cores for 12 candidates × 8.8 k
#: points, the same values)
PARALLEL_MIN_WORK = 40_000


#: concatenated edge maps of the latest windows, per level: the objectives of one update (the
#: search's levels, the curvature, the final value, the detector, the support) share them. Each
#: entry holds its frames' map arrays, so their ids cannot be reused while it is cached. Memory:
#: up to six copies of a window's maps at one level (a 20-view 1242×375 window: 18.6 MB at full
#: resolution, 25 MB for its three levels), outside ``EvidenceWindow.nbytes``; a node with more
#: than two cameras re-concatenates (correct, slower).
_MAPS_CACHE: "OrderedDict[tuple, tuple[list, np.ndarray]]" = OrderedDict()
_MAPS_CACHE_ENTRIES = 6            # three pyramid levels of two cameras' windows
_MAPS_LOCK = threading.Lock()


def _window_maps(frames: Sequence[FrameEvidence], level: int) -> np.ndarray:
    """Return the frames' edge maps at ``level``, one after another: (frames·2·H·W,) uint8."""
    arrays = [f.maps[level] for f in frames]
    key = (int(level), tuple(id(m) for m in arrays))
    with _MAPS_LOCK:
        hit = _MAPS_CACHE.get(key)
        if hit is not None:
            _MAPS_CACHE.move_to_end(key)
            return hit[1]
    flat = np.concatenate([m.reshape(-1) for m in arrays])
    flat.flags.writeable = False
    with _MAPS_LOCK:
        _MAPS_CACHE[key] = (arrays, flat)
        while len(_MAPS_CACHE) > _MAPS_CACHE_ENTRIES:
            _MAPS_CACHE.popitem(last=False)
    return flat


def perturbation_matrices(delta: np.ndarray) -> np.ndarray:
    """``G(δ)`` (B, 4, 4) of perturbations ``δ`` (B, 6) = ``[ω (rad), δt (m)]``."""
    d = np.asarray(delta, dtype=np.float64).reshape(-1, 6)
    G = np.tile(np.eye(4), (d.shape[0], 1, 1))
    if d.shape[0]:
        G[:, :3, :3] = so3_exp_np(d[:, :3])
        G[:, :3, 3] = d[:, 3:]
    return G


class WindowObjective:
    """``Σ_f J_f(G(δ)·T_base)`` of a set of frames at one pyramid level.

    Args:
        frames: the window's :class:`FrameEvidence` (all of one image size).
        level: index into the frames' pyramid.
        T_base: 4×4 ``T_cl`` the perturbations apply to.
        cross_ring: score each frame's few-view selection (its across-ring edges too, see
            :meth:`FrameEvidence.selection`).

    The frames' edge points are moved into the camera frame by ``T_base`` once; a candidate
    costs one rotation, projection and bilinear look-up per point.
    """

    def __init__(self, frames: Sequence[FrameEvidence], level: int, T_base: np.ndarray,
                 cross_ring: bool = False) -> None:
        frames = list(frames)
        if not frames:
            raise ValueError("WindowObjective: no frames")
        sizes = {(f.width, f.height) for f in frames}
        if len(sizes) != 1:
            raise ValueError(f"WindowObjective: frames of different image sizes {sorted(sizes)}")
        scales = {float(getattr(f, "map_scale", 255.0)) for f in frames}
        if len(scales) != 1:
            raise ValueError(f"WindowObjective: frames with different edge-map scales "
                             f"{sorted(scales)} (refine.edge_local_mean_deg changed?)")
        inv_scale = 1.0 / scales.pop()
        self.T_base = np.asarray(T_base, dtype=np.float64).copy()
        self.level = int(level)
        self.n_frames = len(frames)
        sx, sy, W, H = frames[0].level_scale(level)
        self.width, self.height = W, H
        R, t = self.T_base[:3, :3], self.T_base[:3, 3]
        pts, wts, rows, kk, owner = [], [], [], [], []
        for k, f in enumerate(frames):
            idx, w = f.selection(level, cross_ring)
            e = f.edges
            total = float(w.sum())
            if total <= 0 or idx.size == 0:
                continue
            pts.append(e.xyz[idx] @ R.T + t)
            wts.append(w / total)
            rows.append((2 * k + e.kind[idx]) * H)
            kk.append(np.broadcast_to(f.K[[0, 0, 1, 1, 0], [0, 2, 1, 2, 1]], (idx.size, 5)))
            owner.append(np.full(idx.size, k, np.int64))
        self._maps = _window_maps(frames, level)   # (frames·2·H·W,) uint8 = 255·D (int8 127·D)
        self._K_level: np.ndarray | None = None      # the frames' common K at this level
        if not pts:
            self._p = np.zeros((0, 3))
            self._w = np.zeros(0)
            self._owner = np.zeros(0, np.int64)
            self.evaluations = 0
            return
        self._p = np.concatenate(pts).astype(np.float64)
        self._w = np.concatenate(wts)
        self._owner = np.concatenate(owner)
        rows0 = np.concatenate(rows).astype(np.int64) * W        # first map index of each row
        K0 = frames[0].K
        if (all(np.array_equal(f.K, K0) for f in frames)
                and self._maps.size + W + 2 < 2 ** 31):          # int32 look-ups
            # one camera matrix for all frames (one camera, the usual window): it is folded into
            # each candidate's 3×4 projection, and a point costs one float32 matrix product and a
            # division. u_l = (fx·x/z + cx + 0.5)/sx − 0.5 (pixel centres at integers)
            self._K_level = np.array(
                [[K0[0, 0] / sx, K0[0, 1] / sx, (K0[0, 2] + 0.5) / sx - 0.5],
                 [0.0, K0[1, 1] / sy, (K0[1, 2] + 0.5) / sy - 0.5], [0.0, 0.0, 1.0]])
            self._p32 = self._p.astype(np.float32)
            self._base = rows0.astype(np.int32)
            self._w255 = (self._w * inv_scale).astype(np.float32)
        else:
            # per point: u_l = (fx·x/z + skew·y/z + cx + 0.5)/sx − 0.5, the level's scale folded in
            kk = np.concatenate(kk)
            self._fx = kk[:, 0] / sx
            self._cx = (kk[:, 1] + 0.5) / sx - 0.5
            self._fy = kk[:, 2] / sy
            self._cy = (kk[:, 3] + 0.5) / sy - 0.5
            self._skew = kk[:, 4] / sx
            self._base = rows0
            self._w255 = self._w * inv_scale
        # (all made here, not on first use: spans are evaluated in threads at once)
        self.evaluations = 0

    @property
    def n_points(self) -> int:
        return int(self._w.size)

    def values(self, delta: np.ndarray, chunk: int = 16) -> np.ndarray:
        """Objective (B,) of perturbations ``δ`` (B, 6) (or (6,) → shape (1,))."""
        G = perturbation_matrices(delta)
        return self.values_of(G, chunk)

    def values_of(self, G: np.ndarray, chunk: int = 16) -> np.ndarray:
        """Objective (B,) of left perturbations ``G`` (B, 4, 4) of ``T_base``."""
        return self._evaluate(G, chunk, per_frame=False)

    def per_frame_values(self, G: np.ndarray, chunk: int = 16) -> np.ndarray:
        """Each frame's score ``J_f`` (B, frames) of left perturbations ``G`` (B, 4, 4)."""
        return self._evaluate(G, chunk, per_frame=True)

    def _evaluate(self, G: np.ndarray, chunk: int, per_frame: bool) -> np.ndarray:
        G = np.asarray(G, dtype=np.float64).reshape(-1, 4, 4)
        B = G.shape[0]
        self.evaluations += B
        out = np.zeros((B, self.n_frames)) if per_frame else np.zeros(B)
        if self._w.size == 0:
            return out
        threads = parallel.threads() if B * self._w.size >= PARALLEL_MIN_WORK else 1
        step = min(chunk, -(-B // threads))   # spans of <= ``chunk``, enough for every thread
        spans = [(s0, min(s0 + step, B)) for s0 in range(0, B, step)]
        if threads > 1 and len(spans) > 1:
            list(parallel.pool(threads).map(
                lambda span: self._evaluate_span(G, span, per_frame, out), spans))
        else:
            for span in spans:
                self._evaluate_span(G, span, per_frame, out)
        return out

    def _evaluate_span(self, G: np.ndarray, span: tuple[int, int], per_frame: bool,
                       out: np.ndarray) -> None:
        """Write the values of candidates ``G[span[0]:span[1]]`` into ``out`` (same rows)."""
        Gb = G[span[0]:span[1]]
        if self._K_level is not None:
            # one camera: each candidate's projection K_l·G is one 3×4 matrix; float32 keeps
            # ~1e-4 px at these image sizes and halves the memory the (candidates × points)
            # arrays pass through
            P = (self._K_level[None] @ Gb[:, :3, :]).astype(np.float32)          # (b, 3, 4)
            q = self._p32[None] @ P[:, :, :3].transpose(0, 2, 1) + P[:, None, :, 3]
            z = q[..., 2]
            front = z > 1e-3
            inv = 1.0 / np.where(front, z, np.float32(1.0))
            u = q[..., 0] * inv
            v = q[..., 1] * inv
        else:
            pc = self._p[None] @ Gb[:, :3, :3].transpose(0, 2, 1) + Gb[:, None, :3, 3]
            z = pc[..., 2]
            front = z > 1e-3
            inv = 1.0 / np.where(front, z, 1.0)
            x = pc[..., 0] * inv
            y = pc[..., 1] * inv
            u = self._fx * x + self._skew * y + self._cx
            v = self._fy * y + self._cy
        self._look_up(u, v, front, span[0], per_frame, out)

    def _look_up(self, u: np.ndarray, v: np.ndarray, front: np.ndarray, s0: int, per_frame: bool,
                 out: np.ndarray) -> None:
        """Sum the maps' bilinear values at level pixels ``u, v`` (b, M) into ``out[s0:s0+b]``.

        Points behind the camera (not ``front``) or outside the map count 0; each point weighs
        its frame-normalised weight. Index arithmetic in ``self._base``'s integer type.
        """
        W = self.width
        W1, H1 = self.width - 1, self.height - 1
        inside = front & (u >= 0) & (u <= W1) & (v >= 0) & (v <= H1)
        np.clip(u, 0, W1, out=u)
        np.clip(v, 0, H1, out=v)
        ints = self._base.dtype
        u0 = np.minimum(u.astype(ints), W1 - 1)
        v0 = np.minimum(v.astype(ints), H1 - 1)
        du = u - u0.astype(u.dtype)          # (float32 − int32 would promote to float64)
        dv = v - v0.astype(v.dtype)
        i00 = self._base + v0 * ints.type(W) + u0
        M = self._maps
        a = M.take(i00).astype(np.float32)
        b = M.take(i00 + 1).astype(np.float32)
        c = M.take(i00 + W).astype(np.float32)
        d = M.take(i00 + (W + 1)).astype(np.float32)
        val = (a + (b - a) * du) * (1 - dv) + (c + (d - c) * du) * dv
        val *= inside
        val *= self._w255
        n = u.shape[0]
        if per_frame:
            F = self.n_frames
            key = np.arange(n)[:, None] * F + self._owner[None]
            out[s0:s0 + n] = np.bincount(key.ravel(), weights=val.ravel(),
                                         minlength=n * F).reshape(n, F)
        else:
            out[s0:s0 + n] = val.sum(axis=1, dtype=np.float64)
