"""``projfusion-train --config FILE``: single-step training of ProjFusion on perturbed frames.

The default recipe is the reference's (DESIGN.md): L1 loss on ξ = [ω, v] with equal weights,
AdamW (lr 5e-4, betas 0.9/0.999, wd 1e-2), grad-norm clip 1.0, cosine schedule with 2 warm-up
epochs from 0.1×lr, 30 epochs of 1,024 batches of 16, floor 0.05×lr, fp32, frozen encoders.
Runs resume from ``OUT/last.pt``; validation every N steps runs the 3-step refinement and keeps
``OUT/best.pt`` (``select_by: L2``: highest L2, then L1, then lowest error relative to the L2
bounds; ``select_by: error``: lowest error relative to the L2 bounds, which is less noisy while
success rates are low). Multi-GPU / multi-process through
``torchrun`` (DDP; gloo on CPU).
"""
from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, field
import math
import os
from pathlib import Path
import random
import sys
import time

import numpy as np
import torch
import torch.distributed as dist
import yaml

from .checkpoint import load_checkpoint, load_state_dict_strict, save_checkpoint
from .config import from_dict, load_model_config, ModelConfig
from .data.dataset import load_or_make_frames, PerturbedSamples
from .geometry import calibration_errors, summarize_errors
from .models.image_encoder import normalize_image
from .models.projfusion import ProjFusion


@dataclass
class DataConfig:
    """Where frames come from.

    ``source``: synthetic | kitti_odometry | kitti_object | nuscenes | opencalib.
    """

    source: str = "synthetic"
    root: str = ""
    train_seeds: tuple[int, int] = (0, 1000)     # synthetic: seeds [a, b)
    val_seeds: tuple[int, int] = (1_000_000, 1_000_064)
    sequences: tuple[str, ...] = ()              # kitti_odometry training sequences
    val_sequences: tuple[str, ...] = ()
    synthetic_preset: str = "kitti"
    synthetic_image_size: tuple[int, ...] = ()   # (width, height) to render smaller frames
    synthetic_azimuth_step_deg: float = 0.0      # > 0: a coarser LiDAR azimuth step
    # Training scenes only (rig-agnostic training, ``data/rigs.py``), each drawn per scene seed:
    # the mount moved up to (metres, degrees) from nominal, uniformly, in random directions;
    synthetic_rig_range: tuple[float, float] = (0.0, 0.0)
    # fx = fy, image width and height scaled by factors uniform in these ranges ((): keep);
    synthetic_focal_scale: tuple[float, ...] = ()
    synthetic_width_scale: tuple[float, ...] = ()
    synthetic_height_scale: tuple[float, ...] = ()
    # and the principal point moved by up to this fraction of the image size.
    synthetic_principal_jitter: float = 0.0
    # Validation scenes: the mount moved by exactly (metres, degrees), as ``projfusion-eval
    # --rig-offset`` draws it (same seeded rule), with the preset's intrinsics.
    val_rig_offset: tuple[float, float] = (0.0, 0.0)
    # A cache holds one data configuration: give each its own directory.
    cache_dir: str = ""


@dataclass
class TrainConfig:
    model: str = "paper_kitti"                   # model config name or YAML path
    data: DataConfig = field(default_factory=DataConfig)
    max_rot_deg: float = 10.0
    max_trans_m: float = 0.5
    batch_size: int = 16                         # samples (frames × perturbations_per_frame)
    perturbations_per_frame: int = 1             # >1: frames share one encoder pass
    small_perturbations: int = 0                 # of those, how many come from the small range
    small_max_rot_deg: float = 2.0               # (training the regime of refinement steps 2-3)
    small_max_trans_m: float = 0.1
    epochs: int = 30
    steps_per_epoch: int = 1024
    lr: float = 5e-4
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 1e-2
    grad_clip: float = 1.0
    warmup_epochs: float = 2.0
    warmup_start: float = 0.1
    lr_floor: float = 0.05
    rot_weight: float = 1.0
    trans_weight: float = 1.0
    # (max degrees, max metres): every training sample's LiDAR frame moved by a random rigid
    # motion, the ground truth with it (``PerturbedSamples.lidar_motion``); (0, 0): off
    lidar_motion: tuple[float, float] = (0.0, 0.0)
    # fp32 | bf16 (autocast on every part, as inference's "bf16-all")
    precision: str = "fp32"
    freeze_image_encoder: bool = True
    freeze_point_encoder: bool = True
    pretrained_image_encoder: str = ""           # official dinov2 weights (strict load)
    # start from these weights (a projfusion checkpoint of the same model config); not a resume
    init_checkpoint: str = ""
    val_every: int = 1024
    val_frames: int = 64
    val_steps: int = 3
    select_by: str = "L2"                        # best.pt rule: L2 (then L1, then error) | error
    # > 0: stop there (the schedule still spans all epochs)
    stop_at_step: int = 0
    # precise-BN batches before each validation (0: off)
    bn_recalibration_batches: int = 50
    checkpoint_every: int = 200
    num_workers: int = 0
    threads: int = 0
    seed: int = 0
    out_dir: str = "runs/train"


def load_train_config(path: str | Path, overrides: list[str] | None = None) -> TrainConfig:
    """Read a ``train:`` YAML file; ``overrides`` are ``key=value`` (dotted for ``data.*``)."""
    path = Path(path)
    with open(path) as f:
        raw = yaml.safe_load(f) or {}
    if "train" not in raw:
        raise ValueError(f"training config {path}: expected a top-level 'train:' mapping")
    data = raw["train"]
    for item in overrides or []:
        key, _, value = item.partition("=")
        target = data
        *parents, leaf = key.split(".")
        for p in parents:
            target = target.setdefault(p, {})
        target[leaf] = yaml.safe_load(value)
    try:
        return from_dict(TrainConfig, data, "train")
    except (KeyError, TypeError) as exc:
        raise ValueError(f"training config {path}: {exc.args[0]}") from exc


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Warm-up from ``warmup_start`` then cosine to ``lr_floor`` (fractions of ``lr``)."""
    total = cfg.epochs * cfg.steps_per_epoch
    warm = cfg.warmup_epochs * cfg.steps_per_epoch
    if step < warm:
        return cfg.warmup_start + (1 - cfg.warmup_start) * step / max(warm, 1)
    progress = min(1.0, (step - warm) / max(total - warm, 1))
    return cfg.lr_floor + (1 - cfg.lr_floor) * 0.5 * (1 + math.cos(math.pi * progress))


def frame_maker(data: DataConfig, model_cfg: ModelConfig):
    """(training keys, validation keys, make(key) → Frame).

    Synthetic keys are scene seeds; a training seed's rig and camera are drawn from it
    (``data.synthetic_rig_range`` and the intrinsics ranges), a validation seed's rig is the
    nominal one moved by ``data.val_rig_offset``.
    """
    if data.source == "synthetic":
        from .data.rigs import offset_rig, random_camera, random_rig
        from .data.synthetic import generate_frame, SyntheticConfig
        overrides = ({"lidar_azimuth_step_deg": data.synthetic_azimuth_step_deg}
                     if data.synthetic_azimuth_step_deg > 0 else {})
        preset = getattr(SyntheticConfig, data.synthetic_preset)(**overrides)
        if data.synthetic_image_size:
            preset = preset.with_image_size(*data.synthetic_image_size)
        val_keys = range(*data.val_seeds)
        vary_camera = bool(data.synthetic_focal_scale or data.synthetic_width_scale
                           or data.synthetic_height_scale or data.synthetic_principal_jitter)

        def make(seed: int):
            if seed in val_keys:
                T_rig = (offset_rig(seed, preset, *data.val_rig_offset)
                         if any(data.val_rig_offset) else None)
                return generate_frame(seed, preset, T_rig)
            rng = np.random.default_rng([seed, 0x816A])
            cfg = preset
            if vary_camera:
                cfg = random_camera(rng, preset, data.synthetic_focal_scale or (1.0, 1.0),
                                    data.synthetic_width_scale or (1.0, 1.0),
                                    data.synthetic_height_scale or (1.0, 1.0),
                                    data.synthetic_principal_jitter)
            T_rig = random_rig(rng, cfg, *data.synthetic_rig_range) if any(
                data.synthetic_rig_range) else None
            return generate_frame(seed, cfg, T_rig)
        return range(*data.train_seeds), val_keys, make
    from .data.real import open_dataset
    if data.source == "kitti_odometry":
        train = [(s, i) for s in data.sequences
                 for i in range(len(open_dataset(data.source, data.root, sequence=s)))]
        val = [(s, i) for s in data.val_sequences
               for i in range(len(open_dataset(data.source, data.root, sequence=s)))]
        cache: dict = {}

        def make(key):
            seq, i = key
            if seq not in cache:
                cache[seq] = open_dataset(data.source, data.root, sequence=seq)
            return cache[seq][i]
        return train, val, make
    ds = open_dataset(data.source, data.root)
    n = len(ds)
    split = max(1, int(0.9 * n))
    return range(split), range(split, n), lambda i: ds[i]


class Progress:
    """A one-line progress bar: step, loss, lr, samples/s, ETA (only on a terminal or every N)."""

    def __init__(self, total: int, start: int = 0, stream=sys.stderr) -> None:
        self.total, self.start, self.t0 = total, start, time.time()
        self.stream = stream
        self.tty = stream.isatty()
        self.last = 0.0

    def update(self, step: int, **values: float) -> None:
        now = time.time()
        if not self.tty and now - self.last < 30 and step != self.total:
            return
        self.last = now
        done = step - self.start
        rate = done / max(now - self.t0, 1e-9)
        eta = (self.total - step) / max(rate, 1e-9)
        bar = "#" * int(20 * step / max(self.total, 1))
        text = " ".join(f"{k} {v:.4g}" for k, v in values.items())
        line = f"[{bar:<20}] {step}/{self.total} {text} {rate:.2f} it/s ETA {eta / 60:.1f} min"
        self.stream.write(("\r" + line) if self.tty else (line + "\n"))
        self.stream.flush()


SELECT_BY = ("L2", "error")


def selection_score(final: dict, select_by: str = "L2") -> tuple[float, ...]:
    """Best-model score of a validation's last step (higher is better).

    ``L2``: L2 rate, then L1 rate, then minus the mean errors in units of the L2 bounds
    (rotation / 2°, translation / 5 cm); ``error``: that error term alone.
    """
    error = final["rot_rmse_deg"]["mean"] / 2.0 + final["trans_rmse_cm"]["mean"] / 5.0
    if select_by == "L2":
        return (final["L2"], final["L1"], -error)
    if select_by == "error":
        return (-error,)
    raise ValueError(f"select_by: expected one of {SELECT_BY}, got {select_by!r}")


def rescore_best(best: dict | None, select_by: str) -> dict | None:
    """Return the kept best validation of a resumed run, scored by ``select_by``.

    Scores of two rules do not compare; checkpoints from before ``select_by`` existed used "L2".
    """
    if best is None or best.get("select_by", "L2") == select_by:
        return best
    return {**best, "select_by": select_by,
            "score": list(selection_score(best["summary"][-1], select_by))}


@torch.no_grad()
def recalibrate_batchnorm(model: torch.nn.Module, batches, precision: str = "fp32") -> int:
    """Replace every BatchNorm's running statistics by their population values over ``batches``.

    Forward passes in training mode, no gradients ("precise BN"); returns the module count.

    Measured on the shipped stage-1 model: the momentum-0.1 running statistics left after training
    put the translation error at 18.7 cm (3 steps, 32 validation scenes) although the same weights
    with batch statistics gave ~12 cm; recalibrated statistics give 11.8 cm. Validation, the
    best-model choice and the saved checkpoints all use recalibrated statistics.
    """
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)
             and m.track_running_stats]
    batches = list(batches)
    if not norms or not batches:          # nothing to average over: keep the statistics as they are
        return 0
    was_training = model.training
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None                  # cumulative average over the batches
    model.train()
    device = next(model.parameters()).device
    amp = torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")
    for batch in batches:
        batch = {k: v.to(device) for k, v in batch.items()}
        with amp:
            model(normalize_image(batch["image"]), batch["points"], batch["K"], batch["T_init"])
    for m, momentum in zip(norms, momenta):
        m.momentum = momentum
    model.train(was_training)
    return len(norms)


@torch.no_grad()
def validate(model: ProjFusion, samples: PerturbedSamples, steps: int, batch_size: int,
             precision: str = "fp32") -> list[dict]:
    """Run the ``steps``-step refinement on every sample; the paper's metrics after each step."""
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    per_step: list[list[dict]] = [[] for _ in range(steps)]
    loader = torch.utils.data.DataLoader(samples, batch_size=batch_size, shuffle=False)
    amp = torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")
    for batch in loader:
        batch = {k: v.to(device) for k, v in batch.items()}
        with amp:
            cache = model.encode_uint8(batch["image"], batch["points"])
            for s, (T, _) in enumerate(model.iterate(cache, batch["T_init"].float(), batch["K"],
                                                     steps)):
                per_step[s].append(calibration_errors(T, batch["T_gt"]))
    model.train(was_training)
    out = []
    for s in range(steps):
        summary = summarize_errors(per_step[s])
        summary.pop("n", None)
        out.append({"step": s + 1, **summary})
    return out


def train_step(model: torch.nn.Module, batch: dict, optimizer, scheduler, params: list,
               weights: torch.Tensor, precision: str = "fp32", grad_clip: float = 1.0
               ) -> tuple[float, float]:
    """One single-step update: weighted L1 between predicted ξ and the target ξ*."""
    device = weights.device
    batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
        xi = model(normalize_image(batch["image"]), batch["points"], batch["K"], batch["T_init"])
    loss = ((xi.float() - batch["target"]).abs() * weights).mean()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(params, grad_clip)
    optimizer.step()
    if scheduler is not None:
        scheduler.step()
    return loss.item(), float(grad_norm)


def _set_trainable(model: ProjFusion, cfg: TrainConfig) -> None:
    for p in model.image_encoder.parameters():
        p.requires_grad_(not cfg.freeze_image_encoder)
    for p in model.point_encoder.parameters():
        p.requires_grad_(not cfg.freeze_point_encoder)
    model.image_encoder.mask_token.requires_grad_(False)  # never used (see ProjFusion)


def train(cfg: TrainConfig, resume: bool = True, log=print) -> dict:
    """Train per ``cfg``; returns the best validation summary. Checkpoints go to ``cfg.out_dir``."""
    if cfg.select_by not in SELECT_BY:
        raise ValueError(f"train.select_by: expected one of {SELECT_BY}, got {cfg.select_by!r}")
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    rank = 0
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if distributed:
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend)
        rank = dist.get_rank()
        if device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
            torch.cuda.set_device(device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    out = Path(cfg.out_dir)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    model_cfg = load_model_config(cfg.model)
    model = ProjFusion(model_cfg)
    if cfg.pretrained_image_encoder:
        state = torch.load(cfg.pretrained_image_encoder, map_location="cpu", weights_only=True)
        load_state_dict_strict(model.image_encoder, state, cfg.pretrained_image_encoder)
    if cfg.init_checkpoint:
        init_model, _ = load_checkpoint(cfg.init_checkpoint)
        if init_model.config.to_dict() != model_cfg.to_dict():
            raise ValueError(f"init_checkpoint {cfg.init_checkpoint}: its model config "
                             f"{init_model.config.name!r} differs from the training model "
                             f"{model_cfg.name!r}")
        model.load_state_dict(init_model.state_dict())
        log(f"initialised from {cfg.init_checkpoint}")
    _set_trainable(model, cfg)
    model.to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, betas=tuple(cfg.betas),
                                  weight_decay=cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, cfg))
    step, best = 0, None
    last = out / "last.pt"
    if resume and last.is_file():
        state = torch.load(last, map_location="cpu", weights_only=False)
        load_state_dict_strict(model, state["model"], str(last))
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        step, best = state["step"], state.get("best")
        best = rescore_best(best, cfg.select_by)
        log(f"resumed from {last} at step {step}")
    train_keys, val_keys, make = frame_maker(cfg.data, model_cfg)
    cache_dir = cfg.data.cache_dir or None
    frames = load_or_make_frames(list(train_keys), make, model_cfg, cache_dir, log)
    val_frames = load_or_make_frames(list(val_keys)[:cfg.val_frames], make, model_cfg, cache_dir,
                                     log)
    total = cfg.epochs * cfg.steps_per_epoch
    per_frame = cfg.perturbations_per_frame
    if cfg.batch_size % per_frame:
        raise ValueError(f"batch_size {cfg.batch_size} is not a multiple of "
                         f"perturbations_per_frame {per_frame}")
    frames_per_batch = cfg.batch_size // per_frame
    samples = PerturbedSamples(frames, model_cfg, cfg.max_rot_deg, cfg.max_trans_m,
                               length=cfg.steps_per_epoch * frames_per_batch,
                               seed=cfg.seed * 1000 + rank,
                               perturbations=per_frame,
                               small_range=(cfg.small_max_rot_deg, cfg.small_max_trans_m),
                               small_count=cfg.small_perturbations,
                               lidar_motion=cfg.lidar_motion)
    # A fixed set of training items for precise-BN (seeded apart from the training draws).
    bn_samples = PerturbedSamples(frames, model_cfg, cfg.max_rot_deg, cfg.max_trans_m,
                                  length=cfg.bn_recalibration_batches * frames_per_batch,
                                  seed=cfg.seed * 1000 + 999, perturbations=per_frame,
                                  small_range=(cfg.small_max_rot_deg, cfg.small_max_trans_m),
                                  small_count=cfg.small_perturbations,
                                  lidar_motion=cfg.lidar_motion)
    bn_order = np.random.default_rng(cfg.seed).permutation(len(frames))
    bn_batches = [torch.utils.data.default_collate(
        [bn_samples[int(bn_order[j % len(frames)])] for j in range(i, i + frames_per_batch)])
        for i in range(0, len(bn_samples), frames_per_batch)
    ] if cfg.bn_recalibration_batches else []
    val_samples = PerturbedSamples(val_frames, model_cfg, cfg.max_rot_deg, cfg.max_trans_m,
                                   seed=987_654_321)
    ddp_model = (torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=False)
                 if distributed else model)
    weights = torch.tensor([cfg.rot_weight] * 3 + [cfg.trans_weight] * 3, device=device)
    progress = Progress(total, step) if rank == 0 else None
    model.train()
    # Frozen encoders always run in eval mode (BatchNorm with running statistics).
    if cfg.freeze_image_encoder:
        model.image_encoder.eval()
    if cfg.freeze_point_encoder:
        model.point_encoder.eval()
    history_path = out / "history.jsonl"
    end = min(total, cfg.stop_at_step) if cfg.stop_at_step > 0 else total
    last_val = None
    while step < end:
        epoch = step // cfg.steps_per_epoch
        samples.set_epoch(epoch)
        start = step % cfg.steps_per_epoch
        sampler = range(start * frames_per_batch, cfg.steps_per_epoch * frames_per_batch)
        loader = torch.utils.data.DataLoader(samples, batch_size=frames_per_batch,
                                             sampler=list(sampler), num_workers=cfg.num_workers,
                                             persistent_workers=False)
        for batch in loader:
            loss, grad_norm = train_step(ddp_model, batch, optimizer, scheduler, params, weights,
                                         cfg.precision, cfg.grad_clip)
            step += 1
            if progress:
                progress.update(step, loss=loss, lr=scheduler.get_last_lr()[0], grad=grad_norm)
            if rank == 0 and (step % cfg.val_every == 0 or step == end):
                recalibrate_batchnorm(model, bn_batches, cfg.precision)
                summary = validate(model, val_samples, cfg.val_steps, cfg.batch_size, cfg.precision)
                if cfg.freeze_image_encoder:
                    model.image_encoder.eval()
                if cfg.freeze_point_encoder:
                    model.point_encoder.eval()
                final = summary[-1]
                last_val = (step, summary)
                log(f"\nvalidation step {step}: " + " | ".join(
                    f"s{r['step']} L2 {r['L2']:.3f} L1 {r['L1']:.3f} "
                    f"rot {r['rot_rmse_deg']['mean']:.2f}° "
                    f"trans {r['trans_rmse_cm']['mean']:.2f} cm" for r in summary))
                with open(history_path, "a") as f:
                    f.write(yaml.safe_dump({"step": step, "loss": loss, "val": summary},
                                           default_flow_style=True, width=10_000))
                score = selection_score(final, cfg.select_by)
                if best is None or tuple(best["score"]) < score:
                    best = {"score": list(score), "step": step, "summary": summary,
                            "select_by": cfg.select_by}
                    save_checkpoint(out / "best.pt", model, _metadata(cfg, step, summary))
            if rank == 0 and (step % cfg.checkpoint_every == 0 or step == end):
                tmp = out / "last.tmp.pt"
                torch.save({"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                            "scheduler": scheduler.state_dict(), "step": step, "best": best,
                            "config": asdict(cfg)}, tmp)
                tmp.replace(last)
            if step >= end or (step % cfg.steps_per_epoch == 0):
                break
    if rank == 0:
        # final.pt carries a validation of its own weights (run now if this call made none at
        # its last step, e.g. a resume of a finished or stopped run)
        if last_val is None or last_val[0] != step:
            recalibrate_batchnorm(model, bn_batches, cfg.precision)
            last_val = (step, validate(model, val_samples, cfg.val_steps, cfg.batch_size,
                                       cfg.precision))
        save_checkpoint(out / "final.pt", model, _metadata(cfg, step, last_val[1]))
    if distributed:
        dist.barrier()
        dist.destroy_process_group()
    return best or {}


def _metadata(cfg: TrainConfig, step: int, summary: list | None) -> dict:
    train_data = cfg.data.train_seeds if cfg.data.source == "synthetic" else cfg.data.sequences
    return {"training": {"config": asdict(cfg), "step": step,
                         "command": "projfusion-train " + " ".join(sys.argv[1:]),
                         "seed": cfg.seed},
            "training_data": f"{cfg.data.source} {train_data}",
            "perturbation": {"max_rot_deg": cfg.max_rot_deg, "max_trans_m": cfg.max_trans_m},
            "validation": summary}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="projfusion-train", description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="training YAML (config/train_*.yaml)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="override config entries, e.g. --set epochs=2 data.train_seeds=[0,10]")
    parser.add_argument("--no-resume", action="store_true",
                        help="start afresh even if OUT/last.pt exists")
    args = parser.parse_args(argv)
    try:
        cfg = load_train_config(args.config, args.set)
    except (OSError, ValueError) as exc:
        print(f"projfusion-train: error: {exc}", file=sys.stderr)
        return 2
    best = train(cfg, resume=not args.no_resume)
    if best:
        print(f"best validation at step {best['step']}: {best['summary'][-1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
