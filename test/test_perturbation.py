"""Tests of projfusion_core.data.perturbation: the sampler, perturb() and the protocol files."""
from __future__ import annotations

import math
import re

from conftest import require_shared
import numpy as np
import pytest
import torch

from projfusion_core import geometry as g
from projfusion_core.data.perturbation import (PAPER_RANGES, perturb, read_gt_file,
                                               read_perturbation_file, sample_perturbation,
                                               write_perturbation_file)

PROTOCOL = "data/projfusion_protocol"


def _translation(xi: np.ndarray) -> np.ndarray:
    """Return t of G = se3_exp(xi), i.e. V(ω)·v."""
    return g.se3_exp_np(xi)[..., :3, 3]


def _cdf_max_of_row(z: np.ndarray) -> np.ndarray:
    """CDF of max_k |x_k| / R for a ~ U[0, R] shared by the row and x_k ~ U[-a, a], k = 1..3.

    P(A·M ≤ z) with M the max of 3 uniforms = 1.5 z − 0.5 z³.
    """
    return 1.5 * z - 0.5 * z**3


def _cdf_component(z: np.ndarray) -> np.ndarray:
    """CDF of |x_k| / R = A·U (product of two uniforms): z − z ln z."""
    return z - z * np.log(np.maximum(z, 1e-300))


def _ks(samples: np.ndarray, cdf) -> float:
    z = np.sort(samples)
    F = cdf(z)
    n = len(z)
    return float(max(np.abs(F - np.arange(1, n + 1) / n).max(), np.abs(F - np.arange(n) / n).max()))


def test_paper_ranges():
    assert PAPER_RANGES == {"r15_t0.15": (15, 0.15), "r10_t0.25": (10, 0.25), "r10_t0.5": (10, 0.5)}


def test_sampler_shape_dtype_reproducible():
    xi = sample_perturbation(np.random.default_rng(7), 10, 0.5)
    assert xi.shape == (1, 6) and xi.dtype == np.float64
    a = sample_perturbation(np.random.default_rng(7), 10, 0.5, n=5)
    b = sample_perturbation(np.random.default_rng(7), 10, 0.5, n=5)
    np.testing.assert_array_equal(a, b)
    assert sample_perturbation(np.random.default_rng(0), 10, 0.5, n=0).shape == (0, 6)
    np.testing.assert_array_equal(sample_perturbation(np.random.default_rng(0), 0, 0, n=3),
                                  np.zeros((3, 6)))
    with pytest.raises(ValueError):
        sample_perturbation(np.random.default_rng(0), -1, 0.5)


@pytest.mark.parametrize("name", sorted(PAPER_RANGES))
def test_sampler_bounds(name):
    rot_deg, trans_m = PAPER_RANGES[name]
    R = math.radians(rot_deg)
    xi = sample_perturbation(np.random.default_rng(123), rot_deg, trans_m, n=4000)
    w = xi[:, :3]
    t = _translation(xi)
    # each rotation-vector component within ±R rad, each translation component within ±T
    assert np.abs(w).max() <= R
    assert np.abs(t).max() <= trans_m * (1 + 1e-12)
    # the bounds are used: the extremes come close to them
    assert np.abs(w).max() > 0.98 * R and np.abs(t).max() > 0.98 * trans_m
    # stored as log(G): v = V(ω)⁻¹ t differs from t, and exp/log round-trips
    assert np.abs(xi[:, 3:] - t).max() > 1e-3 * trans_m
    np.testing.assert_allclose(g.se3_log_np(g.se3_exp_np(xi)), xi, atol=1e-13)


def test_sampler_distribution():
    rot_deg, trans_m = PAPER_RANGES["r10_t0.5"]
    R = math.radians(rot_deg)
    xi = sample_perturbation(np.random.default_rng(2024), rot_deg, trans_m, n=10000)
    w = xi[:, :3]
    t = _translation(xi)
    # symmetric, zero-mean components
    assert np.abs(w.mean(0)).max() < 0.02 * R and np.abs(t.mean(0)).max() < 0.02 * trans_m
    # one magnitude per row shared by its 3 components. Kolmogorov–Smirnov distances: sampling
    # noise is ~0.01 here; independent per-component magnitudes would give ~0.16 for the row max,
    # a magnitude on the vector norm ~0.2 for the components.
    for x, bound in ((w, R), (t, trans_m)):
        assert _ks(np.abs(x).max(1) / bound, _cdf_max_of_row) < 0.03
        assert _ks(np.abs(x).ravel() / bound, _cdf_component) < 0.03
    # the rotation and translation magnitudes are independent
    assert abs(np.corrcoef(np.abs(w).max(1), np.abs(t).max(1))[0, 1]) < 0.05


def test_perturb_left_multiplies():
    T_gt = g.se3_exp_np(np.array([0.3, -1.0, 2.0, 0.05, -0.06, -0.3]))
    xi = sample_perturbation(np.random.default_rng(4), 10, 0.5, n=6)
    T_init = perturb(T_gt, xi)
    assert T_init.shape == (6, 4, 4) and T_init.dtype == np.float64
    for i in range(6):
        np.testing.assert_allclose(T_init[i], g.se3_exp_np(xi[i]) @ T_gt, atol=1e-15)
    # ΔT = T_init · T_gt⁻¹ is G itself, so its translation is t = V·v
    e = g.calibration_errors(T_init, np.broadcast_to(T_gt, T_init.shape))
    np.testing.assert_allclose(e["trans_err_cm"], 100 * _translation(xi), atol=1e-10)
    # torch in → torch out
    Tt = perturb(torch.from_numpy(T_gt).float(), torch.from_numpy(xi))
    assert isinstance(Tt, torch.Tensor) and Tt.dtype == torch.float32
    np.testing.assert_allclose(Tt.numpy(), T_init, atol=1e-5)


def _protocol_dirs() -> list[str]:
    return ["kitti_r10_t0.5", "kitti_r10_t0.25", "kitti_r15_t0.15"]


@pytest.mark.parametrize("dirname", _protocol_dirs())
def test_protocol_files_respect_paper_bounds(dirname):
    folder = require_shared(f"{PROTOCOL}/{dirname}")
    m = re.fullmatch(r"kitti_r([\d.]+)_t([\d.]+)", dirname)
    rot_deg, trans_m = float(m[1]), float(m[2])
    files = sorted(folder.glob("test_*.txt"))
    assert len(files) >= 5
    rows = []
    for f in files:
        xi = read_perturbation_file(f)
        n_lines = len(f.read_text().splitlines())
        assert xi.shape == (n_lines, 6) and xi.dtype == np.float64
        rows.append(xi)
    xi = np.concatenate(rows)
    w = xi[:, :3]
    t = _translation(xi)
    # six decimals: allow for rounding of ω and v (|V| ≤ 1.01 at these angles)
    assert np.abs(w).max() <= math.radians(rot_deg) + 5e-7
    assert np.abs(t).max() <= trans_m + 2e-6
    # v itself is NOT bounded by T (it is V⁻¹t), which shows the files hold log(G)
    assert np.abs(xi[:, 3:]).max() > trans_m
    if dirname == "kitti_r10_t0.5":
        # the per-row shared magnitude fits the authors' draw (n = 9345; see
        # test_sampler_distribution)
        assert _ks(np.abs(w).max(1) / math.radians(rot_deg), _cdf_max_of_row) < 0.03
        assert _ks(np.abs(t).max(1) / trans_m, _cdf_max_of_row) < 0.03


def test_first_row_of_test_13():
    f = require_shared(f"{PROTOCOL}/kitti_r10_t0.5/test_13.txt")
    xi = read_perturbation_file(f)
    np.testing.assert_array_equal(xi[0], [0.142036, -0.131417, 0.114980,
                                          -0.024958, 0.044128, 0.187832])


def test_write_read_round_trip_reproduces_reference_format(tmp_path):
    f = require_shared(f"{PROTOCOL}/kitti_r10_t0.5/test_14.txt")
    xi = read_perturbation_file(f)
    out = tmp_path / "test_14.txt"
    write_perturbation_file(out, xi)
    assert out.read_bytes() == f.read_bytes()
    # fresh samples: write → read within the 6-decimal rounding
    xi = sample_perturbation(np.random.default_rng(9), 15, 0.15, n=50)
    write_perturbation_file(out, xi)
    text = out.read_text()
    assert text.endswith("\n") and len(text.splitlines()) == 50
    assert re.fullmatch(r"(-?\d\.\d{6}( -?\d\.\d{6}){5}\n)+", text)
    np.testing.assert_allclose(read_perturbation_file(out), xi, atol=5e-7 + 1e-12, rtol=0)


@pytest.mark.parametrize(
    "content, lineno, expect",
    [
        ("0.1 0.2 0.3 0.4 0.5 0.6\n0.1 0.2 0.3 0.4 0.5\n", 2, "expected 6"),
        ("0.1 0.2 0.3 0.4 0.5 0.6\n0.1 0.2 0.3 0.4 0.5 0.6\n0.1 0.2 abc 0.4 0.5 0.6\n", 3,
         "expected 6"),
        ("0.1 0.2 0.3 0.4 0.5 nan\n", 1, "finite"),
    ],
)
def test_malformed_perturbation_file(tmp_path, content, lineno, expect):
    f = tmp_path / "bad.txt"
    f.write_text(content)
    with pytest.raises(ValueError) as exc:
        read_perturbation_file(f)
    msg = str(exc.value)
    assert str(f) in msg and f"line {lineno}" in msg and expect in msg


def test_empty_perturbation_file(tmp_path):
    f = tmp_path / "empty.txt"
    f.write_text("\n")
    with pytest.raises(ValueError, match="no data lines"):
        read_perturbation_file(f)
    with pytest.raises(ValueError):
        write_perturbation_file(tmp_path / "x.txt", np.zeros((2, 5)))


def test_read_gt_files():
    root = require_shared(PROTOCOL)
    files = sorted(root.glob("kitti_gt/seq_*.txt")) + sorted(root.glob("nuscenes_gt/*.txt"))
    assert len(files) > 5
    for f in files:
        T = read_gt_file(f)
        assert T.shape == (4, 4) and T.dtype == np.float64
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    T = read_gt_file(root / "kitti_gt/seq_13.txt")
    np.testing.assert_array_equal(T[0], [0.000428, -0.999967, -0.008084, 0.051147])
    np.testing.assert_array_equal(T[2], [0.999974, 0.000486, -0.007207, -0.292197])


def test_malformed_gt_file(tmp_path):
    f = tmp_path / "gt.txt"
    f.write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(ValueError, match="expected 4 lines"):
        read_gt_file(f)
    f.write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n")
    with pytest.raises(ValueError, match="line 4"):
        read_gt_file(f)
    f.write_text("1 0 0 0\n0 1 0 0\n0 0 1\n0 0 0 1\n")
    with pytest.raises(ValueError, match=r"line 3: expected 4"):
        read_gt_file(f)
    f.write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(ValueError, match="rotation"):
        read_gt_file(f)
