# Experiment (not shipped, issue 3): fine-tune the shipped small_cpu weights at a 224×448 input
# (config/experiments/small_cpu_448.yaml) on 1,500 fresh scenes rendered at 900×272, to see whether
# the image resolution limits the translation. First:
#   python scripts/change_model_config.py projfusion_core/weights/small_cpu_synthetic.pt \
#       config/experiments/small_cpu_448.yaml runs/small_cpu_448_init.pt
# Result (session 4, seed 3, 2,000 steps = 64 k samples, ~50 min on the 2-core CPU; best.pt = step
# 2,000): on its 64 validation scenes, step 3, 1.03° / 9.25 cm / L2 20.3 % against the shipped
# 112×224 model's 1.155° / 9.42 cm / 7.8 % on the same scenes and perturbations;
# `projfusion-eval --checkpoint runs/small_cpu_448/best.pt --dataset synthetic --seed 12345
# --frames 200 --perturb 10 0.5 --steps 3`: 1.054° / 9.213 cm / L1 1.0 % / L2 14.5 % against
# the shipped 1.148° / 9.235 cm / 0.5 % / 11.0 %. Rotation improves, translation does not move
# in this budget: twice the resolution is not what holds the translation at 9 cm short-term.
train:
  model: config/experiments/small_cpu_448.yaml
  init_checkpoint: runs/small_cpu_448_init.pt
  data:
    source: synthetic
    synthetic_preset: kitti
    synthetic_image_size: [900, 272]
    train_seeds: [20000, 21500]
    val_seeds: [1000000, 1000064]
    cache_dir: scratch/scenes_900
  max_rot_deg: 10.0
  max_trans_m: 0.5
  batch_size: 32
  perturbations_per_frame: 4
  small_perturbations: 1
  small_max_rot_deg: 2.0
  small_max_trans_m: 0.1
  epochs: 16
  steps_per_epoch: 125
  lr: 1.5e-4
  weight_decay: 1.0e-2
  grad_clip: 1.0
  warmup_epochs: 0.2
  precision: fp32
  freeze_image_encoder: false
  freeze_point_encoder: false
  val_every: 250
  val_frames: 64
  select_by: error
  checkpoint_every: 50
  seed: 3
  out_dir: runs/small_cpu_448
