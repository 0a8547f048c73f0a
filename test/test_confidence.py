"""Confidence: hypothesis offsets, the logistic mapping, the estimator's single encoder pass."""
from __future__ import annotations

import numpy as np
import pytest
from test_network import kitti_like_T, random_frame, tiny_config
import torch

from projfusion_core.calibrator import CalibrationResult, Calibrator
from projfusion_core.confidence import (confidence_report, ConfidenceEstimator, ConfidenceMapping,
                                        default_mapping, FEATURES, hypothesis_offsets)
from projfusion_core.models.projfusion import ProjFusion


def logistic_confidence(mapping: ConfidenceMapping, features: dict[str, float]) -> float:
    """Recompute the documented mapping: σ(Σ_i w_i·(x_i − mean_i)/std_i + bias)."""
    z = sum(w * (features[name] - m) / sd for name, w, m, sd in
            zip(mapping.features, mapping.weights, mapping.mean, mapping.std))
    return float(1.0 / (1.0 + np.exp(-(z + mapping.bias))))


def rotation_deg(axis: np.ndarray, angle_deg: float) -> np.ndarray:
    """Rodrigues: the rotation by ``angle_deg`` about ``axis``."""
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    A = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.radians(angle_deg)
    return np.eye(3) + np.sin(t) * A + (1 - np.cos(t)) * A @ A


def rigid(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


class DisagreeingCalibrator:
    """Stand-in calibrator with scripted hypotheses.

    The main run moves ``T_init`` by the same update ``STEP`` each step; every other hypothesis
    lands at ``D_j · ref``, ``ref`` the main result the estimator must compare with (its step-k
    result for probes at step k, its final result for full runs), so that ``D_j`` IS the
    disagreement of hypothesis j.
    """

    metadata: dict = {}
    STEP = rigid(rotation_deg([0.3, -1.0, 0.2], 0.7), [0.01, -0.004, 0.02])

    def __init__(self, disagreements: np.ndarray) -> None:
        self.disagreements = np.asarray(disagreements, dtype=np.float64)

    def _main(self, T_init: np.ndarray, steps: int) -> CalibrationResult:
        per_step, T = [], np.asarray(T_init, dtype=np.float64)
        for _ in range(steps):
            T = self.STEP @ T
            per_step.append(T)
        return CalibrationResult(T_cl=T, per_step=per_step, confidence=1.0, xi_last=np.zeros(6))

    def _landed(self, ref: np.ndarray, count: int) -> list[CalibrationResult]:
        assert count == len(self.disagreements)
        return [CalibrationResult(T_cl=D @ ref, per_step=[D @ ref], confidence=1.0,
                                  xi_last=np.zeros(6))
                for D in self.disagreements]

    def calibrate_hypotheses(self, image, points, K, T_inits, steps=3, shared_crop=False):
        main = self._main(T_inits[0], steps)
        return [main, *self._landed(main.T_cl, len(T_inits) - 1)]

    def calibrate_probed(self, image, points, K, T_init, steps, probe_offsets, probe_step=None,
                         probe_precision=None):
        main = self._main(T_init, steps)
        k = steps if probe_step is None else probe_step
        return main, self._landed(main.per_step[k - 1], len(probe_offsets))


@pytest.mark.parametrize("origin", ["estimate", "first_step", "initial"])
def test_confidence_drops_when_the_hypotheses_disagree(origin: str):
    """The confidence falls as the hypotheses' disagreement grows.

    The self-consistency features are log1p of the hypotheses' rotation (°) and translation (cm)
    distance from the main result, and the confidence falls as that disagreement grows — checked
    against features computed from the scripted disagreements themselves.
    """
    rng = np.random.default_rng(11)
    mapping = default_mapping()
    image = np.zeros((8, 8, 3), np.uint8)                 # unused: no alignment, scripted runs
    points, K = np.zeros((16, 3), np.float32), np.eye(3)

    def estimate(rot_deg: float, trans_cm: float) -> tuple[float, dict]:
        # 7 other hypotheses, each off by exactly rot_deg and trans_cm along its own axes
        D = [rigid(rotation_deg(rng.normal(size=3), rot_deg),
                   trans_cm / 100 * (u := rng.normal(size=3)) / np.linalg.norm(u))
             for _ in range(7)]
        est = ConfidenceEstimator(DisagreeingCalibrator(np.stack(D)), mapping=mapping,
                                  origin=origin, use_alignment=False)
        out = est(image, points, K, kitti_like_T(), steps=3)
        expected = {"log_spread_rot_deg": np.log1p(rot_deg),
                    "log_spread_trans_cm": np.log1p(trans_cm),
                    "align_fraction": 0.5, "align_margin": 0.0,      # the no-alignment values
                    "log_step_rot_deg": 0.0, "log_step_trans_cm": 0.0}
        assert out.features == pytest.approx(expected, abs=1e-6)
        assert out.confidence == pytest.approx(logistic_confidence(mapping, expected), rel=1e-6,
                                               abs=1e-12)
        return out.confidence, out.features

    agree, _ = estimate(0.0, 0.0)
    spreads = [(0.3, 0.8), (1.0, 2.5), (2.0, 5.0), (8.0, 20.0)]
    confidences = [estimate(r, t)[0] for r, t in spreads]
    assert agree > mapping.threshold > estimate(2.0, 5.0)[0]    # agreeing passes, 2°/5 cm fails
    assert all(a > b for a, b in zip([agree, *confidences], confidences))   # strictly falling
    # each kind of disagreement counts on its own
    assert estimate(2.0, 0.0)[0] < agree and estimate(0.0, 5.0)[0] < agree


def test_hypothesis_offsets_have_the_requested_magnitudes():
    G = hypothesis_offsets(8, 2.0, 0.1, seed=3)
    assert G.shape == (8, 4, 4) and np.allclose(G[0], np.eye(4))
    for g in G[1:]:
        angle = np.degrees(np.arccos((np.trace(g[:3, :3]) - 1) / 2))
        assert angle == pytest.approx(2.0, abs=1e-9)
        assert np.allclose(g[:3, :3] @ g[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_array_equal(G, hypothesis_offsets(8, 2.0, 0.1, seed=3))


def test_logistic_fit_separates_and_picks_a_precise_threshold():
    rng = np.random.default_rng(0)
    n = 400
    y = rng.random(n) < 0.6
    x = rng.normal(size=(n, len(FEATURES)))
    x[:, 0] -= 2.0 * y          # small spread ⇒ success
    x[:, 2] += 1.5 * y          # alignment optimum ⇒ success
    m = ConfidenceMapping.fit_logistic(x, y.astype(float), fit_info={"seed": 0})
    conf = m.predict(x)
    assert m.weights[0] < 0 and m.weights[2] > 0
    rep = confidence_report(conf, y, m.threshold)
    assert rep["auroc_L2"] > 0.9 and rep["L2_above_threshold"] >= 0.95
    assert m.fit["seed"] == 0 and m.fit["samples"] == n
    again = ConfidenceMapping.from_dict(m.to_dict())
    np.testing.assert_allclose(again.predict(x), conf)


def test_confidence_report_by_hand():
    conf = np.array([0.9, 0.8, 0.3, 0.2])
    labels = np.array([True, False, True, False])
    rep = confidence_report(conf, labels, threshold=0.5)
    # Pairs (pos, neg): (0.9, 0.8) ✓, (0.9, 0.2) ✓, (0.3, 0.8) ✗, (0.3, 0.2) ✓ → 3/4.
    assert rep["auroc_L2"] == pytest.approx(0.75)
    assert rep["fraction_above_threshold"] == 0.5 and rep["L2_above_threshold"] == 0.5


@pytest.mark.parametrize("origin", ["estimate", "first_step", "initial"])
def test_estimator_runs_the_encoders_once_for_eight_hypotheses(origin):
    torch.manual_seed(0)  # random weights / inputs: the same on every run, in any order
    model = ProjFusion(tiny_config())
    calls = {"image": 0}
    model.image_encoder.register_forward_hook(
        lambda *a: calls.__setitem__("image", calls["image"] + 1))
    est = ConfidenceEstimator(Calibrator(model), mapping=default_mapping(), origin=origin)
    assert est.settings["origin"] == origin
    image, pts, K = random_frame(np.random.default_rng(5), n=4000)
    out = est(image, pts, K, kitti_like_T(), steps=2)
    assert calls["image"] == 1 and len(out.hypotheses) == 8
    assert set(out.features) == set(FEATURES)
    assert all(np.isfinite(v) for v in out.features.values())
    # the confidence is the mapping's logistic of these features, recomputed here
    assert out.confidence == pytest.approx(logistic_confidence(default_mapping(), out.features),
                                           abs=1e-12)
    assert out.result.confidence == out.confidence


def test_probes_run_with_the_last_step():
    # Probes start at G·T_prev (T_prev: the estimate before the last step) and take one step in
    # the last step's batch: the identity probe is the main run's last step itself, and the main
    # run equals a plain calibration.
    torch.manual_seed(1)
    cal = Calibrator(ProjFusion(tiny_config()))
    image, pts, K = random_frame(np.random.default_rng(6), n=4000)
    T0 = kitti_like_T()
    offsets = hypothesis_offsets(3, 2.0, 0.1, seed=0)
    main, probes = cal.calibrate_probed(image, pts, K, T0, 3, offsets)
    plain = cal.calibrate(image, pts, K, T0, 3)
    for a, b in zip(main.per_step, plain.per_step):
        np.testing.assert_allclose(a, b, atol=1e-5)
    np.testing.assert_allclose(probes[0].T_cl, plain.T_cl, atol=1e-5)
    assert len(probes) == 3 and len(probes[1].per_step) == 1 and len(main.timings["steps_ms"]) == 3
    # probe 1 started at G_1·T_prev: one step from there, as a plain 1-step run from that start
    start = offsets[1] @ plain.per_step[1]
    # (the points are chosen with T_init's crop, so compare with a run that shares that crop)
    shared = cal.calibrate_hypotheses(image, pts, K, np.stack([T0, start]), 1, shared_crop=True)[1]
    np.testing.assert_allclose(probes[1].T_cl, shared.T_cl, atol=1e-5)
    # probes in the first step's batch: the identity probe is the main run's first step
    main1, probes1 = cal.calibrate_probed(image, pts, K, T0, 3, offsets, probe_step=1)
    np.testing.assert_allclose(probes1[0].T_cl, plain.per_step[0], atol=1e-5)
    np.testing.assert_allclose(main1.T_cl, plain.T_cl, atol=1e-5)
    with pytest.raises(ValueError, match="steps must be >= 1"):
        cal.calibrate_probed(image, pts, K, T0, 0, offsets)


def test_probes_in_their_own_reduced_precision_batch():
    # probe_precision runs the probes' step in a batch of its own under bf16 autocast: the main
    # run stays exactly the plain fp32 calibration, the probes move by bf16 rounding only.
    torch.manual_seed(1)
    cal = Calibrator(ProjFusion(tiny_config()))
    image, pts, K = random_frame(np.random.default_rng(6), n=4000)
    T0 = kitti_like_T()
    offsets = hypothesis_offsets(4, 2.0, 0.1, seed=0)[1:]
    plain = cal.calibrate(image, pts, K, T0, 3)
    ref_main, ref_probes = cal.calibrate_probed(image, pts, K, T0, 3, offsets, probe_step=1)
    main, probes = cal.calibrate_probed(image, pts, K, T0, 3, offsets, probe_step=1,
                                        probe_precision="bf16-all")
    for a, b in zip(main.per_step, plain.per_step):
        np.testing.assert_allclose(a, b, atol=1e-5)
    assert len(probes) == 3 and main.timings["probe_precision"] == "bf16-all"
    moved = [np.abs(p.T_cl - r.T_cl).max() for p, r in zip(probes, ref_probes)]
    assert 0 < max(moved) < 5e-3          # bf16 (8-bit mantissa) changed them, a little
    # probes at the last step: the main run's last update is its own, not a probe's
    main3, probes3 = cal.calibrate_probed(image, pts, K, T0, 3, offsets, probe_precision="bf16-all")
    np.testing.assert_allclose(main3.T_cl, plain.T_cl, atol=1e-5)
    np.testing.assert_allclose(main3.xi_last, plain.xi_last, atol=1e-5)
    _, ref3 = cal.calibrate_probed(image, pts, K, T0, 3, offsets)
    for p, r in zip(probes3, ref3):   # each probe's update is its own (bf16 rounding apart)
        np.testing.assert_allclose(p.xi_last, r.xi_last, atol=5e-3)
    assert len({tuple(np.round(p.xi_last, 8)) for p in probes3}) == len(probes3)   # not copies
    # no probes at all
    main0, none = cal.calibrate_probed(image, pts, K, T0, 3, offsets[:0], probe_step=1,
                                       probe_precision="bf16-all")
    assert none == [] and main0.timings["probes"] == 0
    np.testing.assert_allclose(main0.T_cl, plain.T_cl, atol=1e-5)
    with pytest.raises(ValueError, match="probe_precision"):
        cal.calibrate_probed(image, pts, K, T0, 3, offsets, probe_precision="int4")


def test_probe_precision_choice(monkeypatch):
    torch.manual_seed(0)  # random weights / inputs: the same on every run, in any order
    import projfusion_core.confidence as confidence
    model = ProjFusion(tiny_config())
    fp32, all16 = Calibrator(model), Calibrator(model, precision="bf16-all")
    monkeypatch.setattr(confidence, "bf16_is_fast", lambda device: True)
    assert ConfidenceEstimator(fp32, mapping=default_mapping()).probe_precision == "bf16-all"
    # the calibrator's step already runs in bf16: the probes share its batch (and the mapping
    # records that they ran in bf16)
    shared = ConfidenceEstimator(all16, mapping=default_mapping())
    assert shared.probe_precision is None and shared.settings["probe_precision"] == "bf16-all"
    # a mapping fitted with fp32 probes keeps them
    fitted = default_mapping()
    fitted.fit = {"samples": 10, "estimator": {"origin": "first_step", "probe_precision": None}}
    assert ConfidenceEstimator(fp32, mapping=fitted).probe_precision is None
    assert ConfidenceEstimator(fp32, mapping=fitted,
                               probe_precision="bf16-all").probe_precision == "bf16-all"
    monkeypatch.setattr(confidence, "bf16_is_fast", lambda device: False)
    est = ConfidenceEstimator(fp32, mapping=default_mapping())
    assert est.probe_precision is None and est.settings["probe_precision"] is None
    with pytest.raises(ValueError, match="probe_precision"):
        ConfidenceEstimator(fp32, mapping=default_mapping(), probe_precision="fp8")
