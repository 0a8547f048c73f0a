# Rig-agnostic training of the shipped small_cpu model (issue 14): every training scene has its
# own mount (up to 0.6 m / 10° from nominal) and its own camera (focal length, image size,
# principal point), and every sample's LiDAR frame is moved by a random rigid motion (up to
# 15° / 0.5 m) with the ground truth moved with it, so that answering "the training rig" no
# longer scores. Continues from the previous shipped weights (stage 3 of
# config/train_small_cpu_stage3.yaml), which read rotation from the image but translation from
# the rig. Validation: 128 scenes with the mount moved by exactly 0.3 m / 5° (the rule of
# `projfusion-eval --rig-offset 0.3 5`), best model by the continuous error rule.
train:
  model: small_cpu
  init_checkpoint: projfusion_core/weights/small_cpu_synthetic.pt
  data:
    source: synthetic
    synthetic_preset: kitti
    synthetic_image_size: [621, 188]
    train_seeds: [20000, 23000]
    val_seeds: [1000000, 1000128]
    val_rig_offset: [0.3, 5.0]
    synthetic_rig_range: [0.6, 10.0]
    synthetic_focal_scale: [0.8, 1.25]
    synthetic_width_scale: [0.9, 1.1]
    synthetic_height_scale: [0.9, 1.5]
    synthetic_principal_jitter: 0.03
    cache_dir: scratch/scenes_rigs
  lidar_motion: [15.0, 0.5]
  max_rot_deg: 10.0
  max_trans_m: 0.5
  batch_size: 32
  perturbations_per_frame: 4
  small_perturbations: 1
  small_max_rot_deg: 2.0
  small_max_trans_m: 0.1
  epochs: 18                     # 4,500 steps (steps 1-1,400 ran with a 6,000-step schedule: lr up to 10 % higher)
  steps_per_epoch: 250
  lr: 3.0e-4
  weight_decay: 1.0e-2
  grad_clip: 1.0
  warmup_epochs: 0.4
  precision: fp32
  freeze_image_encoder: false
  freeze_point_encoder: false
  val_every: 500
  val_frames: 128
  select_by: error
  checkpoint_every: 100
  seed: 3
  out_dir: runs/small_cpu_rigs
