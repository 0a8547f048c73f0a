# The shipped model: small_cpu trained from scratch on the synthetic world, on this 2-core CPU.
# Encoders are trained (no pretrained weights are available offline); fp32 (bf16 autocast measured slower for this small model on this CPU).
train:
  model: small_cpu
  data:
    source: synthetic
    synthetic_preset: kitti
    train_seeds: [0, 500]
    val_seeds: [1000000, 1000064]
    cache_dir: scratch/scenes
  max_rot_deg: 10.0
  max_trans_m: 0.5
  batch_size: 32
  perturbations_per_frame: 4     # 8 scenes × 4 initial extrinsics: encoders run once per scene
  epochs: 10
  steps_per_epoch: 250
  lr: 5.0e-4
  weight_decay: 1.0e-2
  grad_clip: 1.0
  warmup_epochs: 0.4
  precision: fp32
  freeze_image_encoder: false
  freeze_point_encoder: false
  val_every: 250
  val_frames: 48
  bn_recalibration_batches: 0    # stage 1 ran before precise-BN existed (its best.pt was chosen without it)
  checkpoint_every: 100
  seed: 0
  out_dir: runs/small_cpu
