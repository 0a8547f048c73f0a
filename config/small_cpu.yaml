# A CPU-trainable configuration through the same code paths: 112×224 image, ViT 128×4,
# 4,096 points in 64 groups of 32, point width 144 × 2 layers (divisible by 6 for the sine position embedding), 4 heads × 32.
model:
  name: small_cpu
  image_size: [112, 224]
  image_encoder: {embed_dim: 128, depth: 4, num_heads: 4, patch_size: 14}
  point_encoder: {num_points: 4096, num_groups: 64, group_size: 32, width: 144, depth: 2, num_heads: 4, point_scale: 50.0}
  alignment: {margin: 2.0, num_harmonics: 6}
  attention: {num_heads: 4, head_dim: 32, dual_branch: true}
  aggregation: {planes: 32, pool: [2, 4]}
  head: {hidden: [128, 128]}
