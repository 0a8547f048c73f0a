# Stage 3 of the shipped model: continue from stage 2 (config/train_small_cpu_finetune.yaml,
# whose validation translation was still falling at its last step) on the same 4,000 scenes,
# with a lower peak learning rate and a new cosine schedule. Validation on 128 scenes, best
# model by the continuous error rule (L2 rates near 15 % are too noisy to rank checkpoints).
train:
  model: small_cpu
  init_checkpoint: runs/small_cpu_ft/final.pt
  data:
    source: synthetic
    synthetic_preset: kitti
    synthetic_image_size: [621, 188]
    train_seeds: [10000, 14000]
    val_seeds: [1000000, 1000128]
    cache_dir: scratch/scenes_half
  max_rot_deg: 10.0
  max_trans_m: 0.5
  batch_size: 32
  perturbations_per_frame: 4
  small_perturbations: 1
  small_max_rot_deg: 2.0
  small_max_trans_m: 0.1
  epochs: 16                     # 4,000 steps (the first 300 ran with a 6,000-step schedule; lr ≤ 1 % different)
  steps_per_epoch: 250
  lr: 1.5e-4
  weight_decay: 1.0e-2
  grad_clip: 1.0
  warmup_epochs: 0.2
  precision: fp32
  freeze_image_encoder: false
  freeze_point_encoder: false
  val_every: 500
  val_frames: 128
  select_by: error
  checkpoint_every: 100
  seed: 2
  out_dir: runs/small_cpu_s3
