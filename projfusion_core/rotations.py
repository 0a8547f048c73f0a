"""Rotations and rigid transforms in numpy float64: what the ROS side and the LiDAR tools need.

The same formulas, series and branches as the torch functions of :mod:`projfusion_core.geometry`
(which re-exports these; ``test_geometry`` holds each to its torch twin), without torch: the
bag tools, the conversions of ROS messages and the motion compensation import only numpy, so
``make_bag``, ``projfusion-play`` and ``--help`` start without loading torch.

Conventions as in :mod:`projfusion_core.geometry`: twists ``[ω (rad), v (m)]``, rotation first;
quaternions ``(x, y, z, w)`` with ``w ≥ 0`` on output; Euler ``R = Rz(c)·Ry(b)·Rx(a)``.
"""
from __future__ import annotations

import numpy as np

__all__ = ["NON_FINITE", "rigidity_problem", "quaternion_from_matrix_np",
           "matrix_from_quaternion_np", "so3_exp_np", "so3_log_np", "so3_left_jacobian_inv_np",
           "se3_exp_np", "se3_log_np", "se3_inverse_np", "euler_xyz_from_matrix_np"]

# the thresholds of projfusion_core.geometry (Taylor series below θ = 0.01; so3_log's θ/sin θ
# series below sin θ = 1e-3)
_TAYLOR_THETA = 1e-2
_LOG_SMALL_SIN = 1e-3


def _hat_np(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices (..., 3, 3) of ``w`` (..., 3): ``hat(w) @ p = w × p``."""
    W = np.zeros(w.shape[:-1] + (3, 3))
    W[..., 0, 1], W[..., 0, 2], W[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    W[..., 1, 0], W[..., 2, 0], W[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return W


def _sinc_coeffs_np(w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return sin θ/θ, (1 − cos θ)/θ², (θ − sin θ)/θ³ of θ = ‖w‖ (series below θ = 0.01)."""
    t2 = np.einsum("...i,...i->...", w, w)
    small = t2 < _TAYLOR_THETA ** 2
    th = np.sqrt(np.where(small, 1.0, t2))
    s = np.sin(th)
    half = np.sin(0.5 * th)
    t4 = t2 * t2
    sinc1 = np.where(small, 1.0 - t2 / 6.0 + t4 / 120.0 - t4 * t2 / 5040.0, s / th)
    sinc2 = np.where(small, 0.5 - t2 / 24.0 + t4 / 720.0 - t4 * t2 / 40320.0,
                     2.0 * half * half / (th * th))
    sinc3 = np.where(small, 1.0 / 6.0 - t2 / 120.0 + t4 / 5040.0 - t4 * t2 / 362880.0,
                     (th - s) / (th * th * th))
    return sinc1, sinc2, sinc3


#: :func:`rigidity_problem`'s answer for a matrix with NaN or infinite entries
NON_FINITE = "contains non-finite values"


def rigidity_problem(T, rotation_tol: float = 1e-3, row_tol: float = 1e-6) -> str | None:
    """Say what keeps ``T`` from being a 4×4 rigid transform; ``None`` if it is one.

    Rigid: finite, bottom row (0, 0, 0, 1) within ``row_tol``, rotation block orthonormal within
    ``rotation_tol`` (max |RᵀR − I|) with det +1. The answer is a phrase such as "has shape
    (3, 3); expected 4×4", for messages that name the matrix first.
    """
    try:
        M = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        return f"is not a matrix: {exc}"
    if M.shape != (4, 4):
        return f"has shape {M.shape}; expected 4×4"
    if not np.all(np.isfinite(M)):
        return NON_FINITE
    if not np.allclose(M[3], [0, 0, 0, 1], rtol=0, atol=row_tol):
        return f"has bottom row {M[3].tolist()}; expected [0, 0, 0, 1]"
    R = M[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > rotation_tol or np.linalg.det(R) <= 0:
        return "has a rotation block that is not a proper rotation (orthonormal, det +1)"
    return None


def quaternion_from_matrix_np(R: np.ndarray) -> np.ndarray:
    """Return the unit quaternion ``(x, y, z, w)`` (..., 4), ``w ≥ 0``, of rotations (..., 3, 3).

    Shepperd's method: of the four algebraically equivalent formulas, each rotation uses the one
    with the largest pivot, so the result is accurate for every rotation. numpy float64.
    """
    r = np.asarray(R, dtype=np.float64)[..., :3, :3]
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    # candidate k uses pivot 4·q_k² (q ordered x, y, z, w)
    piv = np.stack((1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22,
                    1 + m00 + m11 + m22), -1)
    d21 = r[..., 2, 1] - r[..., 1, 2]
    d02 = r[..., 0, 2] - r[..., 2, 0]
    d10 = r[..., 1, 0] - r[..., 0, 1]
    s01 = r[..., 0, 1] + r[..., 1, 0]
    s02 = r[..., 0, 2] + r[..., 2, 0]
    s12 = r[..., 1, 2] + r[..., 2, 1]
    cands = np.stack((np.stack((piv[..., 0], s01, s02, d21), -1),
                      np.stack((s01, piv[..., 1], s12, d02), -1),
                      np.stack((s02, s12, piv[..., 2], d10), -1),
                      np.stack((d21, d02, d10, piv[..., 3]), -1)), -2)  # candidate k = 4·q_k·q
    k = piv.argmax(-1)
    q = np.take_along_axis(cands, k[..., None, None], -2)[..., 0, :]
    q = q / np.sqrt(np.maximum((q * q).sum(-1, keepdims=True), np.finfo(np.float64).tiny))
    return np.where(q[..., 3:] < 0, -q, q)


def matrix_from_quaternion_np(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) of quaternions ``(x, y, z, w)`` (..., 4), normalised first.

    numpy float64. Raises ``ValueError`` unless every quaternion has 4 finite components and a
    norm above 1e-12.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,) or not np.all(np.isfinite(q)):
        raise ValueError(f"quaternion: expected 4 finite values (x, y, z, w), got {q.tolist()}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("quaternion has zero norm; expected a unit quaternion (x, y, z, w)")
    x, y, z, w = np.moveaxis(q / n, -1, 0)
    rows = ((1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
            (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
            (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)))
    return np.stack([np.stack(row, -1) for row in rows], -2)


def so3_exp_np(w) -> np.ndarray:
    """Return :func:`so3_exp` in numpy float64, (..., 3) → (..., 3, 3): same formula and series.

    In numpy, not through torch: the refinement calls it for a dozen candidates at a time, where
    torch's per-operation dispatch cost ~0.4 ms a call (``test_geometry`` holds it to the torch
    version).
    """
    w = np.array(w, dtype=np.float64)
    s1, s2, _ = _sinc_coeffs_np(w)
    W = _hat_np(w)
    return np.eye(3) + s1[..., None, None] * W + s2[..., None, None] * (W @ W)


def so3_log_np(R) -> np.ndarray:
    """Return :func:`so3_log` in numpy float64, (..., 3, 3) → (..., 3), radians: same branches.

    (In numpy for the reason :func:`so3_exp_np` gives.)
    """
    R = np.array(R, dtype=np.float64)
    a = 0.5 * np.stack((R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                        R[..., 1, 0] - R[..., 0, 1]), -1)
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    s2 = np.einsum("...i,...i->...", a, a)
    s = np.sqrt(s2)
    theta = np.arctan2(s, c)
    tiny = s2 < _LOG_SMALL_SIN ** 2
    ratio = np.where(tiny, 1.0 + s2 / 6.0 + 3.0 * s2 * s2 / 40.0,
                     theta / np.where(tiny, 1.0, s))
    w_small = a * ratio[..., None]
    # cos θ < 0: the axis from the symmetric part, the column of its largest diagonal
    B = 0.5 * (R + np.swapaxes(R, -1, -2)) - c[..., None, None] * np.eye(3)
    k = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
    col = np.take_along_axis(B, k[..., None, None].repeat(3, axis=-2), axis=-1)[..., 0]
    n = col / np.sqrt(np.maximum(np.einsum("...i,...i->...", col, col),
                                 np.finfo(np.float64).tiny))[..., None]
    sign = np.where(np.einsum("...i,...i->...", n, a) < 0, -1.0, 1.0)
    w_large = n * (sign * theta)[..., None]
    return np.where((c < 0)[..., None], w_large, w_small)


def so3_left_jacobian_inv_np(w) -> np.ndarray:
    """Inverse left Jacobian ``I − W/2 + c·W²``, ``c = (1 − (θ/2)·cot(θ/2))/θ²`` (θ < 2π).

    (..., 3) → (..., 3, 3); the series ``1/12 + θ²/720 + θ⁴/30240`` below θ = 0.01.
    """
    w = np.array(w, dtype=np.float64)
    t2 = np.einsum("...i,...i->...", w, w)
    small = t2 < _TAYLOR_THETA ** 2
    th = np.sqrt(np.where(small, 1.0, t2))
    half = 0.5 * th
    c = np.where(small, 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0,
                 (1.0 - half * np.cos(half) / np.sin(half)) / (th * th))
    W = _hat_np(w)
    return np.eye(3) - 0.5 * W + c[..., None, None] * (W @ W)


def se3_exp_np(xi) -> np.ndarray:
    """4×4 transforms (..., 4, 4) of twists ``xi = [ω (rad), v (m)]`` (..., 6).

    ``R = I + sinc1·W + sinc2·W²``, ``t = (I + sinc2·W + sinc3·W²)·v``.
    """
    xi = np.array(xi, dtype=np.float64)
    w, v = xi[..., :3], xi[..., 3:]
    s1, s2, s3 = _sinc_coeffs_np(w)
    W = _hat_np(w)
    W2 = W @ W
    eye = np.eye(3)
    out = np.zeros(xi.shape[:-1] + (4, 4))
    out[..., :3, :3] = eye + s1[..., None, None] * W + s2[..., None, None] * W2
    V = eye + s2[..., None, None] * W + s3[..., None, None] * W2
    out[..., :3, 3] = (V @ v[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def se3_log_np(T) -> np.ndarray:
    """Twists ``[ω (rad), v (m)]`` (..., 6) of transforms (..., 4, 4), rotations up to π."""
    T = np.array(T, dtype=np.float64)
    w = so3_log_np(T[..., :3, :3])
    v = (so3_left_jacobian_inv_np(w) @ T[..., :3, 3][..., None])[..., 0]
    return np.concatenate((w, v), -1)


def euler_xyz_from_matrix_np(R) -> np.ndarray:
    """Extrinsic x-y-z Euler angles ``[a, b, c]`` (..., 3), radians, ``R = Rz(c)·Ry(b)·Rx(a)``.

    ``a, c ∈ (−π, π]``, ``b ∈ [−π/2, π/2]``; at gimbal lock ``c = 0`` and ``a`` takes the rest.
    """
    R = np.array(R, dtype=np.float64)
    r00, r10, r20 = R[..., 0, 0], R[..., 1, 0], R[..., 2, 0]
    cb2 = r00 * r00 + r10 * r10
    lock = cb2 < (16 * np.finfo(np.float64).eps) ** 2
    cb = np.sqrt(np.where(lock, 1.0, cb2))
    b = np.arctan2(-r20, np.where(lock, 0.0, cb))
    sb = np.where(r20 < 0, 1.0, -1.0)
    a = np.where(lock, np.arctan2(sb * R[..., 0, 1], sb * R[..., 0, 2]),
                 np.arctan2(R[..., 2, 1], R[..., 2, 2]))
    c = np.where(lock, 0.0, np.arctan2(r10, r00))
    return np.stack((a, b, c), -1)


def se3_inverse_np(T) -> np.ndarray:
    """Return the inverse ``[Rᵀ, −Rᵀ t]`` of rigid (..., 4, 4) transforms, numpy float64."""
    T = np.asarray(T, dtype=np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3][..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out
