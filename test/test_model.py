"""The head, the checkpoint converter and the end-to-end chain against the authors' code.

The head fixture (everything after the encoders), the reference-checkpoint converter and the
end-to-end chain image + points → T after 3 steps, against tensors from the authors' code.
"""
from __future__ import annotations

import subprocess
import sys

from conftest import REPO_ROOT, require_shared
import numpy as np
import pytest
from test_network import expected_convergence_confidence
import torch

from projfusion_core.calibrator import Calibrator
from projfusion_core.checkpoint import (convert_reference_state_dict, load_checkpoint,
                                        load_state_dict_strict)
from projfusion_core.config import load_model_config
from projfusion_core.geometry import se3_exp
from projfusion_core.models.projfusion import EncoderCache, ProjFusion

FIXTURES = "fixtures"


def _load(name: str) -> dict:
    return torch.load(require_shared(FIXTURES) / name, weights_only=True)


@pytest.fixture(scope="module")
def fixtures() -> dict:
    return {"dino": _load("dinov2_vit_s14_depth2.pt"), "point": _load("pointgpt_encoder.pt"),
            "head": _load("projfusion_head.pt")}


def reference_checkpoint(fx: dict) -> dict:
    """Assemble a reference-format checkpoint from the three fixtures' state dicts."""
    model = {f"encoder.fnet_2d.module._net.{k}": v for k, v in fx["dino"]["state_dict"].items()}
    model |= {f"encoder.fnet_3d.module.{k}": v for k, v in fx["point"]["state_dict"].items()}
    model |= dict(fx["head"]["state_dict"])
    return {"model": model, "epoch": 0, "best_loss": 0.0}


@pytest.fixture(scope="module")
def converted(fixtures):
    config, state, report = convert_reference_state_dict(reference_checkpoint(fixtures))
    model = ProjFusion(config)
    load_state_dict_strict(model, state)
    return model.eval(), report


def _cache(fx: dict) -> EncoderCache:
    c = fx["head"]["cache"]
    return EncoderCache(c["feat_2d"], c["feat_3d"], c["xyz"], (16, 32), (224, 448))


def _K(fx: dict) -> torch.Tensor:
    ci = fx["head"]["camera_info"]
    K = torch.zeros(1, 3, 3)
    K[0, 0, 0], K[0, 1, 1], K[0, 0, 2], K[0, 1, 2], K[0, 2, 2] = (ci["fx"], ci["fy"], ci["cx"],
                                                                  ci["cy"], 1)
    return K


def test_converter_infers_the_fixture_architecture(converted, fixtures):
    model, report = converted
    cfg = model.config
    assert cfg.image_encoder.depth == 2 and cfg.image_encoder.embed_dim == 384
    assert cfg.point_encoder.depth == 2 and cfg.point_encoder.width == 384
    assert cfg.attention.num_heads == 6 and cfg.attention.head_dim == 64
    assert cfg.alignment.num_harmonics == 6 and abs(cfg.harmonic_omega0 - 0.33) < 1e-6
    assert (cfg.compat.translation_scale_quirk and cfg.compat.mirror_behind_camera
            and cfg.compat.index_grid)
    n_ref = len(reference_checkpoint(fixtures)["model"])
    assert report["mapped"] + len(report["unused"]) + len(report["constants"]) == n_ref
    # The harmonic constants the reference stores equal the ones we derive from the config.
    ref_freq = fixtures["head"]["state_dict"]["encoder.harmonic_embedding._frequencies"]
    torch.testing.assert_close(model.harmonic.frequencies, ref_freq, rtol=0, atol=0)


def test_unknown_reference_key_is_named(fixtures):
    ckpt = reference_checkpoint(fixtures)
    ckpt["model"]["rot_mlp.extra_layer.weight"] = torch.zeros(3)
    with pytest.raises(ValueError, match="rot_mlp.extra_layer.weight"):
        convert_reference_state_dict(ckpt)


def test_step1_intermediates(converted, fixtures):
    model, _ = converted
    fx = fixtures["head"]
    inter = fx["intermediates_step1"]
    with torch.inference_mode():
        xi, got = model.step(_cache(fixtures), fx["T_init"], _K(fixtures),
                             return_intermediates=True)
    proj = got["proj"]
    torch.testing.assert_close(proj["xyz_cam"], inter["xyz_cam"], atol=1e-6, rtol=0)
    torch.testing.assert_close(proj["uv"], inter["proj_uv"], atol=1e-5, rtol=0)
    # sin/cos(ω·uv) moves by at most ω_max·|Δuv|: float rounding of uv (which differs between
    # CPUs, e.g. AVX2 vs AVX-512 kernels) is amplified by the highest frequency (~10.7).
    uv_diff = float((proj["uv"] - inter["proj_uv"]).abs().max())
    atol_h3 = 1e-5 + float(model.harmonic.frequencies.max()) * uv_diff
    torch.testing.assert_close(got["harmonic_3d"], inter["harmonic_3d"], atol=atol_h3, rtol=0)
    torch.testing.assert_close(got["harmonic_2d"], inter["harmonic_2d"][0], atol=1e-5, rtol=0)
    torch.testing.assert_close(got["queries"], inter["rot_q_in"], atol=1e-5, rtol=0)
    # keys = point tokens ‖ the same harmonic embedding
    torch.testing.assert_close(got["keys"], inter["rot_kv_in"], atol=max(1e-5, atol_h3), rtol=0)
    torch.testing.assert_close(got["rot_attention"], inter["rot_cross_out"], atol=1e-5, rtol=0)
    torch.testing.assert_close(got["tsl_attention"], inter["tsl_cross_out"], atol=1e-5, rtol=0)
    torch.testing.assert_close(got["rot_aggregation"], inter["rot_agg"], atol=1e-5, rtol=0)
    torch.testing.assert_close(got["tsl_aggregation"], inter["tsl_agg"], atol=1e-5, rtol=0)
    torch.testing.assert_close(xi, fx["xi_step1"], atol=1e-6, rtol=0)
    # As the fixture notes: 21 of 128 centres are clamped at the first step.
    assert int((inter["proj_uv"].abs() >= 3.0 - 1e-6).any(-1).sum()) == 21


def test_each_step_from_the_reference_input(converted, fixtures):
    """Every step, fed the reference's previous T, reproduces ξ and T (atol 1e-6)."""
    model, _ = converted
    fx = fixtures["head"]
    T_prev = fx["T_init"]
    with torch.inference_mode():
        for k in range(3):
            xi = model.step(_cache(fixtures), T_prev, _K(fixtures))
            torch.testing.assert_close(xi, fx["xi_steps"][:, k], atol=1e-6, rtol=0)
            torch.testing.assert_close(se3_exp(xi) @ T_prev, fx["T_steps"][:, k], atol=1e-6, rtol=0)
            T_prev = fx["T_steps"][:, k]


def test_chained_three_steps_from_the_cache(converted, fixtures):
    model, _ = converted
    fx = fixtures["head"]
    with torch.inference_mode():
        Ts = model.refine(_cache(fixtures), fx["T_init"], _K(fixtures), steps=3)
    for k in range(3):
        torch.testing.assert_close(Ts[k], fx["T_steps"][:, k], atol=2e-5, rtol=0)


def test_done_when_reference_checkpoint_to_three_extrinsics(fixtures, tmp_path):
    """Reference ckpt → projfusion-import-reference CLI → Calibrator → the fixture's 3 T's."""
    src, dst = tmp_path / "model_ref.pth", tmp_path / "ours.pt"
    torch.save(reference_checkpoint(fixtures), src)
    run = subprocess.run([sys.executable, "-m", "projfusion_core.checkpoint", str(src), str(dst)],
                         cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "keys mapped" in run.stdout
    calibrator = Calibrator.from_checkpoint(dst)
    head = fixtures["head"]
    K = head["camera_info_raw"]["K_resized_float64"].numpy()
    image = fixtures["dino"]["input_uint8_hwc"].numpy()
    points = fixtures["point"]["input_points_m"][0].numpy()
    result = calibrator.calibrate(image, points, K, head["T_init"][0].numpy(), steps=3)
    for k in range(3):
        np.testing.assert_allclose(result.per_step[k], head["T_steps"][0, k].numpy(), atol=2e-5,
                                   rtol=0)
    # The confidence is the documented exp(−(‖ω‖/1° + ‖v‖/2.5 cm)) of the last update, here
    # recomputed from the REFERENCE's third ξ (≈ 3e-5: compared in log space, −log ≈ 10.4).
    # The chain reproduces that ξ to ~1e-5, i.e. −log(confidence) to ~1e-3.
    expected = expected_convergence_confidence(head["xi_steps"][0, 2].double().numpy())
    assert result.confidence > 0.0
    np.testing.assert_allclose(-np.log(result.confidence), -np.log(expected), atol=0.01, rtol=0)


def test_checkpoint_round_trip_and_strict_errors(tmp_path):
    torch.manual_seed(0)  # random weights / inputs: the same on every run, in any order
    from projfusion_core.checkpoint import save_checkpoint
    cfg = load_model_config("small_cpu")
    model = ProjFusion(cfg)
    path = save_checkpoint(tmp_path / "m.pt", model, {"note": "unit test"})
    loaded, meta = load_checkpoint(path)
    assert meta["note"] == "unit test" and "git_commit" in meta
    # the same names in the same order (zip alone would stop at the shorter one), then values
    assert list(loaded.state_dict()) == list(model.state_dict())
    for (k, a), (k2, b) in zip(model.state_dict().items(), loaded.state_dict().items(),
                               strict=True):
        assert k == k2 and torch.equal(a, b), k
    state = dict(model.state_dict())
    state.pop("rot_head.out.weight")
    state["bogus.key"] = torch.zeros(1)
    with pytest.raises(RuntimeError, match=r"missing keys.*rot_head\.out\.weight"
                                           r".*unexpected keys.*bogus\.key"):
        load_state_dict_strict(ProjFusion(cfg), state)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt"):
        load_checkpoint(tmp_path / "junk.pt")
