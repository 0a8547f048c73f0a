"""Rigid-body geometry for camera–LiDAR extrinsics.

SO(3)/SE(3), Euler, quaternions, projection, errors.

Conventions (see DESIGN.md "Conventions"):

* ``T_cl`` is a 4×4 homogeneous transform LiDAR → camera optical frame: ``p_c = R·p_l + t``
  (metres). Transforms are named ``T_<to><from>``.
* A twist ``xi = [ω (rad, 3), v (m, 3)]`` — rotation first. ``se3_exp(xi) = [[R, V·v], [0, 1]]``
  with ``R = exp(ω^)`` and ``V`` the left Jacobian of SO(3). Refinement updates multiply on the
  left: ``T ← se3_exp(xi) · T``.
* Batched torch functions work on trailing dimensions (``(..., 3)``, ``(..., 6)``, ``(..., 3, 3)``,
  ``(..., 4, 4)``), in float32 or float64, on any device, and are differentiable (no in-place
  writes, no NaN gradients at θ = 0). Functions with the suffix ``_np`` are their float64
  numpy twins (:mod:`projfusion_core.rotations`, without torch, re-exported here).
* Euler angles: ``matrix_from_euler_xyz([a, b, c]) = Rz(c)·Ry(b)·Rx(a)``, i.e. rotations about the
  fixed x, then y, then z axes — what scipy calls extrinsic ``"xyz"``
  (``Rotation.from_euler("xyz", [a, b, c])``). ``euler_xyz_from_matrix`` inverts it with
  ``b ∈ [-π/2, π/2]``.
* Quaternions are ``(x, y, z, w)`` with ``w ≥ 0`` on output.
"""
from __future__ import annotations

from typing import Iterable, Mapping, Sequence

import numpy as np
import torch

# the numpy float64 twins (no torch in them), re-exported here
from .rotations import (  # noqa: F401
    euler_xyz_from_matrix_np, matrix_from_quaternion_np, NON_FINITE, quaternion_from_matrix_np,
    rigidity_problem, se3_exp_np, se3_inverse_np, se3_log_np, so3_exp_np, so3_left_jacobian_inv_np,
    so3_log_np)

Tensor = torch.Tensor

# Below this angle (rad) the closed forms of sinc1/sinc2/sinc3 and of the inverse left Jacobian
# are replaced by Taylor series. 0.01 is what the reference implementation uses; the series kept
# here are accurate to < 1e-17 at θ = 0.01, so float64 loses nothing, and in float32 the series
# avoid the (1 − cos θ) and (θ − sin θ) cancellations where they hurt most.
_TAYLOR_THETA = 1e-2
# so3_log: below this |sin θ| (with cos θ > 0) θ/sin θ is evaluated as a series in sin²θ.
_LOG_SMALL_SIN = 1e-3


# ---------------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------------

def _eye(n: int, like: Tensor) -> Tensor:
    return torch.eye(n, dtype=like.dtype, device=like.device)


def hat(w: Tensor) -> Tensor:
    """Skew-symmetric matrix of ``w`` (..., 3) → (..., 3, 3).

    So that ``hat(w) @ p = w × p``: ``hat(w) = [[0, −w3, w2], [w3, 0, −w1], [−w2, w1, 0]]``.
    """
    w1, w2, w3 = w.unbind(-1)
    z = torch.zeros_like(w1)
    return torch.stack(
        (
            torch.stack((z, -w3, w2), -1),
            torch.stack((w3, z, -w1), -1),
            torch.stack((-w2, w1, z), -1),
        ),
        -2,
    )


def vee(W: Tensor) -> Tensor:
    """Inverse of :func:`hat` for (..., 3, 3) → (..., 3), using the antisymmetric part of ``W``."""
    return 0.5 * torch.stack(
        (W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]), -1
    )


def _theta_sq(w: Tensor) -> Tensor:
    return (w * w).sum(-1)


def _safe_theta(theta2: Tensor, small: Tensor) -> Tensor:
    """θ = sqrt(θ²) where not ``small``; 1 elsewhere.

    (The 1 keeps the unused branch finite for autograd.)
    """
    return torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))


def _sinc_coeffs(w: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """sinc1 = sin θ/θ, sinc2 = (1 − cos θ)/θ², sinc3 = (θ − sin θ)/θ³ for θ = ‖w‖, each (...)."""
    t2 = _theta_sq(w)
    small = t2 < _TAYLOR_THETA**2
    th = _safe_theta(t2, small)
    s = torch.sin(th)
    half = torch.sin(0.5 * th)
    sinc1 = s / th
    sinc2 = 2.0 * half * half / (th * th)  # (1 − cos θ)/θ² without the cancellation
    sinc3 = (th - s) / (th * th * th)
    t4 = t2 * t2
    sinc1_s = 1.0 - t2 / 6.0 + t4 / 120.0 - t4 * t2 / 5040.0
    sinc2_s = 0.5 - t2 / 24.0 + t4 / 720.0 - t4 * t2 / 40320.0
    sinc3_s = 1.0 / 6.0 - t2 / 120.0 + t4 / 5040.0 - t4 * t2 / 362880.0
    return (
        torch.where(small, sinc1_s, sinc1),
        torch.where(small, sinc2_s, sinc2),
        torch.where(small, sinc3_s, sinc3),
    )


# ---------------------------------------------------------------------------------------------
# SO(3)
# ---------------------------------------------------------------------------------------------

def so3_exp(w: Tensor) -> Tensor:
    """Rotation matrix (..., 3, 3) of the rotation vector ``w`` (..., 3) in radians (Rodrigues).

    ``R = I + sinc1·W + sinc2·W²`` with ``W = hat(w)``; Taylor series below θ = 0.01.
    """
    s1, s2, _ = _sinc_coeffs(w)
    W = hat(w)
    return _eye(3, w) + s1[..., None, None] * W + s2[..., None, None] * (W @ W)


def so3_left_jacobian(w: Tensor) -> Tensor:
    """Left Jacobian ``V(w) = I + sinc2·W + sinc3·W²`` (..., 3, 3); ``se3_exp`` uses ``t = V·v``."""
    _, s2, s3 = _sinc_coeffs(w)
    W = hat(w)
    return _eye(3, w) + s2[..., None, None] * W + s3[..., None, None] * (W @ W)


def so3_left_jacobian_inv(w: Tensor) -> Tensor:
    """Inverse left Jacobian ``V(w)⁻¹ = I − W/2 + c·W²`` with ``c = (1 − (θ/2)·cot(θ/2))/θ²``.

    Valid for θ = ‖w‖ < 2π (``so3_log`` returns θ ≤ π). Taylor series ``1/12 + θ²/720 + θ⁴/30240``
    below θ = 0.01.
    """
    t2 = _theta_sq(w)
    small = t2 < _TAYLOR_THETA**2
    th = _safe_theta(t2, small)
    half = 0.5 * th
    c = (1.0 - half * torch.cos(half) / torch.sin(half)) / (th * th)
    c_s = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0
    c = torch.where(small, c_s, c)
    W = hat(w)
    return _eye(3, w) - 0.5 * W + c[..., None, None] * (W @ W)


def so3_log(R: Tensor) -> Tensor:
    """Rotation vector (..., 3), radians, θ ∈ [0, π], of a rotation matrix ``R`` (..., 3, 3).

    θ = atan2(‖a‖, (tr R − 1)/2) with ``a = vee(R − Rᵀ)/2 = sin θ·n``. For cos θ ≥ 0 the axis comes
    from ``a`` (θ/sin θ by a series below sin θ = 1e-3). For cos θ < 0 (θ > π/2, including θ → π
    where ``a`` vanishes) the axis comes from the symmetric part
    ``(R + Rᵀ)/2 − cos θ·I = (1 − cos θ)·n nᵀ`` — its column with the largest diagonal, sign
    chosen to agree with ``a``. At exactly θ = π the sign of the axis is arbitrary.
    """
    a = vee(R)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    c = 0.5 * (tr - 1.0)
    s2 = _theta_sq(a)
    pos = s2 > 0
    s = torch.where(pos, torch.sqrt(torch.where(pos, s2, torch.ones_like(s2))),
                    torch.zeros_like(s2))
    theta = torch.atan2(s, c)
    # cos θ ≥ 0 branch: ω = a·θ/sin θ; for tiny sin θ, θ/sin θ = asin(s)/s = 1 + s²/6 + 3s⁴/40 + ...
    tiny = s2 < _LOG_SMALL_SIN**2
    ratio = torch.where(tiny, 1.0 + s2 / 6.0 + 3.0 * s2 * s2 / 40.0,
                        theta / torch.where(tiny, torch.ones_like(s), s))
    w_small = a * ratio[..., None]
    # cos θ < 0 branch: axis from the symmetric part.
    B = 0.5 * (R + R.transpose(-1, -2)) - c[..., None, None] * _eye(3, R)
    diag = torch.diagonal(B, dim1=-2, dim2=-1)
    k = diag.argmax(-1)
    col = torch.gather(B, -1, k[..., None, None].expand(*B.shape[:-1], 1)).squeeze(-1)
    col_norm = torch.sqrt((col * col).sum(-1).clamp_min(torch.finfo(R.dtype).tiny))
    n = col / col_norm[..., None]
    sign = torch.where((n * a).sum(-1) < 0, -torch.ones_like(c), torch.ones_like(c))
    w_large = n * (sign * theta)[..., None]
    return torch.where((c < 0)[..., None], w_large, w_small)


# ---------------------------------------------------------------------------------------------
# SE(3)
# ---------------------------------------------------------------------------------------------

def _compose_rt(R: Tensor, t: Tensor) -> Tensor:
    top = torch.cat((R, t[..., None]), -1)
    bottom = torch.zeros(*R.shape[:-2], 1, 4, dtype=R.dtype, device=R.device)
    bottom = bottom + torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=R.dtype, device=R.device)
    return torch.cat((top, bottom), -2)


def se3_exp(xi: Tensor) -> Tensor:
    """4×4 transform (..., 4, 4) of the twist ``xi = [ω (rad), v (m)]`` (..., 6).

    ``R = I + sinc1·W + sinc2·W²``, ``V = I + sinc2·W + sinc3·W²``, ``t = V·v`` with
    sinc1 = sin θ/θ, sinc2 = (1 − cos θ)/θ², sinc3 = (θ − sin θ)/θ³ (Taylor below θ = 0.01) —
    the reference implementation's formula.
    """
    w, v = xi[..., :3], xi[..., 3:]
    s1, s2, s3 = _sinc_coeffs(w)
    W = hat(w)
    W2 = W @ W
    eye3 = _eye(3, xi)
    R = eye3 + s1[..., None, None] * W + s2[..., None, None] * W2
    V = eye3 + s2[..., None, None] * W + s3[..., None, None] * W2
    t = (V @ v[..., None]).squeeze(-1)
    return _compose_rt(R, t)


def se3_log(T: Tensor) -> Tensor:
    """Twist ``[ω (rad), v (m)]`` (..., 6) of a transform (..., 4, 4).

    ``ω = so3_log(R)``, ``v = V(ω)⁻¹·t``; ``se3_exp(se3_log(T)) = T`` for rotation angles up to π.
    """
    R, t = T[..., :3, :3], T[..., :3, 3]
    w = so3_log(R)
    v = (so3_left_jacobian_inv(w) @ t[..., None]).squeeze(-1)
    return torch.cat((w, v), -1)


def se3_inverse(T: Tensor) -> Tensor:
    """Inverse of a rigid transform (..., 4, 4): ``[Rᵀ, −Rᵀ t]`` (exact, no matrix inversion)."""
    Rt = T[..., :3, :3].transpose(-1, -2)
    t = T[..., :3, 3]
    return _compose_rt(Rt, -(Rt @ t[..., None]).squeeze(-1))


def se3_compose(A: Tensor, B: Tensor) -> Tensor:
    """Return ``A @ B`` (..., 4, 4): apply ``B`` first, then ``A`` (``T_ac = T_ab · T_bc``)."""
    return A @ B


def transform_points(T: Tensor, p: Tensor) -> Tensor:
    """Apply ``T`` (..., 4, 4) to points ``p`` (..., N, 3).

    ``R·p + t`` (metres), returns (..., N, 3).
    """
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    return p @ R.transpose(-1, -2) + t[..., None, :]


# ---------------------------------------------------------------------------------------------
# Euler angles and quaternions
# ---------------------------------------------------------------------------------------------

def _rot_axis(angle: Tensor, axis: int) -> Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    o, z = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == 0:
        rows = ((o, z, z), (z, c, -s), (z, s, c))
    elif axis == 1:
        rows = ((c, z, s), (z, o, z), (-s, z, c))
    else:
        rows = ((c, -s, z), (s, c, z), (z, z, o))
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def matrix_from_euler_xyz(angles: Tensor) -> Tensor:
    """Rotation matrix (..., 3, 3) from extrinsic x-y-z Euler angles ``[a, b, c]`` (..., 3).

    Radians: ``R = Rz(c)·Ry(b)·Rx(a)`` (scipy ``Rotation.from_euler("xyz", ...)``).
    """
    a, b, c = angles.unbind(-1)
    return _rot_axis(c, 2) @ _rot_axis(b, 1) @ _rot_axis(a, 0)


def euler_xyz_from_matrix(R: Tensor) -> Tensor:
    """Extrinsic x-y-z Euler angles ``[a, b, c]`` (..., 3), radians, with ``R = Rz(c)·Ry(b)·Rx(a)``.

    ``a, c ∈ (−π, π]``, ``b ∈ [−π/2, π/2]``. At gimbal lock (cos b ≈ 0) ``c`` is set to 0 and the
    whole remaining rotation is put into ``a``.
    """
    r00, r10, r20 = R[..., 0, 0], R[..., 1, 0], R[..., 2, 0]
    cb2 = r00 * r00 + r10 * r10
    eps = torch.finfo(R.dtype).eps
    lock = cb2 < (16 * eps) ** 2
    cb = torch.sqrt(torch.where(lock, torch.ones_like(cb2), cb2))
    b = torch.atan2(-r20, torch.where(lock, torch.zeros_like(cb), cb))
    a = torch.atan2(R[..., 2, 1], R[..., 2, 2])
    c = torch.atan2(r10, r00)
    # gimbal lock: sin b = ±1; R[0,1] = ±sin(a ∓ c), R[0,2] = ±cos(a ∓ c); take c = 0.
    sb = torch.where(r20 < 0, torch.ones_like(r20), -torch.ones_like(r20))
    a_lock = torch.atan2(sb * R[..., 0, 1], sb * R[..., 0, 2])
    a = torch.where(lock, a_lock, a)
    c = torch.where(lock, torch.zeros_like(c), c)
    return torch.stack((a, b, c), -1)


# ---------------------------------------------------------------------------------------------
# camera
# ---------------------------------------------------------------------------------------------

def project_points(points_cam: Tensor, K: Tensor, min_depth: float = 1e-3) -> tuple[Tensor, Tensor]:
    """Pinhole projection of camera-frame points (..., N, 3) (metres).

    ``K`` is (3, 3) or (..., 3, 3). Returns ``uv`` (..., N, 2) in pixels
    (``u = fx·x/z + s·y/z + cx``, ``v = fy·y/z + cy``) and the mask ``valid`` (..., N) =
    ``z > min_depth``. Points failing the mask are projected with depth
    clamped to ``min_depth`` so that ``uv`` stays finite (never NaN); ignore them via the mask.
    """
    z = points_cam[..., 2]
    valid = z > min_depth
    zc = z.clamp_min(min_depth)
    xn = points_cam[..., :2] / zc[..., None]
    uv = xn @ K[..., :2, :2].transpose(-1, -2) + K[..., None, :2, 2]
    return uv, valid


# ---------------------------------------------------------------------------------------------
# calibration errors
# ---------------------------------------------------------------------------------------------

_ERR_KEYS = ("rot_rmse_deg", "rot_mae_deg", "trans_rmse_cm", "trans_mae_cm")


def _as_double_tensor(x) -> Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach().to(device="cpu", dtype=torch.float64)
    return torch.from_numpy(np.array(x, dtype=np.float64))  # a copy: inputs may be read-only views


def calibration_errors(T_pred, T_gt) -> dict[str, np.ndarray]:
    """Per-sample calibration errors of ``T_pred`` against ``T_gt``.

    Each is (4, 4) or (B, 4, 4), torch or numpy; computed in float64.

    ``ΔT = T_pred · T_gt⁻¹``. Returns numpy arrays (a single (4, 4) pair counts as B = 1):

    * ``rot_err_deg`` (B, 3): extrinsic x-y-z Euler angles of ΔR (see
      :func:`euler_xyz_from_matrix`), degrees;
    * ``trans_err_cm`` (B, 3): ΔT's translation, centimetres;
    * ``rot_rmse_deg`` / ``trans_rmse_cm`` (B,): L2 norm of the 3-vector (the paper's "RMSE", not
      divided by 3); ``rot_mae_deg`` / ``trans_mae_cm`` (B,): mean of absolute values;
    * ``L1`` (B,) bool: rot_rmse < 1° and trans_rmse < 2.5 cm; ``L2``: < 2° and < 5 cm. The success
      criteria use the norms (rot_rmse_deg, trans_rmse_cm).
    """
    P = _as_double_tensor(T_pred).reshape(-1, 4, 4)
    G = _as_double_tensor(T_gt).reshape(-1, 4, 4)
    dT = P @ se3_inverse(G)
    rot = torch.rad2deg(euler_xyz_from_matrix(dT[..., :3, :3])).numpy()
    trans = (100.0 * dT[..., :3, 3]).numpy()
    rot_rmse = np.linalg.norm(rot, axis=-1)
    trans_rmse = np.linalg.norm(trans, axis=-1)
    return {
        "rot_err_deg": rot,
        "trans_err_cm": trans,
        "rot_rmse_deg": rot_rmse,
        "rot_mae_deg": np.abs(rot).mean(-1),
        "trans_rmse_cm": trans_rmse,
        "trans_mae_cm": np.abs(trans).mean(-1),
        "L1": (rot_rmse < 1.0) & (trans_rmse < 2.5),
        "L2": (rot_rmse < 2.0) & (trans_rmse < 5.0),
    }


def summarize_errors(errors: Mapping[str, np.ndarray] | Iterable[Mapping[str, np.ndarray]]) -> dict:
    """Aggregate per-sample errors into ``{key: {"mean", "std"}}``.

    For rot_rmse_deg, rot_mae_deg, trans_rmse_cm, trans_mae_cm (std is the POPULATION std,
    ddof = 0), plus ``"L1"`` and ``"L2"`` (fraction of successful samples) and ``"n"`` (number of
    samples).

    ``errors`` is one dict from :func:`calibration_errors` or an iterable of such dicts (scalars or
    arrays per key; they are concatenated). Raises ``ValueError`` if there are no samples.
    """
    dicts: Sequence[Mapping] = [errors] if isinstance(errors, Mapping) else list(errors)
    cat = {k: np.concatenate([np.atleast_1d(np.asarray(d[k], dtype=np.float64)) for d in dicts])
           if dicts else np.zeros(0) for k in (*_ERR_KEYS, "L1", "L2")}
    n = int(cat["rot_rmse_deg"].size)
    if n == 0:
        raise ValueError("summarize_errors: no samples")
    out: dict = {k: {"mean": float(cat[k].mean()), "std": float(cat[k].std())} for k in _ERR_KEYS}
    out["L1"] = float(cat["L1"].mean())
    out["L2"] = float(cat["L2"].mean())
    out["n"] = n
    return out
