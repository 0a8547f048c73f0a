"""Training: the targets, and smoke tests of the loss, checkpoints, resume and DDP.

The targets take the start to the ground truth (exp(ξ*)·T_init = T_gt); smoke tests: the loss
falls on a fixed batch; a run checkpoints, resumes, and runs as two DDP processes (gloo) through
torchrun.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys

from conftest import REPO_ROOT
import numpy as np
import pytest
import torch
import yaml

from projfusion_core.config import load_model_config
from projfusion_core.data.dataset import PerturbedSamples, prepare_frame, sample_seed
from projfusion_core.data.synthetic import generate_frame, SyntheticConfig
from projfusion_core.models.projfusion import ProjFusion
from projfusion_core.train import load_train_config, lr_factor, train, train_step, TrainConfig

TINY_MODEL = {
    "name": "tiny_test", "image_size": [56, 112],
    "image_encoder": {"embed_dim": 48, "depth": 1, "num_heads": 2},
    "point_encoder": {"num_points": 1024, "num_groups": 16, "group_size": 16, "width": 48,
                      "depth": 1, "num_heads": 2},
    "attention": {"num_heads": 2, "head_dim": 16}, "aggregation": {"planes": 8},
    "head": {"hidden": [32, 32]},
}
SMALL_WORLD = {"lidar_azimuth_step_deg": 0.6}


@pytest.fixture(autouse=True)
def _restore_torch_threads():
    """Put the torch thread count back after each test.

    The tests below train with one torch thread (a tiny model: on a 2-core machine shared with
    other jobs, two threads ran it ~6× slower, in CPU time too); train() sets the count
    process-wide, so it is put back after each test.
    """
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def tiny_model_yaml(tmp_path_factory):
    path = tmp_path_factory.mktemp("cfg") / "tiny.yaml"
    path.write_text(yaml.safe_dump({"model": TINY_MODEL}))
    return path


BATCH = 8


@pytest.fixture(scope="module")
def fixed_batch(tiny_model_yaml):
    """One training batch of PerturbedSamples (what ``train`` feeds ``train_step``).

    8 items cycling over 2 synthetic frames, perturbed up to 10° / 0.5 m.
    """
    cfg = load_model_config(tiny_model_yaml)
    world = SyntheticConfig.kitti(**SMALL_WORLD).with_image_size(448, 135)
    frames = [prepare_frame(generate_frame(s, world), cfg) for s in range(2)]
    samples = PerturbedSamples(frames, cfg, 10.0, 0.5, length=BATCH, seed=1)
    batch = torch.utils.data.default_collate([samples[i] for i in range(BATCH)])
    return cfg, frames, batch


def test_loss_falls_on_a_fixed_batch(fixed_batch):
    """The training smoke test: on one fixed batch, a few steps drive the loss down.

    (That the targets are the right ones is
    test_training_targets_take_the_start_to_the_ground_truth.)
    """
    cfg, _, batch = fixed_batch
    batch = {k: v[:4] for k, v in batch.items()}  # 4 items learn as surely as 8, in half the time
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = ProjFusion(cfg).train()
    params = list(model.parameters())
    opt = torch.optim.AdamW(params, lr=2e-3)
    weights = torch.ones(6)
    losses = [train_step(model, batch, opt, None, params, weights)[0] for _ in range(15)]
    assert np.all(np.isfinite(losses)), losses
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5]), losses


def _hat(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _se3_exp(xi):
    """SE(3) exponential of ξ = [ω, v], written here.

    R = I + (sin θ/θ)·W + ((1 − cos θ)/θ²)·W² (Rodrigues), t = V·v with
    V = I + ((1 − cos θ)/θ²)·W + ((θ − sin θ)/θ³)·W².
    """
    w, v = np.asarray(xi[:3], np.float64), np.asarray(xi[3:], np.float64)
    th = float(np.linalg.norm(w))
    W = _hat(w)
    if th < 1e-8:
        R, V = np.eye(3) + W, np.eye(3) + W / 2
    else:
        A, B, C = np.sin(th) / th, (1 - np.cos(th)) / th**2, (th - np.sin(th)) / th**3
        R = np.eye(3) + A * W + B * W @ W
        V = np.eye(3) + B * W + C * W @ W
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, V @ v
    return T


def test_training_targets_take_the_start_to_the_ground_truth(fixed_batch):
    """The batch's actual targets ξ* satisfy exp(ξ*)·T_init = T_gt.

    The update is applied on the left, as ``validate`` and the calibrator apply the network's ξ;
    checked with an exp map written here; T_init is the frame's ground truth perturbed on the left
    within the sampled range.
    """
    _, frames, batch = fixed_batch
    T_init = batch["T_init"].double().numpy()
    T_gt = batch["T_gt"].double().numpy()
    target = batch["target"].double().numpy()
    assert T_init.shape == (BATCH, 4, 4) and target.shape == (BATCH, 6)
    for i in range(BATCH):
        # the item's ground truth is its frame's (items cycle over the frames)
        np.testing.assert_allclose(T_gt[i], frames[i % len(frames)].T_gt, atol=1e-6)
        E = _se3_exp(target[i])
        R = E[:3, :3]  # a rotation about the target's ω (sanity of the exp map above)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(R @ target[i, :3], target[i, :3], atol=1e-12)
        np.testing.assert_allclose(E @ T_init[i], T_gt[i], atol=2e-5, err_msg=f"item {i}")
        # not a degenerate batch: the update on the other side misses the ground truth
        assert np.abs(T_init[i] @ E - T_gt[i]).max() > 1e-2, i
        # T_init = G·T_gt with G redrawn here by the documented protocol (item i of epoch 0 of
        # seed 1; draws a, b, ω, t): a ~ U[0, 10°], b ~ U[0, 0.5 m], ω_k ~ U[−a, a],
        # t_k ~ U[−b, b], G = [exp(ω^) | t]
        rng = np.random.default_rng(sample_seed(1, 0, i))
        a = rng.uniform(0.0, np.radians(10.0), 1)
        b = rng.uniform(0.0, 0.5, 1)
        w, t = rng.uniform(-a, a, 3), rng.uniform(-b, b, 3)
        G = _se3_exp(np.concatenate([w, np.zeros(3)]))  # [exp(ω^) | 0]
        G[:3, 3] = t
        np.testing.assert_allclose(T_init[i], G @ frames[i % len(frames)].T_gt, atol=1e-6,
                                   err_msg=f"item {i}")
    # the items differ: 8 perturbations, not one repeated
    assert len({tuple(np.round(t, 5)) for t in target}) == BATCH


def test_lidar_motion_moves_the_ground_truth_not_the_camera_view(fixed_batch):
    """``lidar_motion``: each item's cloud and extrinsics are in a randomly moved LiDAR frame.

    Same seed with and without the motion: the points seen from the camera through ``T_init``
    and ``T_gt`` are the same (to float32 rounding), the target is the same, exp(ξ*)·T_init = T_gt
    still holds (own exp map), and ``T_gt`` differs from the frame's — by a rigid motion within
    the bounds (15°, 0.5 m) — and from item to item.
    """
    cfg, frames, _ = fixed_batch
    plain = PerturbedSamples(frames, cfg, 10.0, 0.5, length=BATCH, seed=1)
    moved = PerturbedSamples(frames, cfg, 10.0, 0.5, length=BATCH, seed=1,
                             lidar_motion=(15.0, 0.5))
    gts = []
    for i in range(BATCH):
        a, b = plain[i], moved[i]
        np.testing.assert_array_equal(a["target"].numpy(), b["target"].numpy())
        T_a, T_b = a["T_init"].double().numpy(), b["T_init"].double().numpy()
        G_a, G_b = a["T_gt"].double().numpy(), b["T_gt"].double().numpy()
        p_a = np.c_[a["points"].double().numpy(), np.ones(len(a["points"]))]
        p_b = np.c_[b["points"].double().numpy(), np.ones(len(b["points"]))]
        np.testing.assert_allclose(p_b @ T_b.T, p_a @ T_a.T, atol=2e-4)
        np.testing.assert_allclose(p_b @ G_b.T, p_a @ G_a.T, atol=2e-4)
        np.testing.assert_allclose(_se3_exp(b["target"].double().numpy()) @ T_b, G_b, atol=2e-5)
        # T_gt' = T_gt·M⁻¹: M = T_gt'⁻¹·T_gt is a rigid motion within the bounds, not identity
        M = np.linalg.inv(G_b) @ G_a
        angle = np.degrees(np.arccos(np.clip((np.trace(M[:3, :3]) - 1) / 2, -1, 1)))
        assert 0 < angle <= 15.0 + 1e-3 and 0 < np.linalg.norm(M[:3, 3]) <= 0.5 + 1e-4, i
        assert np.abs(a["points"].numpy() - b["points"].numpy()).max() > 1e-3
        gts.append(G_b)
    assert min(np.abs(gts[i] - gts[j]).max() for i in range(BATCH) for j in range(i)) > 1e-3
    with pytest.raises(ValueError, match="lidar_motion"):
        PerturbedSamples(frames, cfg, 10.0, 0.5, lidar_motion=(-1.0, 0.5))


def test_rig_agnostic_synthetic_frames(tiny_model_yaml):
    """``data.synthetic_rig_range`` and the intrinsics ranges: each training scene its own rig.

    Mounts away from nominal by at most the range (plus the preset's jitter), cameras within the
    ranges and consistent with the rendered image (K's principal point inside it); validation
    scenes are at exactly ``val_rig_offset`` (no camera change), training and validation frames
    reproducible from the seed.
    """
    from projfusion_core.data.synthetic import nominal_extrinsic
    from projfusion_core.fusion import transform_distance
    from projfusion_core.train import DataConfig, frame_maker
    data = DataConfig(source="synthetic", synthetic_image_size=(200, 60), train_seeds=(0, 6),
                      val_seeds=(100, 102), synthetic_rig_range=(0.6, 10.0),
                      synthetic_focal_scale=(0.8, 1.25), synthetic_width_scale=(0.9, 1.1),
                      synthetic_height_scale=(0.9, 1.5), synthetic_principal_jitter=0.03,
                      val_rig_offset=(0.3, 5.0), synthetic_azimuth_step_deg=2.0)
    train_keys, val_keys, make = frame_maker(data, load_model_config(tiny_model_yaml))
    nominal = nominal_extrinsic()
    jitter_m, jitter_deg = 0.1 * np.sqrt(3), 3.0 * np.sqrt(3)   # the kitti preset's, at most
    sizes, moves = set(), []
    for s in train_keys:
        f = make(s)
        fx_ratio = f.K[0, 0] / (721.5377 * 200 / 1242)
        assert 0.8 - 1e-9 <= fx_ratio <= 1.25 + 1e-9 and np.isclose(f.K[0, 0], f.K[1, 1], rtol=0.02)
        assert 180 <= f.width <= 220 and 54 <= f.height <= 90, (f.width, f.height)
        assert abs(f.K[0, 2] - (f.width - 1) / 2) <= 0.03 * f.width + 1e-9
        assert abs(f.K[1, 2] - (f.height - 1) / 2) <= 0.03 * f.height + 1e-9
        assert f.image.shape == (f.height, f.width, 3)
        rot, trans = transform_distance(f.T_gt, nominal)
        assert trans <= 0.6 + jitter_m and np.degrees(rot) <= 10.0 + jitter_deg
        sizes.add((f.width, f.height))
        moves.append(trans)
    assert len(sizes) == 6 and max(moves) > 0.25       # not one camera, not the nominal rig
    np.testing.assert_array_equal(make(3).T_gt, make(3).T_gt)
    for s in val_keys:
        f = make(s)
        assert (f.width, f.height) == (200, 60)
        rot, trans = transform_distance(f.T_gt, nominal)
        assert 0.3 - jitter_m <= trans <= 0.3 + jitter_m
        assert 5.0 - jitter_deg <= np.degrees(rot) <= 5.0 + jitter_deg


def test_schedule_warmup_cosine_floor():
    cfg = TrainConfig(epochs=10, steps_per_epoch=100, warmup_epochs=2, warmup_start=0.1,
                      lr_floor=0.05)
    assert lr_factor(0, cfg) == pytest.approx(0.1)
    assert lr_factor(200, cfg) == pytest.approx(1.0)
    assert lr_factor(600, cfg) == pytest.approx(0.05 + 0.95 * 0.5)
    assert lr_factor(1000, cfg) == pytest.approx(0.05)


def _train_yaml(tmp_path, tiny_model_yaml, **extra) -> str:
    data = {"train": {
        "model": str(tiny_model_yaml),
        "data": {"source": "synthetic", "train_seeds": [0, 3], "val_seeds": [1000000, 1000002],
                 "synthetic_image_size": [448, 135], "synthetic_azimuth_step_deg": 0.6,
                 "cache_dir": str(tmp_path / "scenes")},
        "batch_size": 2, "epochs": 1, "steps_per_epoch": 4, "val_every": 2, "val_frames": 2,
        "checkpoint_every": 2, "warmup_epochs": 0.5, "freeze_image_encoder": False,
        "freeze_point_encoder": False, "out_dir": str(tmp_path / "run"), "seed": 3,
        "threads": 1, **extra}}
    path = tmp_path / "train.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def test_train_checkpoints_and_resumes(tmp_path, tiny_model_yaml):
    cfg = load_train_config(_train_yaml(tmp_path, tiny_model_yaml))
    best = train(cfg, log=lambda *_: None)
    run = tmp_path / "run"
    assert (run / "best.pt").is_file() and (run / "final.pt").is_file()
    assert best["step"] in (2, 4) and 0.0 <= best["summary"][-1]["L2"] <= 1.0
    state = torch.load(run / "last.pt", weights_only=False)
    assert state["step"] == 4
    # Resume with more epochs continues from step 4, not from 0.
    cfg2 = load_train_config(_train_yaml(tmp_path, tiny_model_yaml), ["epochs=2"])
    logs: list[str] = []
    train(cfg2, log=logs.append)
    assert any("resumed" in line and "step 4" in line for line in logs)
    assert torch.load(run / "last.pt", weights_only=False)["step"] == 8
    from projfusion_core.calibrator import Calibrator
    meta = Calibrator.from_checkpoint(run / "final.pt").metadata
    assert meta["training"]["seed"] == 3 and meta["perturbation"]["max_trans_m"] == 0.5


def test_init_checkpoint_starts_from_its_weights(tmp_path, tiny_model_yaml):
    first = tmp_path / "first"
    first.mkdir()
    cfg = load_train_config(_train_yaml(first, tiny_model_yaml))
    train(cfg, log=lambda *_: None)
    from projfusion_core.checkpoint import load_checkpoint
    start, _ = load_checkpoint(first / "run" / "final.pt")
    # lr 0: the second run's weights must equal the initial checkpoint's exactly.
    second = tmp_path / "second"
    second.mkdir()
    cfg2 = load_train_config(_train_yaml(second, tiny_model_yaml, lr=0.0, weight_decay=0.0,
                                         init_checkpoint=str(first / "run" / "final.pt")))
    logs: list[str] = []
    train(cfg2, log=logs.append)
    assert any("initialised from" in line for line in logs)
    after, _ = load_checkpoint(second / "run" / "final.pt")
    ref, new = start.state_dict(), after.state_dict()
    trained = [k for k in ref if ref[k].dtype.is_floating_point and "running" not in k]
    assert trained and all(torch.equal(ref[k], new[k]) for k in trained)
    # A checkpoint of another model config is refused by name.
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump({"model": {**TINY_MODEL, "name": "tiny_other",
                                               "head": {"hidden": [16, 16]}}}))
    cfg3 = load_train_config(_train_yaml(tmp_path, other,
                                         init_checkpoint=str(first / "run" / "final.pt")))
    with pytest.raises(ValueError, match="init_checkpoint .*differs"):
        train(cfg3, resume=False, log=lambda *_: None)


def test_small_range_hypotheses_stay_in_their_range(tiny_model_yaml):
    from projfusion_core.geometry import se3_log_np
    cfg = load_model_config(tiny_model_yaml)
    world = SyntheticConfig.kitti(**SMALL_WORLD).with_image_size(448, 135)
    frames = [prepare_frame(generate_frame(0, world), cfg)]
    samples = PerturbedSamples(frames, cfg, 10.0, 0.5, length=40, seed=2, perturbations=4,
                               small_range=(1.0, 0.02), small_count=2)
    big_t, small_rot, small_t = [], [], []
    for i in range(40):
        item = samples[i]
        G = item["T_init"].double().numpy() @ np.linalg.inv(frames[0].T_gt)   # T_init = G·T_gt
        t = np.abs(G[:, :3, 3])
        rot = np.abs(se3_log_np(G)[:, :3])
        big_t.append(t[:2].max())
        small_t.append(t[2:].max())
        small_rot.append(rot[2:].max())
    assert max(small_t) <= 0.02 + 1e-5 and np.degrees(max(small_rot)) <= 1.0 + 1e-3
    assert max(big_t) > 0.2          # the first two come from the full 50 cm range
    with pytest.raises(ValueError, match="small_count"):
        PerturbedSamples(frames, cfg, 10.0, 0.5, perturbations=2, small_range=(1.0, 0.02),
                         small_count=2)


def test_unknown_training_key_is_named(tmp_path, tiny_model_yaml):
    path = _train_yaml(tmp_path, tiny_model_yaml, learning_rat=1.0)
    with pytest.raises(ValueError, match="train.learning_rat"):
        load_train_config(path)


def test_ddp_two_processes_gloo(tmp_path, tiny_model_yaml):
    path = _train_yaml(tmp_path, tiny_model_yaml)
    env = dict(os.environ, OMP_NUM_THREADS="1", MASTER_ADDR="127.0.0.1")
    with socket.socket() as sock:  # a free loopback port, not a guessed one
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_addr", "127.0.0.1", "--master_port", str(port),
           "-m", "projfusion_core.train", "--config", path, "--set", "threads=1"]
    run = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=400)
    assert run.returncode == 0, run.stderr[-3000:]
    assert (tmp_path / "run" / "final.pt").is_file()
    assert torch.load(tmp_path / "run" / "last.pt", weights_only=False)["step"] == 4


def test_recalibrate_batchnorm_gives_population_statistics():
    from projfusion_core.train import recalibrate_batchnorm

    class PointMeanBN(torch.nn.Module):
        """BatchNorm over the per-sample mean point: its population statistics are known."""

        def __init__(self):
            super().__init__()
            self.bn = torch.nn.BatchNorm1d(3)

        def forward(self, image, points, K, T_init):
            return self.bn(points.mean(1))

    gen = torch.Generator().manual_seed(0)
    batches = [{"image": torch.zeros(4, 8, 8, 3, dtype=torch.uint8),
                "points": torch.randn(4, 5, 3, generator=gen) * (i + 1) + i,
                "K": torch.eye(3).expand(4, 3, 3), "T_init": torch.eye(4).expand(4, 4, 4)}
               for i in range(6)]
    model = PointMeanBN().eval()
    model.bn.running_mean.fill_(100.0)          # stale statistics
    # no batches (bn_recalibration_batches: 0): the statistics stay, they are not reset
    assert recalibrate_batchnorm(model, []) == 0
    assert torch.all(model.bn.running_mean == 100.0) and torch.all(model.bn.running_var == 1.0)
    assert recalibrate_batchnorm(model, batches) == 1
    x = [b["points"].mean(1) for b in batches]
    assert torch.allclose(model.bn.running_mean, torch.cat(x).mean(0), atol=1e-5)
    assert torch.allclose(model.bn.running_var, torch.stack([v.var(0) for v in x]).mean(0),
                          atol=1e-4)
    assert model.bn.momentum == 0.1 and not model.training


def test_stop_at_step_keeps_the_schedule_and_validates_the_final_weights(tmp_path, tiny_model_yaml):
    cfg = load_train_config(_train_yaml(tmp_path, tiny_model_yaml, stop_at_step=3, val_every=100))
    train(cfg, log=lambda *_: None)
    state = torch.load(tmp_path / "run" / "last.pt", weights_only=False)
    assert state["step"] == 3
    # the schedule still spans 4 steps: lr after 3 steps is the cosine value, not the floor
    assert state["scheduler"]["_last_lr"][0] == pytest.approx(cfg.lr * lr_factor(3, cfg))
    assert lr_factor(3, cfg) > cfg.lr_floor + 1e-6
    from projfusion_core.calibrator import Calibrator
    meta = Calibrator.from_checkpoint(tmp_path / "run" / "final.pt").metadata
    assert meta["training"]["step"] == 3 and len(meta["validation"]) == cfg.val_steps


def test_selection_score_rules():
    from projfusion_core.train import selection_score

    def summary(l2, l1, rot, trans):
        return {"L2": l2, "L1": l1, "rot_rmse_deg": {"mean": rot}, "trans_rmse_cm": {"mean": trans}}

    noisy_rate, lower_error = summary(0.20, 0.0, 1.6, 10.0), summary(0.15, 0.0, 1.0, 7.5)
    # "L2" ranks by success rate first; "error" by 1.6/2 + 10/5 = 2.8 vs 1.0/2 + 7.5/5 = 2.0
    assert selection_score(noisy_rate, "L2") > selection_score(lower_error, "L2")
    assert selection_score(lower_error, "error") > selection_score(noisy_rate, "error")
    assert selection_score(lower_error, "error") == pytest.approx((-2.0,))
    with pytest.raises(ValueError, match="select_by"):
        selection_score(lower_error, "loss")


def test_resumed_best_is_rescored_under_the_new_rule():
    from projfusion_core.train import rescore_best, selection_score
    final = {"L2": 0.2, "L1": 0.0, "rot_rmse_deg": {"mean": 1.0}, "trans_rmse_cm": {"mean": 5.0}}
    old = {"score": [0.2, 0.0, -1.5], "step": 500, "summary": [final]}  # saved without select_by
    assert rescore_best(old, "L2") is old
    new = rescore_best(old, "error")
    assert new["score"] == [-1.5] and new["select_by"] == "error" and new["step"] == 500
    assert tuple(new["score"]) == selection_score(final, "error")
    assert rescore_best(None, "error") is None


def test_change_model_config_script_moves_weights_to_a_larger_image(tmp_path):
    # scripts/change_model_config.py: the experiment config (a 224×448 small_cpu) takes the
    # shipped weights unchanged, and its encoder runs at the new grid; a config whose shapes
    # differ is refused with the file names in the message.
    sys.path.insert(0, str(REPO_ROOT / "scripts"))
    import change_model_config
    from projfusion_core.checkpoint import load_checkpoint
    out = tmp_path / "448.pt"
    shipped = REPO_ROOT / "projfusion_core" / "weights" / "small_cpu_synthetic.pt"
    exp = REPO_ROOT / "config" / "experiments" / "small_cpu_448.yaml"
    assert change_model_config.main([str(shipped), str(exp), str(out)]) == 0
    big, meta = load_checkpoint(out)
    small, _ = load_checkpoint(shipped)
    assert big.config.image_size == (224, 448) and "confidence_mapping" not in meta
    for (k, a), (_, b) in zip(small.state_dict().items(), big.state_dict().items()):
        assert torch.equal(a, b), k
    with torch.no_grad():
        tokens = big.image_encoder(torch.zeros(1, 3, 224, 448))
    assert tokens.shape[1] == 16 * 32
    assert change_model_config.main([str(shipped), "paper_kitti", str(tmp_path / "x.pt")]) == 2
