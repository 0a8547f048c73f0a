"""Tests of projfusion_core.geometry against closed forms and independent computations."""
from __future__ import annotations

import math
from pathlib import Path

from conftest import require_shared
import numpy as np
import pytest
import torch

from projfusion_core import geometry as g

THETAS = [0.0, 1e-8, 1e-3, 1.0, math.pi - 1e-6]
TOL = {torch.float64: 1e-12, torch.float32: 2e-6}


def _axes(dtype, n=8, seed=0):
    gen = torch.Generator().manual_seed(seed)
    a = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    a = torch.cat([torch.eye(3, dtype=torch.float64), a / a.norm(dim=-1, keepdim=True)])
    return a.to(dtype)


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(b):
    c, s = math.cos(b), math.sin(b)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(c_):
    c, s = math.cos(c_), math.sin(c_)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _twist_matrix(xi: torch.Tensor) -> torch.Tensor:
    """4×4 twist [[ω^, v], [0, 0]] built by hand (independent of g.hat)."""
    w1, w2, w3, v1, v2, v3 = xi.tolist()
    return torch.tensor([[0, -w3, w2, v1], [w3, 0, -w1, v2], [-w2, w1, 0, v3], [0, 0, 0, 0]],
                        dtype=xi.dtype)


# --- SO(3) / SE(3) ---------------------------------------------------------------------------

def test_hat_is_cross_product():
    w = torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64)
    p = torch.tensor([[1.0, 2.0, 3.0], [-0.5, 0.1, 4.0]], dtype=torch.float64)
    np.testing.assert_allclose((g.hat(w) @ p.T).T.numpy(), np.cross(w.numpy(), p.numpy()),
                               atol=1e-15)
    np.testing.assert_allclose(g.vee(g.hat(w)).numpy(), w.numpy())


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("theta", THETAS)
def test_so3_round_trip(theta, dtype):
    w = _axes(dtype) * theta
    R = g.so3_exp(w)
    assert R.dtype == dtype
    tol = TOL[dtype]
    # R is a rotation
    eye = torch.eye(3, dtype=dtype).expand_as(R)
    assert torch.allclose(R @ R.transpose(-1, -2), eye, atol=4 * tol)
    assert torch.allclose(torch.linalg.det(R), torch.ones(len(w), dtype=dtype), atol=4 * tol)
    w2 = g.so3_log(R)
    assert torch.isfinite(w2).all()
    assert torch.allclose(w2, w, atol=tol * max(1.0, theta), rtol=0), (w2 - w).abs().max()
    assert torch.allclose(g.so3_exp(w2), R, atol=2 * tol)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("theta", THETAS)
def test_se3_round_trip(theta, dtype):
    w = _axes(dtype) * theta
    gen = torch.Generator().manual_seed(1)
    v = torch.randn(len(w), 3, generator=gen, dtype=torch.float64).to(dtype)
    xi = torch.cat([w, v], -1)
    T = g.se3_exp(xi)
    assert T.shape == (len(w), 4, 4) and T.dtype == dtype
    assert torch.equal(T[:, 3], torch.tensor([0, 0, 0, 1], dtype=dtype).expand(len(w), 4))
    xi2 = g.se3_log(T)
    tol = TOL[dtype]
    assert torch.allclose(xi2, xi, atol=10 * tol, rtol=0), (xi2 - xi).abs().max()
    assert torch.allclose(g.se3_exp(xi2), T, atol=10 * tol)


def test_so3_log_at_pi_gives_angle_pi():
    for axis in _axes(torch.float64):
        R = g.so3_exp(axis * math.pi)
        w = g.so3_log(R)
        assert abs(w.norm().item() - math.pi) < 1e-12
        # either sign of the axis is the same rotation
        assert torch.allclose(g.so3_exp(w), R, atol=1e-12)


def test_rotation_about_z_by_90_degrees():
    w = torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64)
    expected = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
                            dtype=torch.float64)
    R = g.so3_exp(w)
    assert torch.allclose(R, expected, atol=1e-15)
    assert torch.allclose(R @ torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64),
                          torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), atol=1e-15)
    assert torch.allclose(g.so3_log(expected), w, atol=1e-15)


def test_se3_exp_pure_translation():
    xi = torch.tensor([0.0, 0.0, 0.0, 1.5, -2.0, 0.25], dtype=torch.float64)
    T = g.se3_exp(xi)
    expected = torch.eye(4, dtype=torch.float64)
    expected[:3, 3] = torch.tensor([1.5, -2.0, 0.25], dtype=torch.float64)
    assert torch.equal(T, expected)
    assert torch.allclose(g.se3_log(expected), xi, atol=0)


@pytest.mark.parametrize("theta", [1e-9, 1e-4, 0.009, 0.011, 0.3, 1.0, 2.5, 3.1])
def test_se3_exp_matches_matrix_exponential(theta):
    """Closed-form exp (Rodrigues + V) equals the power series of the 4×4 twist."""
    for i, axis in enumerate(_axes(torch.float64, n=3)):
        v = torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64) * (i + 1)
        xi = torch.cat([axis * theta, v])
        expected = torch.linalg.matrix_exp(_twist_matrix(xi))
        assert torch.allclose(g.se3_exp(xi), expected, atol=1e-13, rtol=0)
        assert torch.allclose(g.so3_exp(xi[:3]), expected[:3, :3], atol=1e-13, rtol=0)
        assert torch.allclose(g.so3_left_jacobian(xi[:3]) @ v, expected[:3, 3], atol=1e-13)
        assert torch.allclose(g.so3_left_jacobian_inv(xi[:3]) @ g.so3_left_jacobian(xi[:3]),
                              torch.eye(3, dtype=torch.float64), atol=1e-13)


def test_se3_exp_batched_shapes():
    xi = torch.zeros(2, 5, 6, dtype=torch.float32)
    assert g.se3_exp(xi).shape == (2, 5, 4, 4)
    assert g.se3_log(g.se3_exp(xi)).shape == (2, 5, 6)
    assert g.so3_exp(xi[..., :3]).shape == (2, 5, 3, 3)


def test_inverse_and_compose():
    gen = torch.Generator().manual_seed(3)
    xi = torch.randn(10, 6, generator=gen, dtype=torch.float64)
    T = g.se3_exp(xi)
    eye = torch.eye(4, dtype=torch.float64).expand(10, 4, 4)
    assert torch.allclose(g.se3_compose(g.se3_inverse(T), T), eye, atol=1e-14)
    assert torch.allclose(g.se3_compose(T, g.se3_inverse(T)), eye, atol=1e-14)
    assert torch.allclose(g.se3_inverse(T), torch.linalg.inv(T), atol=1e-13)
    # composing exps of the same axis adds the twist
    a = torch.tensor([0.1, 0.2, -0.3, 1.0, 2.0, 3.0], dtype=torch.float64)
    assert torch.allclose(g.se3_compose(g.se3_exp(a), g.se3_exp(2 * a)), g.se3_exp(3 * a),
                          atol=1e-14)


def test_transform_points():
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    p = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 5.0]], dtype=torch.float64)
    expected = torch.tensor([[1.0, 3.0, 3.0], [0.0, 2.0, 8.0]], dtype=torch.float64)
    assert torch.allclose(g.transform_points(T, p), expected, atol=1e-15)
    # batched T with batched points
    Tb = torch.stack([T, torch.eye(4, dtype=torch.float64)])
    out = g.transform_points(Tb, p.expand(2, 2, 3))
    assert torch.allclose(out[0], expected) and torch.allclose(out[1], p)


def test_gradients_finite_at_zero_and_gradcheck():
    for dtype in (torch.float32, torch.float64):
        xi = torch.zeros(6, dtype=dtype, requires_grad=True)
        out = g.se3_log(g.se3_exp(xi)).sum() + g.euler_xyz_from_matrix(g.se3_exp(xi)[:3, :3]).sum()
        (grad,) = torch.autograd.grad(out, xi)
        assert torch.isfinite(grad).all()
        assert torch.allclose(grad, torch.tensor([2, 2, 2, 1, 1, 1], dtype=dtype), atol=1e-6)
    for theta in (0.0, 5e-3, 1.0):
        xi = torch.tensor([0.6, -0.8, 0.0, 1.0, 2.0, -1.0], dtype=torch.float64)
        xi[:3] *= theta
        xi.requires_grad_(True)
        assert torch.autograd.gradcheck(g.se3_exp, (xi,), atol=1e-6)
        assert torch.autograd.gradcheck(lambda x: g.se3_log(g.se3_exp(x)), (xi,), atol=1e-6)


# --- Euler angles and quaternions ------------------------------------------------------------

def test_euler_closed_forms():
    a, b, c = 0.3, -0.5, 1.1
    for angles, expected in (([a, 0, 0], _rx(a)), ([0, b, 0], _ry(b)), ([0, 0, c], _rz(c)),
                             ([a, b, c], _rz(c) @ _ry(b) @ _rx(a))):
        R = g.matrix_from_euler_xyz(torch.tensor(angles, dtype=torch.float64))
        np.testing.assert_allclose(R.numpy(), expected, atol=1e-15)
        np.testing.assert_allclose(g.euler_xyz_from_matrix(R).numpy(), angles, atol=1e-14)
    # extrinsic xyz: rotating e_x about x does nothing, then about z by 90° maps it to e_y
    R = g.matrix_from_euler_xyz(torch.tensor([0.7, 0.0, math.pi / 2], dtype=torch.float64)).numpy()
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    # a 1° rotation about x gives Euler angles (1°, 0, 0)
    R = g.so3_exp_np(np.array([math.radians(1.0), 0.0, 0.0]))
    np.testing.assert_allclose(np.rad2deg(g.euler_xyz_from_matrix_np(R)), [1.0, 0.0, 0.0],
                               atol=1e-12)


def test_euler_round_trip_and_gimbal_lock():
    rng = np.random.default_rng(0)
    ang = np.stack([rng.uniform(-math.pi, math.pi, 200), rng.uniform(-1.5, 1.5, 200),
                    rng.uniform(-math.pi, math.pi, 200)], -1)
    ang_t = torch.from_numpy(ang)
    np.testing.assert_allclose(g.euler_xyz_from_matrix(g.matrix_from_euler_xyz(ang_t)).numpy(), ang,
                               atol=1e-12)
    f32 = g.euler_xyz_from_matrix(g.matrix_from_euler_xyz(ang_t.float()))
    assert f32.dtype == torch.float32
    np.testing.assert_allclose(f32.numpy(), ang, atol=1e-4)
    for b in (math.pi / 2, -math.pi / 2):
        R = g.matrix_from_euler_xyz(torch.tensor([0.4, b, 0.25], dtype=torch.float64)).numpy()
        e = g.euler_xyz_from_matrix_np(R)
        assert abs(e[1] - b) < 1e-7 and e[2] == 0.0
        np.testing.assert_allclose(g.matrix_from_euler_xyz(torch.from_numpy(e)).numpy(), R,
                                   atol=1e-12)


def test_known_quaternions():
    s = math.sqrt(0.5)
    cases = [
        (np.eye(3), [0, 0, 0, 1]),
        (_rz(math.pi / 2), [0, 0, s, s]),
        (_rx(math.pi), [1, 0, 0, 0]),
        (_ry(-math.pi / 2), [0, -s, 0, s]),
        (_rx(-0.2), [-math.sin(0.1), 0, 0, math.cos(0.1)]),
    ]
    for R, q in cases:
        np.testing.assert_allclose(g.quaternion_from_matrix_np(R), q, atol=1e-15)
        np.testing.assert_allclose(g.matrix_from_quaternion_np(np.array(q, dtype=float)), R,
                                   atol=1e-15)


def test_quaternion_round_trip_and_normalisation():
    gen = torch.Generator().manual_seed(5)
    w = torch.randn(500, 3, generator=gen, dtype=torch.float64)
    w = (w / w.norm(dim=-1, keepdim=True)
         * torch.rand(500, 1, generator=gen, dtype=torch.float64) * math.pi)
    R = g.so3_exp(w).numpy()
    q = g.quaternion_from_matrix_np(R)
    assert (q[:, 3] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)
    # independent: q = (sin(θ/2) n, cos(θ/2))
    wn = w.numpy()
    th = np.linalg.norm(wn, axis=-1, keepdims=True)
    q_expected = np.concatenate([np.sin(th / 2) * wn / th, np.cos(th / 2)], -1)
    np.testing.assert_allclose(q, q_expected, atol=1e-14)
    np.testing.assert_allclose(g.matrix_from_quaternion_np(q), R, atol=1e-14)
    np.testing.assert_allclose(g.matrix_from_quaternion_np(-3.0 * q), R, atol=1e-14)
    # one at a time as in a batch
    np.testing.assert_allclose(g.quaternion_from_matrix_np(R[7]), q[7], atol=0)
    with pytest.raises(ValueError, match="zero norm"):
        g.matrix_from_quaternion_np(np.zeros(4))
    with pytest.raises(ValueError, match="4 finite"):
        g.matrix_from_quaternion_np([0.0, 0.0, np.nan, 1.0])
    with pytest.raises(ValueError):
        g.matrix_from_quaternion_np(np.array([[0, 0, 0, 1.0], [0, 0, 0, 0]]))


# --- camera ----------------------------------------------------------------------------------

def test_project_points_known_values():
    K = torch.tensor([[500.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]],
                     dtype=torch.float64)
    p = torch.tensor([[1.0, 2.0, 10.0], [0.0, 0.0, 5.0], [1.0, 1.0, -2.0], [1.0, 1.0, 0.0],
                      [-3.0, 1.5, 1e-4]], dtype=torch.float64)
    uv, valid = g.project_points(p, K)
    np.testing.assert_allclose(uv[:2].numpy(), [[370.0, 320.0], [320.0, 240.0]], atol=1e-12)
    assert valid.tolist() == [True, True, False, False, False]
    assert torch.isfinite(uv).all()
    # min_depth is honoured; batched K broadcasts
    _, valid = g.project_points(p, K, min_depth=6.0)
    assert valid.tolist() == [True, False, False, False, False]
    Kb = torch.stack([K, 2 * K])
    Kb[1, 2, 2] = 1.0
    uvb, vb = g.project_points(p[:2].expand(2, 2, 3), Kb)
    np.testing.assert_allclose(uvb[1].numpy(), [[740.0, 640.0], [640.0, 480.0]], atol=1e-12)


def test_scale_K_pixel_centres():
    """Resized K in the pixel-centre convention: a pixel centre maps to the resized pixel centre.

    Independent expectation: resizing W → W·s maps the continuous coordinate of pixel centre i
    (at i) to (i + 0.5)·s − 0.5, so the principal point obeys the same rule and the focal lengths
    scale by s.
    """
    from projfusion_core.data.preprocessing import scale_K
    K = np.array([[700.0, 0.0, 600.0], [0.0, 710.0, 180.0], [0.0, 0.0, 1.0]])
    Ks = scale_K(K, 0.5, 0.25)
    np.testing.assert_allclose(Ks, [[350.0, 0.0, 299.75], [0.0, 177.5, 44.625], [0.0, 0.0, 1.0]],
                               rtol=0, atol=1e-12)
    # a point projecting to pixel centre (u, v) at full size lands on ((u+.5)s−.5, (v+.5)s−.5)
    p = np.array([[1.0, -0.5, 4.0]])
    uv = p[:, :2] / p[:, 2:] @ K[:2, :2].T + K[:2, 2]
    uvs = p[:, :2] / p[:, 2:] @ Ks[:2, :2].T + Ks[:2, 2]
    np.testing.assert_allclose(uvs, (uv + 0.5) * [0.5, 0.25] - 0.5, rtol=0, atol=1e-12)
    # the identity resize keeps K, and scaling back undoes the scaling
    np.testing.assert_allclose(scale_K(K, 1.0, 1.0), K, rtol=0, atol=0)
    np.testing.assert_allclose(scale_K(Ks, 2.0, 4.0), K, rtol=0, atol=1e-12)


def test_calibration_errors_known_delta():
    T_gt = g.se3_exp_np(np.array([0.2, -1.4, 0.5, 0.1, -0.3, 1.2]))
    dT = np.eye(4)
    dT[:3, :3] = _rx(math.radians(1.0))
    dT[:3, 3] = [0.03, 0.0, 0.0]
    dT2 = np.eye(4)
    dT2[:3, :3] = _rz(math.radians(-0.5))
    dT2[:3, 3] = [0.01, -0.02, 0.02]
    T_pred = np.stack([dT @ T_gt, T_gt, dT2 @ T_gt])
    e = g.calibration_errors(T_pred, np.stack([T_gt] * 3))
    np.testing.assert_allclose(e["rot_err_deg"], [[1, 0, 0], [0, 0, 0], [0, 0, -0.5]], atol=1e-10)
    np.testing.assert_allclose(e["trans_err_cm"], [[3, 0, 0], [0, 0, 0], [1, -2, 2]], atol=1e-10)
    np.testing.assert_allclose(e["rot_rmse_deg"], [1.0, 0.0, 0.5], atol=1e-10)
    np.testing.assert_allclose(e["rot_mae_deg"], [1 / 3, 0.0, 0.5 / 3], atol=1e-10)
    np.testing.assert_allclose(e["trans_rmse_cm"], [3.0, 0.0, 3.0], atol=1e-10)
    np.testing.assert_allclose(e["trans_mae_cm"], [1.0, 0.0, 5 / 3], atol=1e-10)
    assert e["L1"].tolist() == [False, True, False]
    assert e["L2"].tolist() == [True, True, True]
    # unbatched torch float32 input → B = 1
    e1 = g.calibration_errors(torch.from_numpy(dT @ T_gt).float(), torch.from_numpy(T_gt).float())
    assert e1["rot_rmse_deg"].shape == (1,)
    np.testing.assert_allclose(e1["rot_rmse_deg"], [1.0], atol=1e-4)


def test_calibration_errors_thresholds():
    T_gt = np.eye(4)

    def pred(rot_deg, trans_cm):
        T = np.eye(4)
        T[:3, :3] = _ry(math.radians(rot_deg))
        T[:3, 3] = [0.0, 0.0, trans_cm / 100]
        return T

    e = g.calibration_errors(np.stack([pred(0.99, 2.49), pred(1.01, 0), pred(0, 2.51),
                                       pred(1.99, 4.99), pred(2.01, 0), pred(0, 5.01)]), T_gt)
    assert e["L1"].tolist() == [True, False, False, False, False, False]
    assert e["L2"].tolist() == [True, True, True, True, False, False]


def test_summarize_errors_population_std():
    e = {"rot_rmse_deg": np.array([1.0, 3.0]), "rot_mae_deg": np.array([0.0, 4.0]),
         "trans_rmse_cm": np.array([2.0, 2.0]), "trans_mae_cm": np.array([1.0, 2.0]),
         "L1": np.array([True, False]), "L2": np.array([True, True])}
    s = g.summarize_errors(e)
    assert s["rot_rmse_deg"] == {"mean": 2.0, "std": 1.0}  # sample std would be sqrt(2)
    assert s["rot_mae_deg"] == {"mean": 2.0, "std": 2.0}
    assert s["trans_rmse_cm"] == {"mean": 2.0, "std": 0.0}
    assert s["trans_mae_cm"]["mean"] == 1.5 and s["trans_mae_cm"]["std"] == 0.5
    assert s["L1"] == 0.5 and s["L2"] == 1.0
    # a list of per-sample dicts (from calibration_errors) gives the same as one batched dict
    rng = np.random.default_rng(1)
    T_gt = g.se3_exp_np(rng.normal(size=(7, 6)))
    T_pred = g.se3_exp_np(rng.normal(scale=0.02, size=(7, 6))) @ T_gt
    batched = g.summarize_errors(g.calibration_errors(T_pred, T_gt))
    per = g.summarize_errors([g.calibration_errors(T_pred[i], T_gt[i]) for i in range(7)])
    assert batched.keys() == per.keys()
    for k in ("rot_rmse_deg", "rot_mae_deg", "trans_rmse_cm", "trans_mae_cm"):
        assert batched[k]["mean"] == pytest.approx(per[k]["mean"])
        assert batched[k]["std"] == pytest.approx(per[k]["std"])
        vals = g.calibration_errors(T_pred, T_gt)[k]
        assert batched[k]["std"] == pytest.approx(
            float(np.sqrt(np.mean((vals - vals.mean()) ** 2))))
    with pytest.raises(ValueError):
        g.summarize_errors([])


# --- numpy wrappers and the reference fixture ------------------------------------------------

def test_numpy_wrappers_are_float64():
    xi = np.array([0.1, 0.2, 0.3, 1.0, 2.0, 3.0], dtype=np.float32)
    T = g.se3_exp_np(xi)
    assert isinstance(T, np.ndarray) and T.dtype == np.float64
    np.testing.assert_allclose(g.se3_log_np(T), xi.astype(np.float64), atol=1e-15)


def test_se3_exp_matches_reference_fixture():
    """The reference's T_init = exp(xi_perturb)·T_gt and its 3 refinement updates (float32)."""
    d = torch.load(require_shared("fixtures/projfusion_head.pt"), map_location="cpu",
                   weights_only=True)
    T_init = g.se3_exp(d["xi_perturb"]) @ d["T_gt"]
    assert torch.allclose(T_init, d["T_init"], atol=2e-6, rtol=0)
    T = d["T_init"]
    for k in range(3):
        T = g.se3_exp(d["xi_steps"][:, k]) @ T
        assert torch.allclose(T, d["T_steps"][:, k], atol=2e-6, rtol=0)
    raw = d["camera_info_raw"]
    (h0, w0), (h1, w1) = raw["raw_hw"], raw["resized_hw"]
    # the authors' resize rule (fixtures README): K' = diag(448/1242, 224/375, 1)·K
    S = torch.diag(torch.tensor([w1 / w0, h1 / h0, 1.0], dtype=torch.float64))
    K = S @ raw["K_raw_1242x375"]
    assert torch.allclose(K, raw["K_resized_float64"], atol=1e-9, rtol=0)


def test_rigidity_problem_names_what_is_wrong():
    """One rigidity check (fusion, pipeline, conversions): each failure is named."""
    T = np.eye(4)
    T[:3, :3] = _rz(0.3)
    T[:3, 3] = [1.0, -2.0, 0.5]
    assert g.rigidity_problem(T) is None
    near = T.copy()
    near[0, 0] += 5e-4                                    # within the 1e-3 tolerance
    assert g.rigidity_problem(near) is None
    mirror = T @ np.diag([1.0, 1.0, -1.0, 1.0])
    assert "proper rotation" in g.rigidity_problem(mirror)
    sheared = T.copy()
    sheared[0, 1] += 0.01
    assert "proper rotation" in g.rigidity_problem(sheared)
    assert "shape (3, 3)" in g.rigidity_problem(np.eye(3))
    bad_row = T.copy()
    bad_row[3, 0] = 1e-3
    assert "bottom row" in g.rigidity_problem(bad_row)
    nan = T.copy()
    nan[1, 3] = np.nan
    assert g.rigidity_problem(nan) == "contains non-finite values"
    assert "not a matrix" in g.rigidity_problem([[1, 2], [3]])


def test_numpy_so3_exp_and_log_equal_the_torch_ones():
    """``so3_exp_np`` / ``so3_log_np`` are numpy (speed), held to the torch versions.

    Over the Taylor ranges (θ from 1e-9), ordinary angles and θ → π (the symmetric-part branch),
    for batches and single vectors.
    """
    rng = np.random.default_rng(11)
    axes = rng.normal(size=(60, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    w = np.concatenate([rng.normal(size=(60, 3)) * s for s in (1e-9, 1e-4, 5e-3, 0.02, 0.5, 1.5)]
                       + [axes * (math.pi - e) for e in (1e-9, 1e-5, 1e-2)])
    R_t = g.so3_exp(torch.from_numpy(w)).numpy()
    np.testing.assert_allclose(g.so3_exp_np(w), R_t, rtol=0, atol=1e-14)
    np.testing.assert_allclose(g.so3_log_np(R_t), g.so3_log(torch.from_numpy(R_t)).numpy(),
                               rtol=0, atol=1e-12)
    assert g.so3_exp_np(w[5]).shape == (3, 3) and g.so3_log_np(R_t[5]).shape == (3,)
    np.testing.assert_allclose(g.so3_log_np(g.so3_exp_np(w[:300])), w[:300], rtol=0, atol=1e-12)


def test_numpy_se3_twins_equal_the_torch_ones():
    """The numpy SE(3) and Euler twins (:mod:`projfusion_core.rotations`) against the torch ones.

    ``se3_exp_np``, ``se3_log_np``, ``so3_left_jacobian_inv_np``, ``euler_xyz_from_matrix_np``.

    Rotations over the Taylor ranges, ordinary angles and θ → π; Euler also at gimbal lock
    (b = ±90°), where the torch version's convention (c = 0) must be kept.
    """
    rng = np.random.default_rng(12)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    w = np.concatenate([rng.normal(size=(40, 3)) * s for s in (1e-9, 1e-4, 5e-3, 0.02, 0.5, 1.5)]
                       + [axes * (math.pi - e) for e in (1e-5, 1e-2)])
    xi = np.concatenate([w, rng.normal(scale=3.0, size=w.shape)], axis=1)
    T_t = g.se3_exp(torch.from_numpy(xi)).numpy()
    np.testing.assert_allclose(g.se3_exp_np(xi), T_t, rtol=0, atol=1e-13)
    np.testing.assert_allclose(g.se3_log_np(T_t), g.se3_log(torch.from_numpy(T_t)).numpy(),
                               rtol=0, atol=1e-10)
    np.testing.assert_allclose(g.so3_left_jacobian_inv_np(w),
                               g.so3_left_jacobian_inv(torch.from_numpy(w)).numpy(),
                               rtol=0, atol=1e-12)
    assert g.se3_exp_np(xi[3]).shape == (4, 4) and g.se3_log_np(T_t[3]).shape == (6,)
    R = T_t[:, :3, :3]
    lock = np.stack([g.matrix_from_euler_xyz(
        torch.tensor([a, s * math.pi / 2, c], dtype=torch.float64)).numpy()
        for a, c in rng.uniform(-3, 3, size=(5, 2)) for s in (-1, 1)])
    for M in (R, lock):
        np.testing.assert_allclose(g.euler_xyz_from_matrix_np(M),
                                   g.euler_xyz_from_matrix(torch.from_numpy(M)).numpy(),
                                   rtol=0, atol=1e-12)


def test_the_rotations_module_and_the_bag_tools_import_without_torch():
    """make_bag, projfusion-play, the conversions and the node's modules load no torch.

    (~1.5 s less start-up; the node imports torch only when it loads its network.)
    """
    import subprocess
    import sys
    code = ("import sys; sys.modules['torch'] = None\n"
            "import projfusion_core.rotations, projfusion_core.motion, ros2_projfusion.bags\n"
            "import ros2_projfusion.make_bag, ros2_projfusion.play, ros2_projfusion.conversions\n"
            "import ros2_projfusion.calibration_node  # the network loads torch when it loads\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=str(Path(__file__).resolve().parents[1]))
    assert run.returncode == 0, run.stderr[-2000:]
