# The reference recipe (DESIGN.md) on KITTI odometry: frozen encoders (official DINOv2 weights),
# single-step L1 training at 10°/50 cm, AdamW 5e-4, cosine with 2 warm-up epochs, 30 × 1024 × 16.
# Needs a GPU to finish in reasonable time; on this CPU it runs ~3 samples/s.
train:
  model: paper_kitti
  pretrained_image_encoder: ""   # path to dinov2_vits14_pretrain.pth
  data:
    source: kitti_odometry
    root: /data/kitti/odometry/dataset
    sequences: ["00", "01", "02", "03", "04", "05", "06", "07", "08", "09", "10", "11", "12", "17", "19", "20", "21"]
    val_sequences: ["13"]
  max_rot_deg: 10.0
  max_trans_m: 0.5
  batch_size: 16
  epochs: 30
  steps_per_epoch: 1024
  lr: 5.0e-4
  weight_decay: 1.0e-2
  grad_clip: 1.0
  warmup_epochs: 2
  precision: fp32
  freeze_image_encoder: true
  freeze_point_encoder: true
  val_every: 1024
  val_frames: 500
  seed: 0
  out_dir: runs/paper_kitti
