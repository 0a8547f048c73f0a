# The paper's network for nuScenes (32-beam LiDAR, 1600×900 images resized to 224×448).
model:
  name: paper_nuscenes
  image_size: [224, 448]
  image_encoder: {embed_dim: 384, depth: 12, num_heads: 6, patch_size: 14}
  point_encoder: {num_points: 8192, num_groups: 128, group_size: 64, width: 384, depth: 6, num_heads: 6, point_scale: 50.0}
  alignment: {margin: 2.0, num_harmonics: 6}
  attention: {num_heads: 6, head_dim: 64, dual_branch: true}
  aggregation: {planes: 96, pool: [2, 4]}
  head: {hidden: [128, 128]}
