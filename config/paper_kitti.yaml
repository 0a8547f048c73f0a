# The paper's network at its defaults (KITTI): DINOv2 ViT-S/14 at 224×448, PointGPT-tiny on
# 8,192 points (128 groups × 64), harmonic embedding n_h = 6, r_p = 2, 6 heads × 64, dual branch.
model:
  name: paper_kitti
  image_size: [224, 448]
  image_encoder: {embed_dim: 384, depth: 12, num_heads: 6, patch_size: 14}
  point_encoder: {num_points: 8192, num_groups: 128, group_size: 64, width: 384, depth: 6, num_heads: 6, point_scale: 50.0}
  alignment: {margin: 2.0, num_harmonics: 6}
  attention: {num_heads: 6, head_dim: 64, dual_branch: true}
  aggregation: {planes: 96, pool: [2, 4]}
  head: {hidden: [128, 128]}
