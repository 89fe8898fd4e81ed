# @package _global_
# GeoTransformer-family CPU size (mini_synthetic, mini_synthetic_geometry): KPConv-FPN init_dim 32,
# GroupNorm 8, 4 cm voxel; matcher hidden 128, 32 points per patch, 128 fine correspondences.
backbone: {voxel_size: 0.04, init_dim: 32, group_norm: 8}
matcher: {input_dim: 512, hidden_dim: 128, sigma_d: 0.32, num_points_in_patch: 32, num_correspondences: 128}
estimator: {acceptance_radius: 0.16}
loss:
  fine: {positive_radius: 0.08}
  point: {positive_radius: 0.08, safe_radius: 0.2}
optim: {lr: 1.0e-3}   # x10 the official rate: a CPU budget of ~1.5k steps instead of ~800k (SPEC 10)
training: {matching_radius: 0.08}
