"""Extrinsic perturbations (the paper's protocol).

And the reference's perturbation / ground-truth files.

Protocol (``../shared/data/README.md``): per sample, magnitudes ``a ~ U[0, R]`` (R in radians) and
``b ~ U[0, T]`` (metres); each rotation-vector component ``~ U[−a, a]`` and each translation
component ``~ U[−b, b]``; ``G = [exp(ω^) | t]``, stored as its se(3) logarithm
``xi = [ω, V(ω)⁻¹·t]`` so that ``se3_exp(xi) = G``. The initial extrinsic is ``T_init = G · T_gt``.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from projfusion_core.rotations import se3_exp_np, so3_left_jacobian_inv_np

# name → (max rotation in degrees, max translation in metres), as in the paper.
PAPER_RANGES: dict[str, tuple[float, float]] = {
    "r15_t0.15": (15, 0.15),
    "r10_t0.25": (10, 0.25),
    "r10_t0.5": (10, 0.5),
}

PathLike = str | os.PathLike


def sample_perturbation(rng: np.random.Generator, max_rot_deg: float, max_trans_m: float,
                        n: int = 1) -> np.ndarray:
    """Draw ``n`` perturbations per the protocol.

    Returns ``xi`` (n, 6) float64 = ``[ω (rad), v (m)]`` with
    ``se3_exp(xi[i]) = G_i = [exp(ω^) | t]``, ``|ω_k| ≤ a_i ≤ max_rot_deg`` (in radians) and
    ``|t_k| ≤ b_i ≤ max_trans_m``.

    Draw order (fixed, for reproducibility): ``a`` (n), ``b`` (n), ``ω`` (n, 3), ``t`` (n, 3).
    """
    if n < 0:
        raise ValueError(f"sample_perturbation: n must be >= 0, got {n}")
    if max_rot_deg < 0 or max_trans_m < 0:
        raise ValueError("sample_perturbation: ranges must be non-negative, got "
                         f"max_rot_deg={max_rot_deg}, max_trans_m={max_trans_m}")
    a = rng.uniform(0.0, math.radians(max_rot_deg), size=n)
    b = rng.uniform(0.0, float(max_trans_m), size=n)
    w = rng.uniform(-a[:, None], a[:, None], size=(n, 3))
    t = rng.uniform(-b[:, None], b[:, None], size=(n, 3))
    v = (so3_left_jacobian_inv_np(w) @ t[..., None])[..., 0] if n else np.zeros((0, 3))
    return np.concatenate([w, v], axis=-1).astype(np.float64)


def _is_tensor(x) -> bool:
    return type(x).__module__.split(".")[0] == "torch" and hasattr(x, "dtype")


def perturb(T_gt, xi):
    """``T_init = se3_exp(xi) · T_gt``. ``T_gt`` (..., 4, 4), ``xi`` (..., 6), broadcast together.

    Torch tensors in → torch out (dtype of ``T_gt``); anything else → numpy float64.
    """
    if _is_tensor(T_gt) or _is_tensor(xi):       # (torch only where a caller has it)
        import torch
        from projfusion_core.geometry import se3_exp
        T_gt = torch.as_tensor(T_gt)
        xi = torch.as_tensor(xi, dtype=T_gt.dtype, device=T_gt.device)
        return se3_exp(xi) @ T_gt
    return se3_exp_np(np.asarray(xi, dtype=np.float64)) @ np.asarray(T_gt, dtype=np.float64)


def _read_rows(path: PathLike, ncols: int, what: str) -> np.ndarray:
    """Rows of ``ncols`` finite whitespace-separated numbers; blank lines are ignored."""
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii")
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not an ASCII text file ({what})") from e
    rows = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != ncols:
            raise ValueError(f"{path}, line {lineno}: expected {ncols} whitespace-separated "
                             f"numbers ({what}), found {len(fields)} fields: "
                             f"{line.strip()[:80]!r}")
        try:
            vals = [float(f) for f in fields]
        except ValueError:
            raise ValueError(f"{path}, line {lineno}: expected {ncols} numbers ({what}), "
                             f"got {line.strip()[:80]!r}") from None
        if not all(math.isfinite(x) for x in vals):
            raise ValueError(f"{path}, line {lineno}: expected finite numbers ({what}), "
                             f"got {line.strip()[:80]!r}")
        rows.append(vals)
    if not rows:
        raise ValueError(f"{path}: no data lines; expected rows of {ncols} numbers ({what})")
    return np.asarray(rows, dtype=np.float64)


def read_perturbation_file(path: PathLike) -> np.ndarray:
    """Read a perturbation file: one ``ω1 ω2 ω3 v1 v2 v3`` twist (rad, m) per line → (N, 6) float64.

    Raises ``ValueError`` naming the file and line for anything but six finite numbers per line.
    """
    return _read_rows(path, 6, "a twist w1 w2 w3 v1 v2 v3")


def write_perturbation_file(path: PathLike, xi: np.ndarray) -> None:
    """Write twists (N, 6) in the reference format.

    Six ``%.6f`` numbers separated by single spaces, one line per row, each line ending in a
    newline.
    """
    xi = np.asarray(xi, dtype=np.float64)
    if xi.ndim == 1:
        xi = xi[None]
    if xi.ndim != 2 or xi.shape[1] != 6:
        raise ValueError(f"write_perturbation_file: expected an (N, 6) array, got shape {xi.shape}")
    if not np.isfinite(xi).all():
        raise ValueError("write_perturbation_file: non-finite values")
    lines = [" ".join(f"{x:.6f}" for x in row) + "\n" for row in xi]
    Path(path).write_text("".join(lines), encoding="ascii")


def read_gt_file(path: PathLike, atol: float = 1e-4) -> np.ndarray:
    """Read a ground-truth extrinsic file: a LiDAR→camera ``T_cl`` → (4, 4) float64.

    The file (``kitti_gt/seq_SS.txt``, ``nuscenes_gt/scene-XXXX.txt``) has four lines of four
    numbers.

    Raises ``ValueError`` (naming the file, and the line where one is at fault) unless there are
    exactly 4 rows, the last row is ``0 0 0 1`` and the rotation block is orthonormal with
    determinant +1, both within ``atol`` (the files carry six decimals).
    """
    T = _read_rows(path, 4, "a row of the 4x4 LiDAR->camera matrix")
    if T.shape[0] != 4:
        raise ValueError(f"{path}: expected 4 lines of 4 numbers (a 4x4 matrix), "
                         f"found {T.shape[0]}")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=atol, rtol=0):
        raise ValueError(f"{path}, line 4: expected the homogeneous row '0 0 0 1', "
                         f"got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=atol, rtol=0) or np.linalg.det(R) < 0:
        raise ValueError(f"{path}, lines 1-3: expected a rotation matrix (orthonormal, det +1) in "
                         f"the first three columns")
    return T
