"""Point-cloud grouping of the point encoder: FPS centres, kNN neighbourhoods, chain order.

No parameters; numpy (CPU) and torch backends with identical results (numerics as
``../shared/fixtures/README.md`` section 2): ``farthest_point_sample`` picks G centres,
``knn_indices`` takes each centre's k nearest input points, ``chain_order`` orders the groups by
a greedy nearest-neighbour chain; :func:`group_points` combines them (neighbourhood = neighbour
xyz − centre xyz, the centre is the FPS seed point).
"""
from __future__ import annotations

import os

import numpy as np
import torch

__all__ = [
    "farthest_point_sample",
    "knn_indices",
    "chain_order",
    "group_points",
]

_FPS_INIT = 1e10


def _fps_numpy(xyz: np.ndarray, n_samples: int) -> np.ndarray:
    """FPS on a (B, N, 3) float32 array; per iteration six vector ops on planar (3, B, N) data."""
    B, N, _ = xyz.shape
    P = np.ascontiguousarray(xyz.transpose(2, 0, 1), dtype=np.float32)  # (3, B, N)
    T = np.empty_like(P)
    t = np.empty((B, N), dtype=np.float32)
    dist = np.full((B, N), _FPS_INIT, dtype=np.float32)
    out = np.empty((B, n_samples), dtype=np.int64)
    rows = np.arange(B)
    far = np.zeros(B, dtype=np.int64)
    for i in range(n_samples):
        out[:, i] = far
        np.subtract(P, P[:, rows, far][:, :, None], out=T)
        np.multiply(T, T, out=T)
        np.add(T[0], T[1], out=t)  # squared distance accumulated x, then y, then z, in float32
        t += T[2]
        np.minimum(dist, t, out=dist)
        far = dist.argmax(axis=1)  # first maximum on ties
    return out


def _fps_torch(xyz: torch.Tensor, n_samples: int) -> torch.Tensor:
    """Run the same algorithm in torch ops (for non-CPU tensors)."""
    B, N, _ = xyz.shape
    planar = xyz.permute(2, 0, 1).contiguous()  # (3, B, N)
    dist = torch.full((B, N), _FPS_INIT, dtype=torch.float32, device=xyz.device)
    t = torch.empty_like(dist)
    u = torch.empty_like(dist)
    out = torch.empty(B, n_samples, dtype=torch.long, device=xyz.device)
    far = torch.zeros(B, 1, dtype=torch.long, device=xyz.device)
    for i in range(n_samples):
        out[:, i:i + 1] = far
        c = planar.gather(2, far.unsqueeze(0).expand(3, B, 1))  # (3, B, 1)
        torch.sub(planar[0], c[0], out=t)
        t.mul_(t)
        torch.sub(planar[1], c[1], out=u)
        t.add_(u.mul_(u))  # separate multiply and add (no FMA), as the numpy path
        torch.sub(planar[2], c[2], out=u)
        t.add_(u.mul_(u))
        torch.minimum(dist, t, out=dist)
        far = dist.argmax(dim=1, keepdim=True)
    return out


def farthest_point_sample(xyz: torch.Tensor, n_samples: int, backend: str = "auto") -> torch.Tensor:
    """Farthest point sampling: (B, N, 3) → indices (B, n_samples) int64, in selection order.

    Starts at index 0; keeps the running minimum (initial 1e10) of float32 squared distances
    (accumulated x, y, z) to the chosen set; the next index is the argmax, ties to the lowest
    index. ``backend`` is "numpy" (CPU, lowest per-iteration overhead), "torch", or "auto"
    (numpy for CPU tensors).
    """
    if xyz.dim() != 3 or xyz.shape[-1] != 3:
        raise ValueError(f"xyz must be (B, N, 3), got {tuple(xyz.shape)}")
    B, N, _ = xyz.shape
    if not 1 <= n_samples <= N:
        raise ValueError(f"cannot sample {n_samples} of {N} points")
    xyz = xyz.detach().to(torch.float32)
    if backend == "auto":
        backend = "numpy" if xyz.device.type == "cpu" else "torch"
    if backend == "numpy":
        return torch.from_numpy(_fps_numpy(xyz.cpu().numpy(), n_samples)).to(xyz.device)
    if backend == "torch":
        return _fps_torch(xyz, n_samples)
    raise ValueError(f"unknown backend {backend!r}")


def _squared_distances(query: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """(B, G, 3), (B, N, 3) → (B, G, N) float32, sum of (q − r)² accumulated x, y, z."""
    q = query.to(torch.float32)
    r = ref.to(torch.float32).transpose(1, 2)  # (B, 3, N)
    d = (q[:, :, 0:1] - r[:, 0:1, :]).square_()
    u = torch.sub(q[:, :, 1:2], r[:, 1:2, :])
    d.add_(u.square_())  # separate square and add (no FMA): (dx² + dy²) + dz²
    torch.sub(q[:, :, 2:3], r[:, 2:3, :], out=u)
    d.add_(u.square_())
    return d


_KNN_POOL: dict = {}


def _knn_numpy(query: np.ndarray, ref: np.ndarray, k: int, workers: int = 1) -> np.ndarray:
    """Run :func:`knn_indices` on float32 arrays.

    The same distances (x, then y, then z, float32, no FMA), a partial selection of the k + 1
    nearest, then an exact (distance, index) sort.

    With ``workers`` > 1 the query rows are split over that many threads (numpy releases the
    GIL in these loops; each row's result does not depend on the split).
    """
    B, G, _ = query.shape
    if workers > 1 and G >= 2 * workers and G * ref.shape[1] >= (1 << 18):
        from concurrent.futures import ThreadPoolExecutor
        key = (workers, os.getpid())  # a pool inherited through fork has no threads
        pool = _KNN_POOL.get(key)
        if pool is None:
            pool = _KNN_POOL[key] = ThreadPoolExecutor(workers, thread_name_prefix="knn")
        bounds = np.linspace(0, G, workers + 1).astype(int)
        parts = pool.map(lambda ab: _knn_numpy(query[:, ab[0]:ab[1]], ref, k),
                         zip(bounds[:-1], bounds[1:]))
        return np.concatenate(list(parts), axis=1)
    N = ref.shape[1]
    P = np.ascontiguousarray(ref.transpose(0, 2, 1))  # (B, 3, N)
    kk = min(k + 1, N)
    out = np.empty((B, G, k), dtype=np.int64)
    d = np.empty((G, N), dtype=np.float32)
    u = np.empty_like(d)
    for b in range(B):
        q = query[b]
        np.subtract(q[:, 0:1], P[b, 0:1], out=d)
        np.multiply(d, d, out=d)
        np.subtract(q[:, 1:2], P[b, 1:2], out=u)
        np.multiply(u, u, out=u)
        np.add(d, u, out=d)
        np.subtract(q[:, 2:3], P[b, 2:3], out=u)
        np.multiply(u, u, out=u)
        np.add(d, u, out=d)
        sel = (np.argpartition(d, kk - 1, axis=1)[:, :kk] if kk < N
               else np.tile(np.arange(N), (G, 1)))
        vals = np.take_along_axis(d, sel, axis=1)
        order = np.lexsort((sel, vals), axis=-1)  # by distance, ties by index
        sel = np.take_along_axis(sel, order, axis=1)
        vals = np.take_along_axis(vals, order, axis=1)
        if kk > k:  # an unselected point as near as the k-th: a stable full sort of that row
            for g in np.flatnonzero(vals[:, k - 1] == vals[:, k]):
                sel[g, :k] = np.argsort(d[g], kind="stable")[:k]
        out[b] = sel[:, :k]
    return out


def knn_indices(query: torch.Tensor, ref: torch.Tensor, k: int,
                backend: str = "auto") -> torch.Tensor:
    """Find the k nearest reference points of every query: (B, G, 3), (B, N, 3) → (B, G, k) int64.

    Ascending squared distance; equal distances are ordered by index (lower first), also at the
    k-th/(k+1)-th boundary — the result equals a stable ascending sort truncated to k.
    ``backend``: "numpy" (partial selection; about 2× faster on a CPU), "torch" (top-k), or
    "auto" (numpy for CPU tensors); both give identical indices.
    """
    N = ref.shape[1]
    if not 1 <= k <= N:
        raise ValueError(f"cannot take {k} neighbours of {N} points")
    if backend == "auto":
        backend = "numpy" if query.device.type == "cpu" and ref.device.type == "cpu" else "torch"
    if backend == "numpy":
        q = query.detach().to(torch.float32).cpu().numpy()
        r = ref.detach().to(torch.float32).cpu().numpy()
        return torch.from_numpy(_knn_numpy(q, r, k, torch.get_num_threads())).to(query.device)
    if backend != "torch":
        raise ValueError(f"unknown backend {backend!r}")
    with torch.no_grad():
        d = _squared_distances(query, ref)
        kk = min(k + 1, N)  # one extra to detect a tie across the k-th/(k+1)-th boundary
        vals, idx = d.topk(kk, dim=-1, largest=False, sorted=True)
        boundary_tie = (vals[..., k - 1] == vals[..., k]) if kk > k else None
        vals, idx = vals[..., :k], idx[..., :k]
        # Ties inside the selection: re-sort by (distance, index).
        if bool((vals[..., 1:] == vals[..., :-1]).any()):
            idx, perm = idx.sort(dim=-1)
            vals = vals.gather(-1, perm)
            vals, perm = vals.sort(dim=-1, stable=True)
            idx = idx.gather(-1, perm)
        # An unselected point as near as the k-th: exact (stable full sort) for those rows.
        if boundary_tie is not None and bool(boundary_tie.any()):
            rows = boundary_tie.nonzero(as_tuple=True)
            idx = idx.clone()
            idx[rows] = d[rows].sort(dim=-1, stable=True)[1][:, :k]
    return idx


def chain_order(centers: torch.Tensor, backend: str = "auto") -> torch.Tensor:
    """Greedy nearest-neighbour chain over the centres: (B, G, 3) → permutation (B, G) int64.

    Starts at group 0; each next element is the not-yet-visited centre nearest (squared
    Euclidean distance, argmin, ties to the lowest index) to the previous one. (The reference
    calls this "Morton sorting".) ``backend``: "numpy", "torch" or "auto" (numpy on CPU).
    """
    B, G, _ = centers.shape
    if backend == "auto":
        backend = "numpy" if centers.device.type == "cpu" else "torch"
    if backend not in ("numpy", "torch"):
        raise ValueError(f"unknown backend {backend!r}")
    with torch.no_grad():
        d = _squared_distances(centers, centers)
        if backend == "numpy":
            D = d.cpu().numpy().copy()
            rows = np.arange(B)
            order = np.empty((B, G), dtype=np.int64)
            cur = np.zeros(B, dtype=np.int64)
            order[:, 0] = 0
            for i in range(1, G):
                D[rows, :, cur] = np.inf  # mark visited
                cur = D[rows, cur].argmin(axis=1)
                order[:, i] = cur
            return torch.from_numpy(order).to(centers.device)
        rows = torch.arange(B, device=centers.device)
        order = torch.zeros(B, G, dtype=torch.long, device=centers.device)
        cur = torch.zeros(B, dtype=torch.long, device=centers.device)
        for i in range(1, G):
            d[rows, :, cur] = float("inf")
            cur = d[rows, cur].argmin(dim=1)
            order[:, i] = cur
        return order


def group_points(points: torch.Tensor, num_groups: int, group_size: int):
    """Group a point cloud: (B, N, 3) → (neighborhood, centers, fps_idx, knn_idx, order).

    - ``fps_idx`` (B, G): FPS indices into ``points``, selection order.
    - ``knn_idx`` (B, G, k): neighbour indices, groups in FPS order, ascending distance.
    - ``order`` (B, G): chain order; final group j is FPS group ``order[:, j]``.
    - ``centers`` (B, G, 3) = points[fps_idx[order]] (chain order).
    - ``neighborhood`` (B, G, k, 3) = neighbours − centre, chain order.
    """
    if points.dim() != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")
    B, N, _ = points.shape
    if N < group_size:
        raise ValueError(f"need at least group_size={group_size} points, got {N}")
    fps_idx = farthest_point_sample(points, num_groups)
    rows = torch.arange(B, device=points.device)[:, None]
    fps_centers = points[rows, fps_idx]  # (B, G, 3), FPS order
    knn_idx = knn_indices(fps_centers, points, group_size)
    order = chain_order(fps_centers)
    centers = fps_centers[rows, order]
    neighbors = points[rows[:, :, None], knn_idx[rows, order]]  # (B, G, k, 3)
    neighborhood = neighbors - centers.unsqueeze(2)
    return neighborhood, centers, fps_idx, knn_idx, order
