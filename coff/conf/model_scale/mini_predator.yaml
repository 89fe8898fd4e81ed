# @package _global_
# Predator's CPU size (mini_synthetic_predator): half the widths (init_dim 32, GNN 128), a 4 cm voxel and
# every length of the 3DMatch configuration scaled by 1.6, as the GeoTransformer-family presets.
backbone: {voxel_size: 0.04, init_dim: 32, gnn_dim: 128}
matcher: {num_points: 2000}          # ~5-17 k points per fragment at 4 cm
estimator: {distance_threshold: 0.08}
loss:
  circle: {positive_radius: 0.06, safe_radius: 0.16}
  saliency: {matchability_radius: 0.08}
optim: {lr: 0.05}                    # x10 the official rate, as the GeoTransformer-family presets
training: {overlap_radius: 0.06, matching_radius: 0.08}
