"""projfusion-eval's bookkeeping: errors per step and the baselines beside them."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from projfusion_core.data.frame import Frame
from projfusion_core.data.perturbation import perturb, sample_perturbation
from projfusion_core.data.synthetic import nominal_extrinsic
from projfusion_core.evaluate import evaluate, format_table
from projfusion_core.geometry import calibration_errors, se3_exp_np, se3_log_np


class _Halfway:
    """A stand-in calibrator that knows each frame's ground truth (by its image).

    Step k moves half of the remaining se(3) way to it, so the expected errors are known in closed
    form.
    """

    def __init__(self, truth_of_image: dict):
        self.truth = truth_of_image

    def calibrate_batch(self, items, steps):
        out = []
        for image, _, _, T_inits in items:
            gt = self.truth[id(image)]
            res = []
            for T in np.asarray(T_inits):
                per_step = []
                for _ in range(steps):
                    T = se3_exp_np(0.5 * se3_log_np(T @ np.linalg.inv(gt))) @ gt
                    per_step.append(T)
                res.append(SimpleNamespace(per_step=per_step, T_cl=T, timings={"total_ms": 1.0}))
            out.append(res)
        return out


def test_per_step_errors_and_baselines_against_independent_expectations(monkeypatch):
    rng = np.random.default_rng(0)
    T_nom = nominal_extrinsic()
    frames = []
    for i in range(5):
        T_gt = se3_exp_np(rng.normal(size=6) * 0.05) @ T_nom
        frames.append(Frame(image=np.zeros((4, 4, 3), np.uint8), points=np.zeros((1, 4)),
                            K=np.eye(3), T_gt=T_gt, frame_id=str(i),
                            meta={"T_nominal": T_nom}))
    cal = _Halfway({id(f.image): f.T_gt for f in frames})
    out = evaluate(cal, frames, steps=2, perturb_range=(10.0, 0.5), perturb_rows=None,
                   seed=3, batch=2, progress=False)
    # the start: the protocol's draws from the same seed, in frame order
    r2 = np.random.default_rng(3)
    T0 = [perturb(f.T_gt, sample_perturbation(r2, 10.0, 0.5, 1)[0]) for f in frames]
    e0 = calibration_errors(np.stack(T0), np.stack([f.T_gt for f in frames]))
    assert np.isclose(out["initial"]["rot_rmse_deg"]["mean"], e0["rot_rmse_deg"].mean())
    assert np.isclose(out["initial"]["trans_rmse_cm"]["mean"], e0["trans_rmse_cm"].mean())
    # halfway per step: the rotation angle and the se(3) log halve, so step k's rotation error
    # is 2^-k of the start's (rotation RMSE is Euler-angle based: compare against the same)
    for k, row in enumerate(out["per_step"], start=1):
        Tk = [se3_exp_np(0.5 ** k * se3_log_np(t @ np.linalg.inv(f.T_gt))) @ f.T_gt
              for t, f in zip(T0, frames)]
        ek = calibration_errors(np.stack(Tk), np.stack([f.T_gt for f in frames]))
        assert np.isclose(row["rot_rmse_deg"]["mean"], ek["rot_rmse_deg"].mean())
        assert np.isclose(row["trans_rmse_cm"]["mean"], ek["trans_rmse_cm"].mean())
        assert row["rot_rmse_deg"]["mean"] < out["initial"]["rot_rmse_deg"]["mean"]
    # the nominal rig's baseline: the error of answering T_nominal
    en = calibration_errors(np.stack([T_nom] * 5), np.stack([f.T_gt for f in frames]))
    assert np.isclose(out["nominal_baseline"]["trans_rmse_cm"]["mean"], en["trans_rmse_cm"].mean())
    table = format_table(out["per_step"], "t", {"start": out["initial"],
                                                "nominal rig": out["nominal_baseline"]})
    assert "start" in table and "nominal rig" in table


def test_window_mode_stages_baselines_and_json(tmp_path):
    """projfusion-eval --window on two small synthetic drives: stages, baselines, JSON.

    The stages, the nominal-rig baseline (checked against the drives' own rigs) and the JSON
    layout the issue names.
    """
    import json

    from projfusion_core.data.drives import synthetic_drive
    from projfusion_core.evaluate import main
    out = tmp_path / "w.json"
    rc = main(["--dataset", "synthetic", "--seed", "9", "--drives", "2", "--window", "3",
               "--rig-offset", "0.3", "5", "--perturb", "2", "0.1", "--refine-network", "never",
               "--render-workers", "0", "--quiet", "--json", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["mode"] == "window" and res["windows"] == 2
    stages = {s["stage"]: s for s in res["stages"]}
    assert set(stages) == {"initial", "refined", "accepted"}      # no network asked
    for s in stages.values():
        assert set(s["rot_rmse_deg"]) == {"mean", "median", "std"} and 0 <= s["L2"] <= 1
    nominal = [calibration_errors(d.T_nominal, d.T_gt)["trans_rmse_cm"][0]
               for d in (synthetic_drive(9 * 1000 + k, 3, rig_offset=(0.3, 5.0)) for k in range(2))]
    assert np.isclose(res["nominal_baseline"]["trans_rmse_cm"]["mean"], np.mean(nominal))
    assert res["nominal_baseline"]["trans_rmse_cm"]["mean"] > 20.0     # 0.3 m off nominal
    assert set(res["confidence"]) == {"auroc_L2", "threshold", "L2_above_threshold",
                                      "fraction_above_threshold"}
    assert stages["refined"]["rot_rmse_deg"]["mean"] < stages["initial"]["rot_rmse_deg"]["mean"]


class _Recorder:
    """Calibrates nothing (returns the start); records the images and crops it was given."""

    def __init__(self):
        self.images = []

    def calibrate_batch(self, items, steps):
        out = []
        for image, _, _, T_inits in items:
            self.images.append(np.array(image))
            out.append([SimpleNamespace(per_step=[T] * steps, T_cl=T, timings={"total_ms": 0.0})
                        for T in np.asarray(T_inits)])
        return out


def test_distorted_frames_reach_the_network_rectified():
    """A frame with plumb_bob distortion is rectified before the (pinhole) network sees it.

    Expected image: OpenCV's own undistortion of the frame, K kept as the new camera matrix (what
    the pipeline does); an undistorted frame passes untouched.
    """
    cv2 = __import__("cv2")
    rng = np.random.default_rng(5)
    image = np.zeros((120, 160, 3), np.uint8)
    for r in range(0, 120, 12):                 # a grid: distortion bends its lines
        image[r:r + 2] = 255
    for c in range(0, 160, 16):
        image[:, c:c + 2] = 200
    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    D = np.array([-0.3, 0.1, 0.001, -0.002, 0.0])
    T_gt = nominal_extrinsic()
    frames = [Frame(image=image, points=rng.normal(size=(50, 4)), K=K, D=D, T_gt=T_gt,
                    frame_id="distorted", distortion_model="plumb_bob"),
              Frame(image=image, points=rng.normal(size=(50, 4)), K=K, D=np.zeros(5), T_gt=T_gt,
                    frame_id="pinhole", distortion_model="plumb_bob")]
    cal = _Recorder()
    evaluate(cal, frames, steps=1, perturb_range=(1.0, 0.1), perturb_rows=None, seed=0,
             progress=False)
    expected = cv2.undistort(image, K, D, None, K)
    assert np.abs(expected.astype(int) - image).mean() > 5       # the rectification matters here
    np.testing.assert_array_equal(cal.images[0], expected)
    np.testing.assert_array_equal(cal.images[1], image)


def test_confidence_latency_is_the_whole_per_start_time(monkeypatch):
    """With ``confidence`` the latency is the wall time of everything done for one start.

    A stand-in estimator takes ≥ 40 ms a call (its network part reports 1 ms, as the old
    latency counted, divided by the batch): the reported median must be ≥ 40 ms.
    """
    import time as _time

    import projfusion_core.confidence as conf_mod

    class _SlowEstimator:
        mapping = SimpleNamespace(threshold=0.5, fit={"auroc": 1.0})

        def __init__(self, calibrator):
            pass

        def __call__(self, image, points, K, T, steps, D, model):
            _time.sleep(0.04)
            res = SimpleNamespace(per_step=[T] * steps, T_cl=T, timings={"total_ms": 1.0})
            return SimpleNamespace(result=res, confidence=0.7)

    monkeypatch.setattr(conf_mod, "ConfidenceEstimator", _SlowEstimator)
    rng = np.random.default_rng(1)
    frames = [Frame(image=np.zeros((4, 4, 3), np.uint8), points=rng.normal(size=(10, 4)),
                    K=np.eye(3), T_gt=nominal_extrinsic(), frame_id=str(i)) for i in range(4)]
    out = evaluate(_Recorder(), frames, steps=1, perturb_range=(1.0, 0.1), perturb_rows=None,
                   seed=0, batch=4, progress=False, confidence=True, draws=2)
    assert out["samples"] == 8
    assert out["latency_ms"]["median_per_frame"] >= 40.0


def _square_and_pid(k: int) -> tuple[int, int]:
    import os
    return k * k, os.getpid()


def test_prefetched_makes_items_ahead_in_another_process_in_order():
    """Rendering overlaps calibration: items come in key order, made by a worker process."""
    import os

    from projfusion_core.data.prefetch import prefetched
    keys = [3, 1, 4, 1, 5, 9, 2]
    inline = list(prefetched(_square_and_pid, keys, workers=0))
    assert [v for v, _ in inline] == [k * k for k in keys]
    assert {pid for _, pid in inline} == {os.getpid()}
    ahead = list(prefetched(_square_and_pid, keys, workers=1))
    assert [v for v, _ in ahead] == [k * k for k in keys]
    pids = {pid for _, pid in ahead}
    assert len(pids) == 1 and os.getpid() not in pids


def test_refine_set_reaches_the_settings_and_refuses_what_it_cannot_set(capsys):
    """``--refine-set KEY=VALUE``: JSON values typed, unknown keys and keys with options named."""
    from projfusion_core.evaluate import main
    from projfusion_core.evaluate_window import _settings_overrides
    got = _settings_overrides(["prior_weight=0.1", "starts=4", "level_steps=[[1, 2], [3]]",
                               "cross_ring_weight=0"])
    assert got == {"prior_weight": 0.1, "starts": 4, "level_steps": [[1, 2], [3]],
                   "cross_ring_weight": 0}
    assert isinstance(got["starts"], int)
    base = ["--dataset", "synthetic", "--seed", "9", "--drives", "1", "--window", "2",
            "--refine-network", "never", "--render-workers", "0", "--quiet"]
    for item, says in (("network=never", "network has its own option, --refine-network"),
                       ("window_size=3", "window_size has its own option, --window"),
                       ("bogus=1", "expected KEY=VALUE with KEY one of"),
                       ("prior_weight", "expected KEY=VALUE")):
        assert main(base + ["--refine-set", item]) == 2
        err = capsys.readouterr().err
        assert says in err and item in err, err
