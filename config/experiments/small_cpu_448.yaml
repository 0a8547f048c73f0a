# Experiment (not shipped): small_cpu with a 224×448 image (16×32 patch tokens instead of 8×16),
# to see whether the image resolution limits small_cpu's translation (issue 3). Every other
# field is config/small_cpu.yaml's, so small_cpu weights load into it unchanged (the position
# embedding is resampled to the grid, DINOv2-style): scripts/change_model_config.py.
model:
  name: small_cpu_448
  image_size: [224, 448]
  image_encoder: {embed_dim: 128, depth: 4, num_heads: 4, patch_size: 14}
  point_encoder: {num_points: 4096, num_groups: 64, group_size: 32, width: 144, depth: 2, num_heads: 4, point_scale: 50.0}
  alignment: {margin: 2.0, num_harmonics: 6}
  attention: {num_heads: 4, head_dim: 32, dual_branch: true}
  aggregation: {planes: 32, pool: [2, 4]}
  head: {hidden: [128, 128]}
