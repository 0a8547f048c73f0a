# Stage 2 of the shipped model: continue from stage 1 (config/train_small_cpu.yaml, 500 scenes,
# which overfitted: validation translation rose after ~2,000 steps) on 4,000 fresh scenes.
# Scenes are rendered at half the KITTI size (621×188, 0.18 s instead of 0.50 s a scene; the
# model sees 224×112 either way) with the full 64-beam LiDAR.
train:
  model: small_cpu
  init_checkpoint: runs/small_cpu/best.pt
  data:
    source: synthetic
    synthetic_preset: kitti
    synthetic_image_size: [621, 188]
    train_seeds: [10000, 14000]
    val_seeds: [1000000, 1000064]
    cache_dir: scratch/scenes_half
  max_rot_deg: 10.0
  max_trans_m: 0.5
  batch_size: 32
  perturbations_per_frame: 4
  small_perturbations: 1         # one of the four from 2°/10 cm: the residuals steps 2-3 see
  small_max_rot_deg: 2.0
  small_max_trans_m: 0.1
  epochs: 28
  stop_at_step: 6000             # stopped for time at 6,000 of the 7,000 steps of its schedule
  steps_per_epoch: 250
  lr: 3.0e-4
  weight_decay: 1.0e-2
  grad_clip: 1.0
  warmup_epochs: 0.2
  precision: fp32
  freeze_image_encoder: false
  freeze_point_encoder: false
  val_every: 250
  val_frames: 64
  checkpoint_every: 100
  seed: 1
  out_dir: runs/small_cpu_ft
