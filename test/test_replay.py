"""Tests of ``replay`` on good and broken bags.

Bags of make_bag (MCAP and sqlite3), of another rosbags writer, a plain MCAP file written with
mcap_ros2, and broken bags (truncated, missing CameraInfo, wrong type).

The model is a tiny random checkpoint (or a scripted calibrator): these tests check the plumbing
and the metrics, not the accuracy. The metrics are checked against expectations computed here,
independently of replay: the ground truth is the extrinsic the test wrote into the bag, the
initial extrinsics are redrawn from the documented perturbation protocol, and the errors, the
L1/L2 success flags and the convergence confidence are recomputed with the small formulas below,
never with ``projfusion_core.geometry``.
"""
from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path
import shutil
import subprocess
import sys

import numpy as np
import pytest

from node_helpers import make_tiny_checkpoint
from projfusion_core.data.synthetic import generate_frame, SyntheticConfig
from projfusion_core.evaluate import METRIC_KEYS
from ros2_projfusion import make_bag, replay
from ros2_projfusion.conversions import matrix_to_transform_fields

REPO = Path(__file__).resolve().parents[1]
N = 2
SMALL = ["--width", "320", "--height", "96", "--azimuth-step", "2.0"]
PER_STEP_KEYS = {"step", *METRIC_KEYS, "L1", "L2"}
POSE = ("x", "y", "z", "qx", "qy", "qz", "qw")  # the pose columns of results.csv

# The rig written into the make_bag bags (--rig-extrinsic, x y z qx qy qz qw): the KITTI-like
# nominal mount (LiDAR x forward, y left, z up → camera optical x right, y down, z forward),
# quaternion (0.5, −0.5, 0.5, 0.5), turned by 5° about the axis (1, 2, −1)/√6 and moved, so that
# no error formula can pass by the rig being a signed permutation.

# The success criteria documented by projfusion_core.geometry.calibration_errors.
L1_ROT_DEG, L1_TRANS_CM = 1.0, 2.5
L2_ROT_DEG, L2_TRANS_CM = 2.0, 5.0
# projfusion_core.calibrator.convergence_confidence: exp(-(|ω|/1° + |v|/2.5 cm)) of the last update
CONF_ROT_RAD, CONF_TRANS_M = np.radians(1.0), 0.025


# ------------------------------------------------------------------------------ expectations
# Rotations written here (no scipy: not a dependency of the project; no projfusion_core).
def hat(w) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rot_exp(w) -> np.ndarray:
    """Rodrigues: R = I + (sin θ/θ)·W + ((1 − cos θ)/θ²)·W² of the rotation vector ``w``."""
    w = np.asarray(w, dtype=np.float64)
    th = float(np.linalg.norm(w))
    W = hat(w)
    if th < 1e-12:
        return np.eye(3) + W
    return np.eye(3) + np.sin(th) / th * W + (1 - np.cos(th)) / th**2 * W @ W


def rot_log(R) -> np.ndarray:
    """Return the rotation vector of R (angles below 170°)."""
    th = float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))
    assert th < np.radians(170.0)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    return v if th < 1e-12 else v * th / np.sin(th)


def quat_R(q) -> np.ndarray:
    """Rotation matrix of the (normalised) quaternion ``x y z w``."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def R_quat(R) -> np.ndarray:
    """``x y z w`` of a rotation matrix, via its rotation vector."""
    w = rot_log(R)
    th = float(np.linalg.norm(w))
    axis = w / th if th > 0 else np.zeros(3)
    return np.array([*(np.sin(th / 2) * axis), np.cos(th / 2)])


def euler_R(a, b, c) -> np.ndarray:
    """Extrinsic x-y-z Euler angles (radians): R = Rz(c)·Ry(b)·Rx(a)."""
    return rot_exp([0.0, 0.0, c]) @ rot_exp([0.0, b, 0.0]) @ rot_exp([a, 0.0, 0.0])


def R_euler(R) -> np.ndarray:
    """Return [a, b, c] with R = Rz(c)·Ry(b)·Rx(a), |b| < 90°."""
    return np.array([np.arctan2(R[2, 1], R[2, 2]), np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0])),
                     np.arctan2(R[1, 0], R[0, 0])])


def pose_T(values) -> np.ndarray:
    """4×4 of ``x y z qx qy qz qw``."""
    v = np.asarray(values, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = quat_R(v[3:])
    T[:3, 3] = v[:3]
    return T


_RIG_R = rot_exp(np.radians(5.0) * np.array([1.0, 2.0, -1.0]) / np.sqrt(6.0)) \
    @ quat_R([0.5, -0.5, 0.5, 0.5])
RIG = [0.06, -0.11, -0.31, *(float(v) for v in R_quat(_RIG_R))]
RIG_ARGS = ["--rig-extrinsic", *(repr(v) for v in RIG)]
RIG_T = pose_T(RIG)


def row_T(row, prefix) -> np.ndarray:
    return pose_T([float(row[f"{prefix}_{k}"]) for k in POSE])


def rigid(euler_xyz_deg=(0.0, 0.0, 0.0), t_cm=(0.0, 0.0, 0.0)) -> np.ndarray:
    """[R | t] with R from extrinsic x-y-z Euler angles (R = Rz·Ry·Rx) and t in centimetres."""
    D = np.eye(4)
    D[:3, :3] = euler_R(*np.radians(euler_xyz_deg))
    D[:3, 3] = np.asarray(t_cm, dtype=np.float64) / 100.0
    return D


def expected_errors(T_est, T_gt) -> dict:
    """Compute the errors by the definition documented by ``calibration_errors``.

    ΔT = T_est·T_gt⁻¹; rotation error = ΔR's extrinsic x-y-z Euler angles (degrees), translation
    error = ΔT's translation (cm); "RMSE" = the 3-vector's L2 norm, "MAE" = the mean of its
    absolute values; L1: rot < 1° and trans < 2.5 cm, L2: rot < 2° and trans < 5 cm (on the
    norms).
    """
    T_est, T_gt = np.asarray(T_est, np.float64), np.asarray(T_gt, np.float64)
    dR = T_est[:3, :3] @ T_gt[:3, :3].T
    dt = T_est[:3, 3] - dR @ T_gt[:3, 3]
    rot = np.degrees(R_euler(dR))
    trans = 100.0 * dt
    r, t = float(np.linalg.norm(rot)), float(np.linalg.norm(trans))
    return {"rot_rmse_deg": r, "rot_mae_deg": float(np.abs(rot).mean()),
            "trans_rmse_cm": t, "trans_mae_cm": float(np.abs(trans).mean()),
            "L1": r < L1_ROT_DEG and t < L1_TRANS_CM, "L2": r < L2_ROT_DEG and t < L2_TRANS_CM}


def se3_log(T) -> np.ndarray:
    """[ω, v] with T = [exp(ω^) | V(ω)·v], V = I + (1 − cos θ)/θ² W + (θ − sin θ)/θ³ W²."""
    w = rot_log(T[:3, :3])
    th = float(np.linalg.norm(w))
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    V = np.eye(3) if th < 1e-9 else (np.eye(3) + (1 - np.cos(th)) / th**2 * W
                                     + (th - np.sin(th)) / th**3 * W @ W)
    return np.concatenate([w, np.linalg.solve(V, T[:3, 3])])


def expected_confidence(T_before, T_after) -> float:
    # T_after = exp(ξ)·T_before
    xi = se3_log(np.asarray(T_after, np.float64) @ np.linalg.inv(T_before))
    return float(np.exp(-(np.linalg.norm(xi[:3]) / CONF_ROT_RAD
                          + np.linalg.norm(xi[3:]) / CONF_TRANS_M)))


def protocol_inits(T_gt, seed, n, max_deg, max_m) -> list[np.ndarray]:
    """Draw ``n`` initial extrinsics ``G·T_gt`` as the perturbation protocol documents.

    The protocol of ``projfusion_core.data.perturbation`` (one draw at a time from
    ``default_rng(seed)``, in the order a, b, ω, t): a ~ U[0, R], b ~ U[0, T],
    ω_k ~ U[−a, a], t_k ~ U[−b, b], G = [exp(ω^) | t].
    """
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        a = rng.uniform(0.0, np.radians(max_deg), 1)
        b = rng.uniform(0.0, max_m, 1)
        w = rng.uniform(-a, a, 3)
        t = rng.uniform(-b, b, 3)
        G = np.eye(4)
        G[:3, :3] = rot_exp(w)
        G[:3, 3] = t
        out.append(G @ T_gt)
    return out


def assert_pose(row, prefix, T, atol=1e-9):
    np.testing.assert_allclose(row_T(row, prefix), T, atol=atol, err_msg=prefix)


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("replay")


@pytest.fixture(scope="module")
def checkpoint(work):
    return make_tiny_checkpoint(work / "tiny.pt")


@pytest.fixture(scope="module")
def bags(work):
    out = {}
    for storage in ("mcap", "sqlite3"):
        out[storage] = work / f"bag_{storage}"
        assert make_bag.main([str(out[storage]), "--synthetic", str(N), "--seed", "5",
                              "--storage", storage, "--quiet", *SMALL, *RIG_ARGS]) == 0
    return out


def small_frames(n, seed=20):
    cfg = SyntheticConfig.kitti().with_image_size(320, 96)
    cfg = dataclasses.replace(cfg, lidar_azimuth_step_deg=2.0, rot_jitter_deg=0.0,
                              trans_jitter_m=0.0)
    return [generate_frame(seed + i, cfg) for i in range(n)]


def write_params(path, steps=2, **entries):
    """Write the node's params file.

    The network's per-frame path (no windowed refinement), one hypothesis and no temporal fusion
    (every estimate accepted) unless ``entries`` say otherwise.
    """
    entries = {"refine.enabled": False, "confidence_hypotheses": 1, "fusion.window_size": 1,
               **entries}
    lines = ["projfusion_calibrator:", "  ros__parameters:", f"    steps: {steps}",
             "    min_confidence: 0.0"]
    for k, v in entries.items():
        lines.append(f"    {k}: {json.dumps(v)}")
    path.write_text("\n".join(lines) + "\n")
    return path


def run_replay(args, capsys=None):
    args = [str(a) for a in args]
    rc = replay.main(args if "--progress" in args else args + ["--no-progress"])
    out = capsys.readouterr() if capsys is not None else None
    return rc, out


def read_rows(out_dir):
    with open(Path(out_dir) / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


def read_summary(out_dir):
    return json.loads((Path(out_dir) / "summary.json").read_text())


def check_metrics(summary, rows, ests, T_gt, steps, convergence_confidence=True):
    """Check summary.json and results.csv against errors recomputed here.

    Recomputed from the ground truth ``T_gt`` (what the test put into the bag) and the estimates
    the pipeline returned.
    """
    assert summary["frames"] == len(rows) == len(ests) and summary["samples"] == len(rows)
    assert len(summary["per_step"]) == steps
    for row, est in zip(rows, ests):
        assert_pose(row, "gt", T_gt)
        assert len(est.per_step) == steps
        # the CSV's poses are the frame's start and its last step's estimate
        assert_pose(row, "init", est.T_init)
        assert_pose(row, "est", est.per_step[-1], atol=1e-6)  # a float32 estimate
        for prefix in ("init", "est"):
            e = expected_errors(row_T(row, prefix), T_gt)
            # (the CSV's quaternion is the float32 estimate made orthonormal: ~1e-7 apart)
            assert float(row[f"{prefix}_rot_err_deg"]) == pytest.approx(e["rot_rmse_deg"],
                                                                        rel=1e-6, abs=1e-5)
            assert float(row[f"{prefix}_trans_err_cm"]) == pytest.approx(e["trans_rmse_cm"],
                                                                         rel=1e-6, abs=1e-5)
        e = expected_errors(row_T(row, "est"), T_gt)
        assert (row["est_L1"], row["est_L2"]) == (str(int(e["L1"])), str(int(e["L2"])))
        if convergence_confidence:  # one hypothesis: the convergence of the last update
            before = est.per_step[-2] if steps > 1 else est.T_init
            assert float(row["confidence"]) == pytest.approx(
                expected_confidence(before, est.per_step[-1]), rel=1e-3, abs=1e-12)
    for k, got in enumerate(summary["per_step"]):
        assert set(got) == PER_STEP_KEYS and got["step"] == k + 1
        errs = [expected_errors(est.per_step[k], T_gt) for est in ests]
        for key in METRIC_KEYS:
            vals = np.array([e[key] for e in errs])
            assert got[key]["mean"] == pytest.approx(vals.mean(), rel=1e-6, abs=1e-6), (k, key)
            assert got[key]["std"] == pytest.approx(vals.std(), rel=1e-5, abs=1e-6), (k, key)
        assert got["L1"] == pytest.approx(np.mean([e["L1"] for e in errs]))
        assert got["L2"] == pytest.approx(np.mean([e["L2"] for e in errs]))
    init = [expected_errors(est.T_init, T_gt) for est in ests]
    for key in METRIC_KEYS:
        assert summary["initial_error"][key]["mean"] == pytest.approx(
            np.mean([e[key] for e in init]), rel=1e-6, abs=1e-6)


# ------------------------------------------------------------------------------ make_bag bags
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_replay_make_bag_metrics_from_tf_static(work, bags, checkpoint, storage, capsys,
                                                estimates):
    out = work / f"out_{storage}"
    params = write_params(work / f"params_{storage}.yaml")
    rc, cap = run_replay([bags[storage], "--params-file", params, "--checkpoint", checkpoint,
                          "--perturb", 10, 0.25, "--seed", 3, "--out", out], capsys)
    assert rc == 0, cap.err
    summary = read_summary(out)
    rows = read_rows(out)
    assert len(rows) == N
    # the ground truth is the rig the bag was written with; the errors, L1/L2, confidence and
    # per-step statistics are recomputed here from it and the estimates
    check_metrics(summary, rows, estimates, RIG_T, steps=2)
    assert summary["samples"] == N and summary["complete"] and summary["error"] is None
    assert summary["ground_truth"]["frames_by_source"] == {"tf_static": N}
    assert summary["perturbation"]["draw"] == "one per frame"
    # one draw per frame, as the protocol documents, from --seed 3, on the left: G·T_gt
    for row, T_init in zip(rows, protocol_inits(RIG_T, 3, N, 10.0, 0.25)):
        assert_pose(row, "init", T_init, atol=1e-9)
    acc = summary["acceptance"]
    assert acc["estimates"] == N and acc["accepted"] == N and acc["accepted_fraction"] == 1.0
    # min_confidence 0, no fusion: the accepted extrinsic after each frame is its estimate
    over_time = summary["accepted_extrinsic"]["error_over_time"]
    assert len(over_time) == N
    for row, e in zip(rows, over_time):
        want = expected_errors(row_T(row, "est"), RIG_T)
        assert e["rot_rmse_deg"] == pytest.approx(want["rot_rmse_deg"], rel=1e-6, abs=1e-5)
        assert e["trans_rmse_cm"] == pytest.approx(want["trans_rmse_cm"], rel=1e-6, abs=1e-5)
        assert e["L2"] == want["L2"]
        assert_pose(row, "accepted", row_T(row, "est"))
    assert summary["latency_ms"]["median_per_frame"] > 0
    for row in rows:
        assert row["accepted"] == "1" and row["reason"] == ""
        assert abs(float(row["dt_ms"]) - 4.0) < 1e-6  # make_bag's default LiDAR offset
    for which in ("first", "worst", "last"):
        assert Path(summary["overlays"][which]).is_file()
        assert f"overlay ({which})" in cap.out
    assert "rot RMSE" in cap.out and "step" in cap.out


def test_replay_per_bag_draw_max_frames_and_progress(work, bags, checkpoint, capsys, estimates):
    out = work / "out_per_bag"
    params = write_params(work / "params_bag.yaml", steps=1)
    rc, cap = run_replay([bags["mcap"], "--params-file", params, "--checkpoint", checkpoint,
                          "--perturb", 5, 0.1, "--perturb-mode", "bag", "--max-frames", 2,
                          "--out", out, "--progress"], capsys)
    assert rc == 0, cap.err
    assert "replay: [" in cap.err  # the progress bar
    summary = read_summary(out)
    rows = read_rows(out)
    assert len(rows) == 2
    check_metrics(summary, rows, estimates, RIG_T, steps=1)
    assert summary["perturbation"]["draw"] == "one per bag"
    # one draw per bag (--seed's default 0): the first frame starts there, the second from the
    # accepted estimate of the first
    assert_pose(rows[0], "init", protocol_inits(RIG_T, 0, 1, 5.0, 0.1)[0])
    assert_pose(rows[1], "init", row_T(rows[0], "est"))
    assert "rot RMSE" in cap.out


def test_one_pipeline_per_bag_and_a_start_per_frame(work, bags, checkpoint, monkeypatch):
    from ros2_projfusion.params import load_params_file
    from ros2_projfusion.pipeline import CalibrationPipeline

    calls = []
    real = CalibrationPipeline.process

    def spy(self, frame, T_init=None):
        est = real(self, frame, T_init=T_init)
        calls.append((self, T_init, est))
        return est

    monkeypatch.setattr(CalibrationPipeline, "process", spy)
    params = load_params_file(write_params(work / "params_one.yaml", steps=2)).replace(
        checkpoint=str(checkpoint))
    opts = replay.ReplayOptions(bags=[str(bags["mcap"]), str(bags["sqlite3"])], params=params,
                                out_dir=str(work / "out_one"), perturb=(10.0, 0.25),
                                overlays=False)
    summary = replay.Replay(opts).run()
    assert summary["frames"] == 2 * N and len(calls) == 2 * N
    pipes = [c[0] for c in calls]
    assert all(p is pipes[0] for p in pipes[:N]) and all(p is pipes[N] for p in pipes[N:])
    assert pipes[0] is not pipes[N]  # the calibration restarts at each bag
    for p in (pipes[0], pipes[N]):  # its statistics and accepted extrinsic ran over the bag
        assert p.stats.frames_processed == N and p.stats.accepted == N
        np.testing.assert_allclose(p.T_initial, params.initial_extrinsic_matrix(), atol=1e-12)
    rows = read_rows(work / "out_one")
    for (p, T_init, est), row in zip(calls, rows):  # each frame from its own draw
        assert T_init is not None
        np.testing.assert_array_equal(est.T_init, T_init)
        assert len(est.per_step) == 2
        assert_pose(row, "init", T_init)
        assert_pose(row, "est", est.per_step[-1], atol=1e-6)  # a float32 estimate
    assert not np.allclose(calls[0][1], calls[1][1])


class _ScriptedCalibrator:
    """A fake calibrator: frame k's estimate and confidence are ``script[k]``.

    The estimate is one 4×4 (the same after every step) or a list of one 4×4 per step.
    """

    def __init__(self, script):
        self.script = list(script)
        self.calls = 0

    def calibrate(self, image, points, K, T_init, steps=3):
        from projfusion_core.calibrator import CalibrationResult
        T, conf = self.script[self.calls]
        self.calls += 1
        per_step = [np.array(t, copy=True) for t in T] if isinstance(T, list) \
            else [T.copy()] * steps
        assert len(per_step) == steps
        return CalibrationResult(T_cl=per_step[-1].copy(), per_step=per_step, confidence=conf,
                                 xi_last=np.zeros(6))


# Per frame and step of the scripted run: ΔT = T_est·T_gt⁻¹ as (Euler x-y-z degrees, t cm),
# chosen about the L1/L2 thresholds; the expected errors follow from the construction alone.
SCRIPTED_ERRORS = [
    # frame 0: far off (a large rotation: the Euler norm, not the angle of ΔR), then
    # rot RMSE 1.13° > 1° although its MAE is 0.53° (L1 is on the norm): L2 only
    [((12.0, -9.0, 6.0), (4.0, -3.0, 0.0)), ((0.8, 0.8, 0.0), (1.0, 1.0, 1.0))],
    # frame 1: 1.5°, 4.5 cm: L2 only; then 0.54°, 2.08 cm: L1 and L2
    [((0.0, 0.0, 1.5), (0.0, 0.0, 4.5)), ((0.3, -0.2, 0.4), (1.5, -1.2, 0.8))],
]


def test_replay_metrics_match_errors_known_by_construction(work, bags):
    """Every per-step estimate is a known rigid offset D of the rig: the metrics are D's.

    A scripted calibrator whose every per-step estimate is a known rigid offset D of the bag's
    rig (T_est = D·T_gt): the per-frame errors, L1/L2 and the per-step means/stds in results.csv
    and summary.json are those of D.
    """
    from ros2_projfusion.params import load_params_file
    steps = 2
    script = [([rigid(e, t) @ RIG_T for e, t in frame], conf)
              for frame, conf in zip(SCRIPTED_ERRORS, (0.8, 0.3))]
    params = load_params_file(write_params(work / "params_scripted.yaml", steps=steps))
    out = work / "out_scripted"
    opts = replay.ReplayOptions(bags=[str(bags["sqlite3"])], params=params, out_dir=str(out),
                                overlays=False)
    summary = replay.Replay(opts, calibrator=_ScriptedCalibrator(script)).run()
    rows = read_rows(out)
    assert summary["frames"] == len(rows) == N == len(SCRIPTED_ERRORS)

    def known(e, t):  # the errors of D = [R_xyz(e) | t]: its Euler angles and translation
        e, t = np.array(e), np.array(t)
        r, tr = float(np.linalg.norm(e)), float(np.linalg.norm(t))
        return {"rot_rmse_deg": r, "rot_mae_deg": float(np.abs(e).mean()),
                "trans_rmse_cm": tr, "trans_mae_cm": float(np.abs(t).mean()),
                "L1": r < L1_ROT_DEG and tr < L1_TRANS_CM,
                "L2": r < L2_ROT_DEG and tr < L2_TRANS_CM}

    want = [[known(*d) for d in frame] for frame in SCRIPTED_ERRORS]
    # the construction straddles the thresholds: step 1 has L1 0/2 and L2 1/2, step 2 1/2, 2/2
    assert [np.mean([w[k]["L1"] for w in want]) for k in range(steps)] == [0.0, 0.5]
    assert [np.mean([w[k]["L2"] for w in want]) for k in range(steps)] == [0.5, 1.0]
    for row, w, (_, conf) in zip(rows, want, script):
        last = w[-1]
        assert float(row["est_rot_err_deg"]) == pytest.approx(last["rot_rmse_deg"], abs=1e-9)
        assert float(row["est_trans_err_cm"]) == pytest.approx(last["trans_rmse_cm"], abs=1e-8)
        assert (row["est_L1"], row["est_L2"]) == (str(int(last["L1"])), str(int(last["L2"])))
        assert float(row["accepted_rot_err_deg"]) == pytest.approx(last["rot_rmse_deg"], abs=1e-9)
        assert float(row["confidence"]) == pytest.approx(conf)
        assert_pose(row, "gt", RIG_T)
        # the formula of this file gives the same from the CSV's poses
        e = expected_errors(row_T(row, "est"), row_T(row, "gt"))
        assert e["rot_rmse_deg"] == pytest.approx(last["rot_rmse_deg"], abs=1e-7)
        assert e["trans_rmse_cm"] == pytest.approx(last["trans_rmse_cm"], abs=1e-6)
    for k, got in enumerate(summary["per_step"]):
        assert got["step"] == k + 1
        for key in METRIC_KEYS:
            vals = np.array([w[k][key] for w in want])
            assert got[key]["mean"] == pytest.approx(vals.mean(), abs=1e-8), (k, key)
            assert got[key]["std"] == pytest.approx(vals.std(), abs=1e-8), (k, key)  # ddof 0
        assert got["L1"] == np.mean([w[k]["L1"] for w in want])
        assert got["L2"] == np.mean([w[k]["L2"] for w in want])
    ext = summary["accepted_extrinsic"]
    assert [e["L2"] for e in ext["error_over_time"]] == [w[-1]["L2"] for w in want]
    assert ext["final_error"]["rot_rmse_deg"] == pytest.approx(want[-1][-1]["rot_rmse_deg"],
                                                               abs=1e-9)


def test_replay_with_the_temporal_fusion_reports_the_accepted_extrinsic(work, capsys):
    """Windowed fusion: the results report the raw and the accepted extrinsic.

    results.csv has the raw and the accepted extrinsic of every frame; summary.json counts the
    accepted frames and gives the accepted extrinsic's error after every frame, starting at the
    initial extrinsic.
    """
    from ros2_projfusion.params import load_params_file

    n = 8
    bag = work / "bag_long"
    assert make_bag.main([str(bag), "--synthetic", str(n), "--seed", "5", "--storage", "mcap",
                          "--quiet", *SMALL, *RIG_ARGS]) == 0
    T_gt = RIG_T
    T0 = rigid((1.0, -0.8, 0.5), (2.0, -2.5, 1.5)) @ T_gt  # ~1.4°, ~3.5 cm
    t0, q0 = T0[:3, 3], R_quat(T0[:3, :3])
    rng = np.random.default_rng(0)
    script = []
    for k in range(n):
        T = T_gt.copy()
        T[:3, :3] = rot_exp(rng.normal(0, np.radians(0.1), 3)) @ T[:3, :3]
        T[:3, 3] += rng.normal(0, 0.003, 3)
        script.append((T, 0.9))
    script[3] = (rigid((17.0, 11.0, -6.0), (50.0, 0.0, 20.0)) @ T_gt, 0.1)  # gated
    script[5] = (rigid((-23.0, 17.0, 11.0), (-30.0, 40.0, 0.0)) @ T_gt, 0.95)  # junk
    params = load_params_file(write_params(
        work / "params_fusion.yaml", steps=1, initial_extrinsic=[*map(float, t0), *map(float, q0)],
        **{"fusion.window_size": 4, "fusion.min_agree": 2, "min_confidence": 0.5}))
    assert params.fusion_window_size == 4 and params.min_confidence == 0.5
    out = work / "out_fusion"
    opts = replay.ReplayOptions(bags=[str(bag)], params=params, out_dir=str(out), overlays=False)
    r = replay.Replay(opts, calibrator=_ScriptedCalibrator(script))
    summary = r.run()
    assert summary == read_summary(out) and summary["frames"] == n
    assert summary["fusion"]["kind"] == "temporal" and summary["fusion"]["window_size"] == 4
    rows = read_rows(out)
    assert [row["reason"] for row in rows[:1]] == ["too_few_estimates"]
    assert rows[3]["reason"] == "low_confidence" and rows[3]["accepted"] == "0"
    accepted = [row["accepted"] == "1" for row in rows]
    assert accepted == [False, True, True, False, True, True, True, True]
    acc = summary["acceptance"]
    assert acc["accepted"] == sum(accepted) == 6 and acc["estimates"] == n
    assert acc["outcomes"] == {"too_few_estimates": 1, "low_confidence": 1, "accepted": 6}
    assert acc["changed"] == sum(row["changed"] == "1" for row in rows) >= 1
    assert sum(acc["fusion_outcomes"].values()) == n

    over_time = summary["accepted_extrinsic"]["error_over_time"]
    assert [e["frame"] for e in over_time] == list(range(n))
    assert [e["accepted"] for e in over_time] == accepted
    assert over_time[0]["source"] == "initial" and over_time[-1]["source"] == "accepted"
    e0 = expected_errors(T0, T_gt)  # nothing accepted yet: the initial extrinsic's error
    assert over_time[0]["rot_rmse_deg"] == pytest.approx(e0["rot_rmse_deg"], abs=1e-6)
    assert over_time[0]["trans_rmse_cm"] == pytest.approx(e0["trans_rmse_cm"], abs=1e-5)
    prev = None
    for row, e in zip(rows, over_time):
        T_acc = row_T(row, "accepted")
        err = expected_errors(T_acc, T_gt)
        assert e["rot_rmse_deg"] == pytest.approx(err["rot_rmse_deg"], abs=1e-6)
        assert e["trans_rmse_cm"] == pytest.approx(err["trans_rmse_cm"], abs=1e-5)
        assert float(row["accepted_rot_err_deg"]) == pytest.approx(err["rot_rmse_deg"], abs=1e-6)
        assert float(row["accepted_trans_err_cm"]) == pytest.approx(err["trans_rmse_cm"],
                                                                    abs=1e-5)
        assert e["L2"] == err["L2"]
        assert e["L2"]  # the gated and the junk estimates never reached the accepted extrinsic
        if prev is not None:  # the rate limit, per update
            D = T_acc @ np.linalg.inv(prev)
            ang = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
            assert ang <= params.fusion_max_step_rot_deg + 1e-6
            assert np.linalg.norm(D[:3, 3]) <= params.fusion_max_step_trans_m + 1e-6
        prev = T_acc
    # the raw estimate of the junk frame is far off; the accepted extrinsic is not
    junk = expected_errors(script[5][0], T_gt)["rot_rmse_deg"]
    assert junk > 10.0 and float(rows[5]["est_rot_err_deg"]) == pytest.approx(junk, abs=1e-6)
    assert float(rows[5]["accepted_rot_err_deg"]) < 2
    final = summary["accepted_extrinsic"]["final_error"]
    assert final == over_time[-1]
    assert final["rot_rmse_deg"] < over_time[0]["rot_rmse_deg"]
    assert final["trans_rmse_cm"] < over_time[0]["trans_rmse_cm"]
    assert summary["accepted_extrinsic"]["frames_within_L2"] == n
    assert summary["accepted_extrinsic"]["max_rot_rmse_deg"] == pytest.approx(
        max(expected_errors(row_T(row, "accepted"), T_gt)["rot_rmse_deg"] for row in rows),
        abs=1e-6)
    report = replay._format_report(summary)
    assert "fusion: temporal (window 4)" in report and "within L2 in 8/8 frames" in report


def accepted_over_time_expectations(rows, T_gt):
    """Return what summary.json must say of the accepted extrinsic, recomputed from results.csv.

    From the accepted pose of every row (the extrinsic in effect after the frame) against
    ``T_gt``, with this file's error formula: the L2 flags, frames until L2 (1 = after the first
    frame; None: never), the first frame from which it stays within L2 (None: not at the end).
    """
    l2 = [expected_errors(row_T(row, "accepted"), T_gt)["L2"] for row in rows]
    until = next((k + 1 for k, ok in enumerate(l2) if ok), None)
    stays = None
    if l2 and l2[-1]:
        stays = len(l2) - 1
        while stays > 0 and l2[stays - 1]:
            stays -= 1
    return l2, until, stays


def test_replay_default_refinement_path_summary(work):
    """The shipped defaults (windowed refinement, the gate): the summary's figures from the CSV.

    The shipped params file, geometry only (``refine.network: never``: a random tiny network's
    proposals would make the run depend on the precision ``auto`` picks under load), every
    estimate let through the confidence gate (``min_confidence`` 0, so that the gate's moves and
    the false accepts are exercised) and a start of the test's choosing 2.5 deg / 1.4 cm off:
    ``start_error`` is that start's error; ``false_accepts`` the accepted frames whose estimate
    is outside L2, and the accepted extrinsic's frames until / stays within L2 and error over
    time follow the accepted poses of results.csv; the latency figures are those of its latency
    column.
    """
    from ros2_projfusion.params import load_params_file

    n = 8
    bag = work / "bag_default_path"
    assert make_bag.main([str(bag), "--synthetic", str(n), "--seed", "5", "--quiet", *SMALL,
                          *RIG_ARGS]) == 0
    T0 = rigid((2.0, -1.5, 0.5), (1.0, 1.0, 0.0)) @ RIG_T
    start = expected_errors(T0, RIG_T)
    assert not start["L2"]                      # outside L2 (2.55 deg) by construction
    shipped = load_params_file(REPO / "config" / "calibration_node.yaml")
    assert shipped.refine_enabled                # the default path
    params = shipped.replace(min_confidence=0.0, **{"refine.network": "never"},
                             initial_extrinsic=[*map(float, T0[:3, 3]),
                                                *map(float, R_quat(T0[:3, :3]))])
    out = work / "out_default_path"
    opts = replay.ReplayOptions(bags=[str(bag)], params=params, out_dir=str(out),
                                overlays=False)
    summary = replay.Replay(opts).run()
    assert summary == read_summary(out) and summary["frames"] == n
    assert summary["fusion"]["kind"] == "refinement"
    rows = read_rows(out)
    assert len(rows) == n and all(row["est_x"] != "" for row in rows)
    ext, acc = summary["accepted_extrinsic"], summary["acceptance"]
    # the start: the params' initial extrinsic (the first frame starts there)
    assert_pose(rows[0], "init", T0, atol=1e-9)
    assert ext["start_error"]["rot_rmse_deg"] == pytest.approx(start["rot_rmse_deg"], abs=1e-9)
    assert ext["start_error"]["trans_rmse_cm"] == pytest.approx(start["trans_rmse_cm"],
                                                                abs=1e-8)
    # acceptance, and the false accepts recounted from the estimates' poses
    accepted = [row["accepted"] == "1" for row in rows]
    assert acc["estimates"] == n and acc["accepted"] == sum(accepted)
    assert acc["changed"] == sum(row["changed"] == "1" for row in rows)
    est_l2 = [expected_errors(row_T(row, "est"), RIG_T)["L2"] for row in rows]
    assert acc["false_accepts"] == sum(a and not ok for a, ok in zip(accepted, est_l2))
    for row, ok in zip(rows, est_l2):
        assert row["est_L2"] == str(int(ok))
    # the gate moved it (here from frame 6 on): the over-time figures are not a constant's
    assert acc["changed"] >= 1, "the gate never moved: the run no longer exercises the figures"
    # the accepted extrinsic: unmoved until the first accepted frame, then its errors by frame
    first = accepted.index(True)
    for row in rows[:first]:
        assert_pose(row, "accepted", T0, atol=1e-9)
    over_time = ext["error_over_time"]
    assert [e["frame"] for e in over_time] == list(range(n))
    assert [e["accepted"] for e in over_time] == accepted
    l2, until, stays = accepted_over_time_expectations(rows, RIG_T)
    for row, e, ok in zip(rows, over_time, l2):
        want = expected_errors(row_T(row, "accepted"), RIG_T)
        assert e["rot_rmse_deg"] == pytest.approx(want["rot_rmse_deg"], abs=1e-6)
        assert e["trans_rmse_cm"] == pytest.approx(want["trans_rmse_cm"], abs=1e-5)
        assert e["L2"] == ok
    assert ext["frames_until_L2"] == until
    assert ext["stays_within_L2_from"] == stays
    assert ext["frames_within_L2"] == sum(l2)
    assert ext["final_error"] == over_time[-1]
    assert ext["max_rot_rmse_deg"] == pytest.approx(
        max(expected_errors(row_T(row, "accepted"), RIG_T)["rot_rmse_deg"] for row in rows),
        abs=1e-6)
    # latency: the statistics of results.csv's latency column (the frames with an estimate)
    lat = np.array([float(row["latency_ms"]) for row in rows])
    assert lat.size == n and (lat > 0).all()
    got = summary["latency_ms"]
    assert got["median_per_frame"] == pytest.approx(np.median(lat), rel=1e-9)
    assert got["mean"] == pytest.approx(lat.mean(), rel=1e-9)
    assert got["p95"] == pytest.approx(np.percentile(lat, 95), rel=1e-9)
    assert got["max"] == pytest.approx(lat.max(), rel=1e-9)


def test_summary_figures_of_a_scripted_frame_sequence():
    """Frames whose estimates and accepted extrinsics are known offsets of the truth.

    The sequence goes into L2, out, in again, and accepts estimates within and outside L2: the
    summary's false accepts, frames until / stays within L2, start error and latency follow from
    the construction alone.
    """
    from types import SimpleNamespace

    from ros2_projfusion.replay.metrics import _Stats, add_frame, summarize

    T_gt = RIG_T
    # per frame: (estimate's offset or None, accepted, accepted extrinsic's offset, latency ms);
    # offsets as (Euler x-y-z deg, t cm): their errors are the vectors' norms
    start = ((3.0, 0.0, 0.0), (1.0, 0.0, 0.0))                      # 3 deg: outside L2
    script = [
        (((3.0, 0.0, 0.0), (1.0, 0.0, 0.0)), False, start, 5.0),     # acc out
        (((1.0, 0.0, 0.0), (1.0, 1.0, 0.0)), True, ((1.5, 0.0, 0.0), (1.0, 0.0, 0.0)), 40.0),
        (((1.0, 0.0, 0.0), (6.0, 0.0, 0.0)), True, ((1.0, 0.0, 0.0), (2.0, 0.0, 0.0)), 10.0),
        (None, False, ((2.2, 0.0, 0.0), (2.0, 0.0, 0.0)), None),     # no estimate; acc out
        (((0.5, 0.0, 0.0), (1.0, 0.0, 0.0)), True, ((0.5, 0.0, 0.0), (1.0, 0.0, 0.0)), 20.0),
        (((4.0, 0.0, 0.0), (0.0, 0.0, 0.0)), True, ((0.6, 0.0, 0.0), (1.0, 0.0, 0.0)), 80.0),
    ]
    s = _Stats()
    T_init = rigid(*start) @ T_gt
    for k, (est_off, ok, acc_off, latency) in enumerate(script):
        T_raw = None if est_off is None else rigid(*est_off) @ T_gt
        est = SimpleNamespace(T_raw=T_raw, T_init=T_init, per_step=[] if T_raw is None
                              else [T_raw], accepted=ok, changed=ok, confidence=0.9,
                              fusion_reason="", reason="" if ok else "gated",
                              stamp_ns=(k + 1) * 100_000_000)
        T_acc = rigid(*acc_off) @ T_gt
        add_frame(s, k, est, T_gt, T_acc, "accepted", latency)
        T_init = T_acc
    summary = summarize(s, steps=1)
    acc, ext = summary["acceptance"], summary["accepted_extrinsic"]
    assert acc["accepted"] == 4 and acc["estimates"] == 5
    assert acc["false_accepts"] == 2                 # frames 2 (6 cm) and 5 (4 deg)
    assert ext["start_error"]["rot_rmse_deg"] == pytest.approx(3.0, abs=1e-9)
    assert ext["start_error"]["trans_rmse_cm"] == pytest.approx(1.0, abs=1e-9)
    assert [e["L2"] for e in ext["error_over_time"]] == [False, True, True, False, True, True]
    assert ext["frames_until_L2"] == 2               # after frame 1: two frames processed
    assert ext["stays_within_L2_from"] == 4          # frame 3 is outside again
    assert ext["frames_within_L2"] == 4
    assert ext["final_error"]["rot_rmse_deg"] == pytest.approx(0.6, abs=1e-9)
    assert ext["max_rot_rmse_deg"] == pytest.approx(3.0, abs=1e-9)
    lat = summary["latency_ms"]                      # of 5, 10, 20, 40, 80 (no estimate: none)
    assert lat["median_per_frame"] == 20.0 and lat["max"] == 80.0
    assert lat["mean"] == pytest.approx(31.0) and lat["p95"] == pytest.approx(72.0)


def test_replay_without_ground_truth_gives_null_metrics(work, bags, checkpoint, capsys):
    out = work / "out_nogt"
    params = write_params(work / "params_nogt.yaml", steps=2)
    rc, cap = run_replay([bags["sqlite3"], "--params-file", params, "--checkpoint", checkpoint,
                          "--ground-truth", "none", "--max-frames", 1, "--out", out], capsys)
    assert rc == 0, cap.err
    summary = read_summary(out)
    assert summary["frames"] == 1 and summary["samples"] == 0
    assert len(summary["per_step"]) == 2
    for row in summary["per_step"]:
        assert set(row) == PER_STEP_KEYS
        assert all(row[k] is None for k in (*METRIC_KEYS, "L1", "L2"))
    assert summary["perturbation"] is None
    row = read_rows(out)[0]
    assert row["gt_x"] == "" and row["est_rot_err_deg"] == "" and row["est_x"] != ""
    assert "per-step metrics are null" in cap.out


# ------------------------------------------------------------------------------ another writer
def write_other_bag(path, frames, *, camera_info=True, points_type="sensor_msgs/msg/PointCloud2"):
    """Write a rosbag2 (sqlite3, version 8) with rosbags directly.

    Own topic names and frame ids, bgr8 images, a padded point layout, /tf_static in the
    LiDAR ← camera direction.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]

    def header(frame_id, ns):
        return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame_id)

    t0 = 1_650_000_000 * 10**9
    with Writer(path, version=8, storage_plugin=StoragePlugin.SQLITE3) as w:
        c_img = w.add_connection("/front/image_color", "sensor_msgs/msg/Image", typestore=ts)
        c_info = (w.add_connection("/front/info", "sensor_msgs/msg/CameraInfo", typestore=ts)
                  if camera_info else None)
        c_pts = w.add_connection("/velodyne_points", points_type, typestore=ts)
        c_tf = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=ts)
        # the inverse direction: parent = LiDAR, child = camera → T_lc = T_cl⁻¹
        T_lc = np.linalg.inv(frames[0].T_gt)
        tr, q = T_lc[:3, 3], _quat(T_lc[:3, :3])
        tfm = T["geometry_msgs/msg/TransformStamped"](
            header=header("velo_link", t0), child_frame_id="front_cam_optical",
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=tr[0], y=tr[1], z=tr[2]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))
        msg = T["tf2_msgs/msg/TFMessage"](transforms=[tfm])
        w.write(c_tf, t0, ts.serialize_cdr(msg, "tf2_msgs/msg/TFMessage"))
        for k, f in enumerate(frames):
            t_img = t0 + 50_000_000 + k * 100_000_000
            t_pts = t_img - 7_000_000  # LiDAR first, 7 ms before the camera
            h, wd = f.image.shape[:2]
            if camera_info:
                P = np.zeros(12)
                P.reshape(3, 4)[:, :3] = f.K
                info = T["sensor_msgs/msg/CameraInfo"](
                    header=header("front_cam_optical", t_img), height=h, width=wd,
                    distortion_model="plumb_bob", d=np.zeros(5), k=f.K.reshape(-1),
                    r=np.eye(3).reshape(-1), p=P, binning_x=0, binning_y=0,
                    roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0,
                                                              width=0, do_rectify=False))
                w.write(c_info, t_img, ts.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))
            if points_type == "sensor_msgs/msg/PointCloud2":
                n = len(f.points)
                rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                         ("pad", "<f4"), ("intensity", "<f4"), ("ring", "<u2"),
                                         ("pad2", "u1", 10)])
                rec["x"], rec["y"], rec["z"] = f.points[:, 0], f.points[:, 1], f.points[:, 2]
                rec["intensity"] = f.points[:, 3]
                PF = T["sensor_msgs/msg/PointField"]
                fields = [PF(name="x", offset=0, datatype=7, count=1),
                          PF(name="y", offset=4, datatype=7, count=1),
                          PF(name="z", offset=8, datatype=7, count=1),
                          PF(name="intensity", offset=16, datatype=7, count=1),
                          PF(name="ring", offset=20, datatype=4, count=1)]
                pts = T["sensor_msgs/msg/PointCloud2"](
                    header=header("velo_link", t_pts), height=1, width=n, fields=fields,
                    is_bigendian=False, point_step=32, row_step=32 * n,
                    data=np.frombuffer(rec.tobytes(), np.uint8), is_dense=True)
            else:  # a topic of the wrong type
                pts = T["sensor_msgs/msg/Image"](
                    header=header("velo_link", t_pts), height=1, width=1, encoding="mono8",
                    is_bigendian=0, step=1, data=np.zeros(1, np.uint8))
            w.write(c_pts, t_pts, ts.serialize_cdr(pts, points_type))
            bgr = np.ascontiguousarray(f.image[..., ::-1])
            img = T["sensor_msgs/msg/Image"](
                header=header("front_cam_optical", t_img), height=h, width=wd, encoding="bgr8",
                is_bigendian=0, step=3 * wd, data=bgr.reshape(-1))
            w.write(c_img, t_img, ts.serialize_cdr(img, "sensor_msgs/msg/Image"))
    return path


def _quat(R):
    return matrix_to_transform_fields(np.block([[R, np.zeros((3, 1))], [np.zeros((1, 3)), 1]]))[1]


OTHER_TOPICS = {"image_topic": "/front/image_color", "camera_info_topic": "/front/info",
                "points_topic": "/velodyne_points"}


@pytest.fixture(scope="module")
def other_frames():
    return small_frames(N, seed=40)


def test_replay_bag_of_another_writer(work, checkpoint, other_frames, capsys, estimates):
    bag = write_other_bag(work / "other", other_frames)
    params = write_params(work / "params_other.yaml", steps=2, **OTHER_TOPICS,
                          sync={"slop_s": 0.02})
    out = work / "out_other"
    rc, cap = run_replay([bag, "--params-file", params, "--checkpoint", checkpoint,
                          "--perturb", 10, 0.25, "--out", out], capsys)
    assert rc == 0, cap.err
    summary = read_summary(out)
    rows = read_rows(out)
    # the inverse /tf_static resolved: the ground truth is the frames' T_gt the bag was made of
    check_metrics(summary, rows, estimates, other_frames[0].T_gt, steps=2)
    assert {r["camera_frame"] for r in rows} == {"front_cam_optical"}
    assert {r["lidar_frame"] for r in rows} == {"velo_link"}
    assert all(abs(float(r["dt_ms"]) + 7.0) < 1e-6 for r in rows)


def test_ground_truth_from_params_entry(work, checkpoint, other_frames, capsys, estimates):
    bag = work / "other"
    if not bag.exists():
        write_other_bag(bag, other_frames)
    gt = [0.1, -0.2, 0.3, 0.5, -0.5, 0.5, 0.5]
    params = write_params(work / "params_gt.yaml", steps=1, **OTHER_TOPICS,
                          ground_truth_extrinsic=gt)
    out = work / "out_params_gt"
    rc, cap = run_replay([bag, "--params-file", params, "--checkpoint", checkpoint,
                          "--max-frames", 1, "--out", out], capsys)
    assert rc == 0, cap.err
    summary = read_summary(out)
    assert summary["ground_truth"]["frames_by_source"] == {"params": 1}
    rows = read_rows(out)
    check_metrics(summary, rows, estimates, pose_T(gt), steps=1)
    np.testing.assert_allclose([float(rows[0][f"gt_{k}"]) for k in POSE], gt, atol=1e-9)
    # no --perturb: the node's behaviour, starting from the params file's initial_extrinsic
    np.testing.assert_allclose([float(rows[0][f"init_{k}"]) for k in POSE],
                               [0, 0, 0, 0.5, -0.5, 0.5, 0.5], atol=1e-9)


# ------------------------------------------------------------------------------ plain MCAP
MSGDEFS = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "sensor_msgs/RegionOfInterest": "uint32 x_offset\nuint32 y_offset\nuint32 height\n"
                                    "uint32 width\nbool do_rectify\n",
    "sensor_msgs/PointField": "uint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\n"
                              "uint8 INT32=5\nuint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\n"
                              "string name\nuint32 offset\nuint8 datatype\nuint32 count\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Transform": "geometry_msgs/Vector3 translation\n"
                               "geometry_msgs/Quaternion rotation\n",
    "geometry_msgs/TransformStamped": "std_msgs/Header header\nstring child_frame_id\n"
                                      "geometry_msgs/Transform transform\n",
}
TOP = {
    "sensor_msgs/msg/Image": ("std_msgs/Header header\nuint32 height\nuint32 width\n"
                              "string encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
                              ["std_msgs/Header", "builtin_interfaces/Time"]),
    "sensor_msgs/msg/CameraInfo": ("std_msgs/Header header\nuint32 height\nuint32 width\n"
                                   "string distortion_model\nfloat64[] d\nfloat64[9] k\n"
                                   "float64[9] r\nfloat64[12] p\nuint32 binning_x\n"
                                   "uint32 binning_y\nsensor_msgs/RegionOfInterest roi\n",
                                   ["std_msgs/Header", "builtin_interfaces/Time",
                                    "sensor_msgs/RegionOfInterest"]),
    "sensor_msgs/msg/PointCloud2": ("std_msgs/Header header\nuint32 height\nuint32 width\n"
                                    "sensor_msgs/PointField[] fields\nbool is_bigendian\n"
                                    "uint32 point_step\nuint32 row_step\nuint8[] data\n"
                                    "bool is_dense\n",
                                    ["std_msgs/Header", "builtin_interfaces/Time",
                                     "sensor_msgs/PointField"]),
    "tf2_msgs/msg/TFMessage": ("geometry_msgs/TransformStamped[] transforms\n",
                               ["geometry_msgs/TransformStamped", "std_msgs/Header",
                                "builtin_interfaces/Time", "geometry_msgs/Transform",
                                "geometry_msgs/Vector3", "geometry_msgs/Quaternion"]),
}


def schema_text(msgtype):
    text, deps = TOP[msgtype]
    sep = "=" * 80
    return text + "".join(f"{sep}\nMSG: {d}\n{MSGDEFS[d]}" for d in deps)


def test_replay_plain_mcap_file(work, checkpoint, capsys, estimates):
    from mcap_ros2.writer import Writer
    frames = small_frames(N, seed=60)
    path = work / "plain.mcap"
    t0 = 1_600_000_000 * 10**9

    def hdr(frame_id, ns):
        return {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": frame_id}

    def tf(parent, child, T, ns):
        t, q = matrix_to_transform_fields(T)
        return {"header": hdr(parent, ns), "child_frame_id": child,
                "transform": {"translation": {"x": t[0], "y": t[1], "z": t[2]},
                              "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}}}

    # the ground truth through a chain: base_link → camera_optical and base_link → lidar
    T_bl = np.eye(4)
    T_bl[:3, 3] = [1.0, 0.0, 1.7]
    T_bc = T_bl @ np.linalg.inv(frames[0].T_gt)
    with open(path, "wb") as fh:
        w = Writer(fh)
        schemas = {m: w.register_msgdef(m, schema_text(m)) for m in TOP}
        w.write_message("/tf_static", schemas["tf2_msgs/msg/TFMessage"],
                        {"transforms": [tf("base_link", "camera_optical", T_bc, t0),
                                        tf("base_link", "lidar", T_bl, t0)]}, log_time=t0)
        for k, f in enumerate(frames):
            t = t0 + (k + 1) * 100_000_000
            h, wd = f.image.shape[:2]
            P = np.zeros((3, 4))
            P[:, :3] = f.K
            w.write_message("/camera/camera_info", schemas["sensor_msgs/msg/CameraInfo"], {
                "header": hdr("camera_optical", t), "height": h, "width": wd,
                "distortion_model": "plumb_bob", "d": [0.0] * 5, "k": f.K.reshape(-1).tolist(),
                "r": np.eye(3).reshape(-1).tolist(), "p": P.reshape(-1).tolist(),
                "binning_x": 0, "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0,
                        "do_rectify": False}}, log_time=t)
            w.write_message("/camera/image_raw", schemas["sensor_msgs/msg/Image"], {
                "header": hdr("camera_optical", t), "height": h, "width": wd,
                "encoding": "rgb8", "is_bigendian": 0, "step": 3 * wd,
                "data": f.image.tobytes()}, log_time=t)
            pts = f.points.astype("<f4")
            w.write_message("/lidar/points", schemas["sensor_msgs/msg/PointCloud2"], {
                "header": hdr("lidar", t + 2_000_000), "height": 1, "width": len(pts),
                "fields": [{"name": n, "offset": 4 * i, "datatype": 7, "count": 1}
                           for i, n in enumerate(("x", "y", "z", "intensity"))],
                "is_bigendian": False, "point_step": 16, "row_step": 16 * len(pts),
                "data": pts.tobytes(), "is_dense": True}, log_time=t + 2_000_000)
        w.finish()
    assert not (work / "metadata.yaml").exists()
    out = work / "out_plain"
    params = write_params(work / "params_plain.yaml", steps=1)
    rc, cap = run_replay([path, "--params-file", params, "--checkpoint", checkpoint,
                          "--perturb", 10, 0.25, "--out", out], capsys)
    assert rc == 0, cap.err
    summary = read_summary(out)
    assert summary["bags"][0]["kind"] == "mcap"
    # the ground truth through the base_link chain is the frames' T_gt
    check_metrics(summary, read_rows(out), estimates, frames[0].T_gt, steps=1)


# ------------------------------------------------------------------------------ broken bags
def error_lines(cap):
    lines = [ln for ln in cap.err.strip().splitlines() if ln.startswith("replay: error:")]
    assert "Traceback" not in cap.err
    return lines


def test_truncated_mcap_keeps_the_frames_before_the_cut(work, checkpoint, capsys, estimates):
    from mcap.reader import make_reader
    src = work / "bag_trunc_src"
    # ~0.7 MB a frame, 1 MiB chunks: two frames in the first chunk, the third in the last
    assert make_bag.main([str(src), "--synthetic", "3", "--seed", "9", "--quiet", "--width", "320",
                          "--height", "96", "--azimuth-step", "0.5", *RIG_ARGS]) == 0
    cut = work / "bag_trunc"
    shutil.copytree(src, cut)
    mcap_file = next(cut.glob("*.mcap"))
    with open(mcap_file, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes,
                        key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 2
    last = chunks[-1]
    with open(mcap_file, "r+b") as fh:
        fh.truncate(last.chunk_start_offset + last.chunk_length // 2)
    out = work / "out_trunc"
    params = write_params(work / "params_trunc.yaml", steps=1)
    rc, cap = run_replay([cut, "--params-file", params, "--checkpoint", checkpoint,
                          "--perturb", 10, 0.25, "--out", out], capsys)
    assert rc != 0
    lines = error_lines(cap)
    assert len(lines) == 1 and "truncated" in lines[0] and str(mcap_file) in lines[0]
    rows = read_rows(out)
    assert 1 <= len(rows) < 3
    summary = read_summary(out)
    assert summary["frames"] == len(rows) and not summary["complete"]
    assert "truncated" in summary["error"]
    check_metrics(summary, rows, estimates, RIG_T, steps=1)


def test_truncated_sqlite3_bag_is_one_clear_line(work, bags, checkpoint, capsys):
    cut = work / "bag_trunc_db3"
    shutil.copytree(bags["sqlite3"], cut)
    db = next(cut.glob("*.db3"))
    with open(db, "r+b") as fh:
        fh.truncate(db.stat().st_size * 2 // 3)
    rc, cap = run_replay([cut, "--checkpoint", checkpoint, "--out", work / "out_trunc_db3"],
                         capsys)
    assert rc != 0
    lines = error_lines(cap)
    assert len(lines) == 1 and str(cut) in lines[0]


def test_bag_without_camera_info_names_the_topic(work, checkpoint, other_frames, capsys):
    bag = write_other_bag(work / "no_info", other_frames[:1], camera_info=False)
    params = write_params(work / "params_noinfo.yaml", **OTHER_TOPICS)
    rc, cap = run_replay([bag, "--params-file", params, "--checkpoint", checkpoint,
                          "--out", work / "out_noinfo"], capsys)
    assert rc != 0
    lines = error_lines(cap)
    assert len(lines) == 1 and "'/front/info'" in lines[0] and "camera_info_topic" in lines[0]


def test_topic_of_the_wrong_type_cli(work, checkpoint, other_frames):
    bag = write_other_bag(work / "wrong_type", other_frames[:1],
                          points_type="sensor_msgs/msg/Image")
    params = write_params(work / "params_wrong.yaml", **OTHER_TOPICS)
    r = subprocess.run([sys.executable, "-m", "ros2_projfusion.replay", str(bag),
                        "--params-file", str(params), "--checkpoint", str(checkpoint),
                        "--out", str(work / "out_wrong")],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 1
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("replay: error:")
    assert "'/velodyne_points'" in lines[0] and "sensor_msgs/msg/Image" in lines[0]
    assert "expected sensor_msgs/msg/PointCloud2" in lines[0]


def test_bad_arguments_are_one_line(work, bags, capsys):
    bad = work / "bad_params.yaml"
    bad.write_text("projfusion_calibrator:\n  ros__parameters:\n    stepz: 3\n")
    for args, needle in [([bags["mcap"], "--params-file", bad], "stepz"),
                         ([work / "missing_bag"], "does not exist"),
                         ([bags["mcap"], "--params-file", bad.with_name("nope.yaml")], "nope"),
                         ([bags["mcap"], "--checkpoint", work / "nope.pt"], "nope.pt"),
                         ([bags["mcap"], "--perturb", -1, 0.1], "--perturb")]:
        rc, cap = run_replay([*args, "--out", work / "out_bad"], capsys)
        assert rc != 0
        lines = error_lines(cap)
        assert len(lines) == 1 and needle in lines[0]


# ------------------------------------------------------------------------------ LiDAR rings
def _ring_bag(work, name, monkeypatch=None, offset=0):
    """Write a 2-frame bag of the synthetic 16-laser LiDAR (clouds with a ring UINT16 field).

    ``offset`` is added to every ring index written (out of range from 1024 on).
    """
    if offset:
        real = make_bag._ring_field
        monkeypatch.setattr(make_bag, "_ring_field",
                            lambda frame: real(frame).astype(np.int64) + offset)
    bag = work / name
    assert make_bag.main([str(bag), "--synthetic", "2", "--seed", "3", "--lidar", "spinning16",
                          "--camera", "160", "48", "100", "--quiet"]) == 0
    return bag


def _ring_params(work, name):
    from ros2_projfusion.params import load_params_file
    return load_params_file(write_params(work / name, steps=1, **{
        "refine.enabled": True, "refine.network": "never", "refine.min_views": 1}))


@pytest.fixture
def refiner_rings(monkeypatch):
    """Return the (points, rings) the refinement's ``update`` got, frame by frame."""
    from projfusion_core.refine.windowed import WindowedCalibrator
    seen = []
    real = WindowedCalibrator.update

    def spy(self, image, points, K, stamp_ns, T_current, steps=3, rings=None):
        seen.append((np.asarray(points), rings))
        return real(self, image, points, K, stamp_ns, T_current, steps=steps, rings=rings)

    monkeypatch.setattr(WindowedCalibrator, "update", spy)
    return seen


def test_replay_hands_the_ring_field_to_the_refinement(work, refiner_rings):
    """A Velodyne-like ring field reaches the refinement: one ring per point, the point's laser."""
    bag = _ring_bag(work, "bag_rings")
    out = work / "out_rings"
    opts = replay.ReplayOptions(bags=[str(bag)], params=_ring_params(work, "params_rings.yaml"),
                                out_dir=str(out), overlays=False)
    summary = replay.Replay(opts).run()
    assert summary == read_summary(out) and summary["frames"] == 2
    assert len(refiner_rings) == 2
    for points, rings in refiner_rings:
        assert rings is not None and rings.shape == (len(points),)
        # spinning16: laser k looks at -15° + 2°·k
        el = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
        assert np.abs(el - (-15.0 + 2.0 * rings)).max() < 0.05
        assert len(np.unique(rings)) > 8
    assert summary["frames_by_ring_source"] == {"field": 2}
    assert summary["cloud_notes"] == {} and summary["bags"][0]["cloud_notes"] == {}


def test_replay_counts_a_ring_field_out_of_range(work, refiner_rings, monkeypatch):
    """Ring indices beyond any LiDAR's: the frames are used, rings inferred, the note counted."""
    bag = _ring_bag(work, "bag_bad_rings", monkeypatch, offset=2000)
    out = work / "out_bad_rings"
    opts = replay.ReplayOptions(bags=[str(bag)],
                                params=_ring_params(work, "params_bad_rings.yaml"),
                                out_dir=str(out), overlays=False)
    summary = replay.Replay(opts).run()
    assert summary["frames"] == 2 and len(refiner_rings) == 2
    assert all(rings is None for _, rings in refiner_rings)
    assert summary["frames_by_ring_source"] == {"inferred": 2}
    assert summary["cloud_notes"] == {"ring_out_of_range": 2}
    assert summary["bags"][0]["cloud_notes"] == {"ring_out_of_range": 2}
    assert read_summary(out)["cloud_notes"] == {"ring_out_of_range": 2}
