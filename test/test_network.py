"""Network-level behaviour: configs, shapes and parameter counts, encode-once, where T enters."""
from __future__ import annotations

import contextlib
import dataclasses

from conftest import require_shared
import numpy as np
import pytest
import torch

from projfusion_core.calibrator import Calibrator
from projfusion_core.config import load_model_config, ModelConfig
from projfusion_core.geometry import se3_exp
from projfusion_core.models.projection import (CoordinateAlignment, HarmonicEmbedding,
                                               patch_grid_coordinates)
from projfusion_core.models.projfusion import ProjFusion

TSV = "fixtures/reference_checkpoint_keys.tsv"


def tiny_config() -> ModelConfig:
    cfg = load_model_config("small_cpu")
    return dataclasses.replace(
        cfg, image_size=(56, 112),
        image_encoder=dataclasses.replace(cfg.image_encoder, embed_dim=48, depth=1, num_heads=2),
        point_encoder=dataclasses.replace(cfg.point_encoder, num_points=512, num_groups=16,
                                          group_size=16, width=48, depth=1, num_heads=2),
        attention=dataclasses.replace(cfg.attention, num_heads=2, head_dim=16),
        aggregation=dataclasses.replace(cfg.aggregation, planes=8))


def kitti_like_T() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    T[:3, 3] = [0.0, -0.08, -0.27]
    return T


def random_frame(rng: np.random.Generator, n: int = 3000, size=(375, 1242)):
    image = rng.integers(0, 255, (*size, 3), dtype=np.uint8)
    pts = np.stack([rng.uniform(3, 40, n), rng.uniform(-15, 15, n), rng.uniform(-1.7, 2, n),
                    rng.uniform(0, 1, n)], 1).astype(np.float32)
    K = np.array([[721.5, 0, 609.6], [0, 721.5, 172.9], [0, 0, 1]])
    return image, pts, K


#: The documented scales of ``CalibrationResult.confidence``
#: (``calibrator.convergence_confidence``): exp(−(‖ω‖/1° + ‖v‖/2.5 cm)) of the last update
#: ξ = [ω (rad), v (m)]. Written out here, not imported, so that the tests check the code against
#: the documentation.
CONFIDENCE_ROT_SCALE_RAD = np.pi / 180.0
CONFIDENCE_TRANS_SCALE_M = 0.025


def expected_convergence_confidence(xi: np.ndarray) -> float:
    """Return the documented convergence confidence of a last update ``xi`` = [ω (rad), v (m)]."""
    xi = np.asarray(xi, dtype=np.float64)
    return float(np.exp(-(np.linalg.norm(xi[:3]) / CONFIDENCE_ROT_SCALE_RAD
                          + np.linalg.norm(xi[3:]) / CONFIDENCE_TRANS_SCALE_M)))


@contextlib.contextmanager
def recorded_updates(model: ProjFusion):
    """Record ξ of each step with forward hooks on the network's heads.

    Yields a list that, on exit, holds ξ of each step (numpy (B, 6) float64) assembled from the
    heads' raw outputs — the network's own update, read without going through the calibrator.
    """
    outputs: dict[str, list[torch.Tensor]] = {b: [] for b in model.branches}
    handles = []
    for b in model.branches:
        head = getattr(model, f"{b}_head" if b else "head")
        handles.append(head.register_forward_hook(
            lambda module, args, out, b=b: outputs[b].append(out.detach().double().clone())))
    steps: list[np.ndarray] = []
    try:
        yield steps
    finally:
        for h in handles:
            h.remove()
        for parts in zip(*(outputs[b] for b in model.branches)):
            steps.append(torch.cat(parts, dim=-1).numpy())


def test_config_unknown_key_is_named(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("model:\n  point_encoder: {num_grops: 3}\n")
    with pytest.raises(ValueError, match=r"model\.point_encoder\.num_grops"):
        load_model_config(path)
    path.write_text("model:\n  nmae: x\n")
    with pytest.raises(ValueError, match=r"model\.nmae"):
        load_model_config(path)


def test_paper_config_parameter_counts_equal_the_reference():
    """Our paper network has exactly the reference's used parameters (TSV minus unused keys)."""
    shapes = {}
    for line in require_shared(TSV).read_text().splitlines():
        name, shape = line.split("\t")
        shapes[name] = int(np.prod(eval(shape))) if shape != "[]" else 1
    unused = ("cls_token", "cls_pos", "sos_pos", "norm.", "blocks.sos", "blocks.increase_dim",
              "generator_blocks")
    ref = 0
    for name, n in shapes.items():
        if name.endswith(("running_mean", "running_var", "num_batches_tracked")):
            continue
        if name.startswith("encoder.harmonic_embedding") or name.endswith("norm.beta"):
            continue  # constants / a zero buffer in the reference
        if name.startswith("encoder.fnet_3d.module.") and \
                name[len("encoder.fnet_3d.module."):].startswith(unused):
            continue
        ref += n
    beta = 2 * 410  # our query LayerNorm has a learnable bias where the reference keeps zeros
    model = ProjFusion(load_model_config("paper_kitti"))
    counts = model.parameter_counts()
    assert counts["total"] == ref + beta
    assert counts["image_encoder"] == 22_056_576
    # 7,984,820 trainable parameters in the reference (both encoders frozen): the refinement part.
    assert counts["refinement"] == 7_984_820 + beta


def test_shapes_small_and_single_branch():
    torch.manual_seed(0)  # random weights / inputs: the same on every run, in any order
    cfg = tiny_config()
    model = ProjFusion(cfg).eval()
    rng = np.random.default_rng(0)
    img = torch.from_numpy(rng.integers(0, 255, (2, 56, 112, 3), dtype=np.uint8))
    pts = torch.from_numpy((rng.normal(size=(2, 512, 3)) * 5 + [10, 0, 0]).astype(np.float32))
    K = torch.tensor([[60.0, 0, 56], [0, 60, 28], [0, 0, 1]]).expand(2, 3, 3)
    T = torch.from_numpy(kitti_like_T()).float().expand(2, 4, 4)
    with torch.inference_mode():
        cache = model.encode_uint8(img, pts)
        assert cache.image_tokens.shape == (2, 4 * 8, 48) and cache.grid_hw == (4, 8)
        assert cache.point_tokens.shape == (2, 16, 48) and cache.centers.shape == (2, 16, 3)
        assert model.step(cache, T, K).shape == (2, 6)
    single = ProjFusion(dataclasses.replace(
        cfg, attention=dataclasses.replace(cfg.attention, dual_branch=False)))
    names = {k.split(".")[0] for k in single.state_dict()}
    assert {"attention", "aggregation", "head"} <= names and "rot_attention" not in names
    with torch.inference_mode():
        assert single.eval().step(single.encode_uint8(img, pts), T, K).shape == (2, 6)


def test_encoders_run_once_for_three_steps_and_hypotheses():
    torch.manual_seed(0)  # random weights / inputs: the same on every run, in any order
    model = ProjFusion(tiny_config())
    calls = {"image": 0, "point": 0, "step": 0}
    model.image_encoder.register_forward_hook(
        lambda *a: calls.__setitem__("image", calls["image"] + 1))
    model.point_encoder.register_forward_hook(
        lambda *a: calls.__setitem__("point", calls["point"] + 1))
    model.rot_attention.register_forward_hook(
        lambda *a: calls.__setitem__("step", calls["step"] + 1))
    cal = Calibrator(model)
    image, pts, K = random_frame(np.random.default_rng(1))
    with recorded_updates(model) as updates:
        res = cal.calibrate(image, pts, K, kitti_like_T(), steps=3)
    assert calls == {"image": 1, "point": 1, "step": 3}
    assert len(res.per_step) == 3 and np.all(np.isfinite(res.T_cl))
    # The confidence is the documented exp(−(‖ω‖/1° + ‖v‖/2.5 cm)) of the network's LAST update,
    # read from the heads: that ξ is what took per_step[1] to per_step[2].
    assert len(updates) == 3
    xi_last = updates[-1][0]
    np.testing.assert_allclose(se3_exp(torch.from_numpy(xi_last)).numpy() @ res.per_step[1],
                               res.per_step[2], atol=1e-5)
    assert res.confidence > 0.0          # compared in log space below: must not underflow
    np.testing.assert_allclose(-np.log(res.confidence),
                               -np.log(expected_convergence_confidence(xi_last)), rtol=1e-5)
    # Eight hypotheses of one frame: still one encoder pass, one batched pass per step.
    T0 = kitti_like_T()
    hyps = np.stack([se3_exp(torch.tensor([0.01 * i, 0, 0, 0, 0.02 * i, 0],
                                          dtype=torch.float64)).numpy() @ T0
                     for i in range(8)])
    out = cal.calibrate_hypotheses(image, pts, K, hyps, steps=3)
    assert len(out) == 8 and calls == {"image": 2, "point": 2, "step": 6}
    # The first hypothesis equals a plain run from the same T_init (batched = unbatched).
    np.testing.assert_allclose(out[0].T_cl, res.T_cl, atol=2e-5)


def test_hypotheses_are_calibrated_as_single_starts():
    """Batched starts of one frame (``--draws``) each get the points a single calibration picks.

    Starts 10° / 0.5 m apart crop different points from the cloud (the frustum of each start):
    every batched result equals ``calibrate`` from that start alone, with the image encoded
    once. With ``shared_crop`` (the first start's points for all, the old behaviour) the other
    starts do not.
    """
    torch.manual_seed(0)  # random weights / inputs: the same on every run, in any order
    model = ProjFusion(tiny_config()).eval()
    calls = {"image": 0}
    model.image_encoder.register_forward_hook(
        lambda *a: calls.__setitem__("image", calls["image"] + 1))
    cal = Calibrator(model)
    image, pts, K = random_frame(np.random.default_rng(3), n=6000)
    T0 = kitti_like_T()
    moves = ([0, 0, 0, 0, 0, 0], [0.0, 0.17, 0, 0.5, 0, 0], [0.1, -0.1, 0.05, 0, 0.3, 0.3])
    starts = np.stack([se3_exp(torch.tensor(xi, dtype=torch.float64)).numpy() @ T0
                       for xi in moves])
    crops = [cal.prepare(image, pts, K, T)[1] for T in starts]
    assert not np.array_equal(crops[0], crops[1]) and not np.array_equal(crops[0], crops[2])
    batched = cal.calibrate_hypotheses(image, pts, K, starts, steps=2)
    assert calls["image"] == 1
    shared = cal.calibrate_hypotheses(image, pts, K, starts, steps=2, shared_crop=True)
    for j, T in enumerate(starts):
        alone = cal.calibrate(image, pts, K, T, steps=2)
        np.testing.assert_allclose(batched[j].T_cl, alone.T_cl, atol=2e-5, err_msg=f"start {j}")
        if j:
            assert np.abs(shared[j].T_cl - alone.T_cl).max() > 1e-4, j
    # a batch of two frames: each frame's starts against their own image
    image2, pts2, _ = random_frame(np.random.default_rng(4), n=6000)
    out = cal.calibrate_batch([(image, pts, K, starts[:2]), (image2, pts2, K, starts[1:])], 2)
    np.testing.assert_allclose(out[0][1].T_cl, batched[1].T_cl, atol=2e-5)
    np.testing.assert_allclose(out[1][1].T_cl, cal.calibrate(image2, pts2, K, starts[2], 2).T_cl,
                               atol=2e-5)


def test_T_init_enters_only_through_the_positional_embedding():
    """Changing T_init changes the step's inputs only in the harmonic embedding of the keys."""
    torch.manual_seed(0)  # random weights / inputs: the same on every run, in any order
    model = ProjFusion(tiny_config()).eval()
    rng = np.random.default_rng(2)
    img = torch.from_numpy(rng.integers(0, 255, (1, 56, 112, 3), dtype=np.uint8))
    pts = torch.from_numpy((rng.normal(size=(1, 512, 3)) * 3 + [12, 0, 0]).astype(np.float32))
    K = torch.tensor([[[60.0, 0, 56], [0, 60, 28], [0, 0, 1]]])
    T1 = torch.from_numpy(kitti_like_T()).float()[None]
    with torch.inference_mode():
        cache = model.encode_uint8(img, pts)
        xi1, inter1 = model.step(cache, T1, K, return_intermediates=True)
        T2 = T1.clone()
        T2[0, :3, 3] += torch.tensor([0.3, -0.2, 0.5])
        xi2, inter2 = model.step(cache, T2, K, return_intermediates=True)
        # Queries never depend on T; point tokens are the same; only the harmonic part differs.
        torch.testing.assert_close(inter1["queries"], inter2["queries"], rtol=0, atol=0)
        width = model.config.point_encoder.width
        torch.testing.assert_close(inter1["keys"][..., :width], inter2["keys"][..., :width],
                                   rtol=0, atol=0)
        assert not torch.equal(inter1["keys"][..., width:], inter2["keys"][..., width:])
        assert not torch.allclose(xi1, xi2)
        # The embedding is a function of the projected coordinates alone.
        torch.testing.assert_close(model.harmonic(inter2["proj"]["uv"]), inter2["harmonic_3d"])


def test_alignment_conventions():
    """Pixel-centre grid: a point projecting onto a patch centre lands on its token's coordinate."""
    align = CoordinateAlignment(patch_size=14, margin=2.0, point_scale=50.0)
    grid = (16, 32)
    K = torch.tensor([[[300.0, 0, 224], [0, 300, 112], [0, 0, 1]]])
    # A point at depth 10 m that projects to pixel (14·5 + 6.5, 14·3 + 6.5) = centre of token
    # (3, 5).
    u, v, z = 14 * 5 + 6.5, 14 * 3 + 6.5, 10.0
    p = torch.tensor([[[(u - 224) * z / 300, (v - 112) * z / 300, z]]]) / 50.0
    out = align.project(p, torch.eye(4)[None], K, grid, (224, 448))
    token = patch_grid_coordinates(grid)[3 * 32 + 5]
    torch.testing.assert_close(out["uv"][0, 0], token, atol=1e-5, rtol=0)
    # Behind the camera: not mirrored — a point behind-left stays on the left, clamped at −3.
    behind = torch.tensor([[[-1.0, 0.0, -5.0]]]) / 50.0
    out = align.project(behind, torch.eye(4)[None], K, grid, (224, 448))
    assert out["uv"][0, 0, 0] == -3.0 and not out["in_front"][0, 0]
    mirrored = CoordinateAlignment(14, 2.0, 50.0, mirror_behind_camera=True)
    assert mirrored.project(behind, torch.eye(4)[None], K, grid, (224, 448))["uv"][0, 0, 0] > 0
    # Harmonic embedding: ω0 = 1/(1 + r_p), raw coordinate appended, 2·(2·6+1) = 26 values.
    emb = HarmonicEmbedding(6, 1 / 3)
    x = torch.tensor([[0.5, -0.25]])
    e = emb(x)
    assert e.shape == (1, 26)
    f = torch.pi / 3 * 2.0 ** torch.arange(6)
    torch.testing.assert_close(e[0, :6], torch.sin(0.5 * f), atol=1e-6, rtol=0)
    torch.testing.assert_close(e[0, 18:24], torch.cos(-0.25 * f), atol=1e-5, rtol=0)
    torch.testing.assert_close(e[0, 24:], x[0])


def test_convergence_confidence_falls_as_the_last_update_grows():
    """The confidence follows exp(−(‖ω‖/1° + ‖v‖/2.5 cm)) of the last update.

    With one step, ξ is linear in the heads' last (bias-free) layers: scaling them scales ω or v
    exactly, and the confidence must follow exp(−(‖ω‖/1° + ‖v‖/2.5 cm)) — 1 for a zero update,
    strictly lower for larger ones, each term with its own documented scale.
    """
    torch.manual_seed(0)
    model = ProjFusion(tiny_config())
    cal = Calibrator(model)                      # fp32: runs ``model`` itself, not a copy
    original = {b: getattr(model, f"{b}_head").out.weight.detach().clone() for b in ("rot", "tsl")}
    image, pts, K = random_frame(np.random.default_rng(7))
    T = kitti_like_T()

    def run(rot_gain: float, tsl_gain: float) -> tuple[float, np.ndarray]:
        with torch.no_grad():
            model.rot_head.out.weight.copy_(original["rot"] * rot_gain)
            model.tsl_head.out.weight.copy_(original["tsl"] * tsl_gain)
        with recorded_updates(model) as updates:
            res = cal.calibrate(image, pts, K, T, steps=1)
        return res.confidence, updates[-1][0]

    c1, xi1 = run(1.0, 1.0)
    rot = np.linalg.norm(xi1[:3]) / CONFIDENCE_ROT_SCALE_RAD
    trans = np.linalg.norm(xi1[3:]) / CONFIDENCE_TRANS_SCALE_M
    assert rot > 0.1 and trans > 0.1 and c1 > 1e-6      # a real, non-saturated update
    assert run(0.0, 0.0)[0] == 1.0                      # no update: fully converged
    c_rot2, xi_rot2 = run(2.0, 1.0)
    c_tsl2, xi_tsl2 = run(1.0, 2.0)
    np.testing.assert_allclose(xi_rot2, xi1 * [2, 2, 2, 1, 1, 1], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(xi_tsl2, xi1 * [1, 1, 1, 2, 2, 2], rtol=1e-6, atol=1e-9)
    assert 1.0 > c1 > c_rot2 and c1 > c_tsl2
    # doubling ω adds ‖ω‖/1° to −log(confidence), doubling v adds ‖v‖/2.5 cm
    np.testing.assert_allclose(-np.log(c1), rot + trans, rtol=1e-5)
    np.testing.assert_allclose(np.log(c1) - np.log(c_rot2), rot, rtol=1e-4)
    np.testing.assert_allclose(np.log(c1) - np.log(c_tsl2), trans, rtol=1e-4)


# Largest error of a reduced-precision 1-step result, as a fraction of the fp32 update's size
# (max |T_fp32 − T_init|, ~0.01–0.04 for these random networks). Measured on an AVX2 CPU without
# AMX (bf16 emulated), over 20 random initialisations: bf16 ≤ 2e-4, bf16-all ≤ 0.13 (0.010 for
# the seed used here). A path that returns T_init unchanged has error 1.0 of the update.
@pytest.mark.parametrize("precision,max_fraction", [("bf16", 0.01), ("bf16-all", 0.25)])
def test_reduced_precision_close_to_fp32(precision: str, max_fraction: float):
    """A reduced-precision step gives the fp32 update up to a small fraction of that update."""
    torch.manual_seed(0)
    model = ProjFusion(tiny_config())
    image, pts, K = random_frame(np.random.default_rng(3))
    T = kitti_like_T()
    a = Calibrator(model, precision="fp32").calibrate(image, pts, K, T, steps=1)
    b = Calibrator(model, precision=precision).calibrate(image, pts, K, T, steps=1)
    update = np.abs(a.T_cl - T).max()
    assert update > 5e-3                     # the fp32 step really moves T (not a no-op model)
    assert np.all(np.isfinite(b.T_cl))
    error = np.abs(a.T_cl - b.T_cl).max()
    assert 0.0 < error < max_fraction * update, (error, update)   # > 0: it did run reduced


def test_bf16_reduces_only_the_image_encoder():
    torch.manual_seed(0)  # random weights / inputs: the same on every run, in any order
    model = ProjFusion(tiny_config())
    image, pts, K = random_frame(np.random.default_rng(4))
    fp32, bf16 = Calibrator(model, precision="fp32"), Calibrator(model, precision="bf16")
    assert bf16.model.image_encoder.blocks[0].attn.qkv.weight.dtype == torch.bfloat16
    assert all(p.dtype == torch.float32 for n, p in bf16.model.named_parameters()
               if not n.startswith("image_encoder."))
    assert model.image_encoder.blocks[0].attn.qkv.weight.dtype == torch.float32  # not modified
    img, xyz, _ = fp32.prepare(image, pts, K, kitti_like_T())
    a, b = fp32.encode([img], [xyz]), bf16.encode([img], [xyz])
    assert torch.equal(a.point_tokens, b.point_tokens)        # the point encoder ran in fp32
    assert not torch.equal(a.image_tokens, b.image_tokens)    # the image encoder did not
    torch.testing.assert_close(b.image_tokens.float(), a.image_tokens, atol=0.1, rtol=0.05)
    with pytest.raises(ValueError, match="part must be one of"):
        bf16.precision_context("heads")
    # the steps run outside autocast: spy on the autocast state inside the step
    seen = []
    real_step = bf16.model.step
    bf16.model.step = (lambda *a, **k: seen.append(torch.is_autocast_enabled("cpu"))
                       or real_step(*a, **k))
    bf16.calibrate(image, pts, K, kitti_like_T(), steps=2)
    assert seen == [False, False]
    assert isinstance(bf16.precision_context("point_encoder"), contextlib.nullcontext)
    assert isinstance(bf16.precision_context("image_encoder"), torch.autocast)


def test_precision_names_agree_with_the_node_parameters():
    from ros2_projfusion.params import PRECISION_CHOICES
    from projfusion_core.calibrator import PRECISIONS
    assert set(PRECISION_CHOICES) == set(PRECISIONS) | {"auto"}


def test_missing_default_model_message(monkeypatch, tmp_path):
    import projfusion_core.calibrator as calibrator
    monkeypatch.setattr(calibrator, "DEFAULT_MODEL", tmp_path / "none.pt")
    with pytest.raises(FileNotFoundError, match="no default model is installed"):
        Calibrator.from_checkpoint(None)


def test_bad_inputs_are_named():
    torch.manual_seed(0)  # random weights / inputs: the same on every run, in any order
    cal = Calibrator(ProjFusion(tiny_config()))
    image, pts, K = random_frame(np.random.default_rng(4))
    with pytest.raises(ValueError, match="K must be"):
        cal.calibrate(image, pts, np.zeros((3, 3)), kitti_like_T())
    with pytest.raises(ValueError, match="image_rgb"):
        cal.calibrate(image[..., 0], pts, K, kitti_like_T())
    with pytest.raises(ValueError, match="at least"):
        cal.calibrate(image, pts[:5], K, kitti_like_T())
    # Fewer points than the model's count still works (some repeat).
    assert np.all(np.isfinite(cal.calibrate(image, pts[:300], K, kitti_like_T(), steps=1).T_cl))


def test_paper_config_on_a_real_kitti_frame():
    torch.manual_seed(0)  # random weights / inputs: the same on every run, in any order
    from projfusion_core.data.kitti import KittiObject
    frame = KittiObject(require_shared("data/real/kitti_object"))[0]
    cal = Calibrator(ProjFusion(load_model_config("paper_kitti")))
    res = cal.calibrate(frame.image, frame.points, frame.K, frame.T_gt, steps=3)
    assert len(res.per_step) == 3 and np.all(np.isfinite(res.T_cl))
    assert set(res.timings) >= {"encoders_ms", "steps_ms", "total_ms"}


def test_the_package_offers_the_calibrator_api():
    from pathlib import Path
    import subprocess
    import sys

    import projfusion_core
    from projfusion_core import CalibrationResult as Result, Calibrator as Cal
    from projfusion_core.calibrator import CalibrationResult, Calibrator

    assert Cal is Calibrator and Result is CalibrationResult
    with pytest.raises(AttributeError, match="no attribute 'Calibratr'"):
        projfusion_core.Calibratr
    # importing the package alone does not load torch (the ROS shell's pure modules use it)
    code = "import sys, projfusion_core; assert 'torch' not in sys.modules"
    repo = Path(__file__).resolve().parents[1]
    assert subprocess.run([sys.executable, "-c", code], cwd=repo).returncode == 0
