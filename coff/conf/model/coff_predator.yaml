# @package _global_
# CoFF inside Predator (SPEC_PREDATOR 8): pixel features as the 129-d input (stage 1), patch features
# fused into the bottleneck nodes (stage 2); Predator's sampling + RANSAC.
defaults:
  - override /backbone: predator
  - override /matcher: predator_sampling
  - override /estimator: ransac_predator
  - override /fusion: linear_concat

backbone:
  input_dim: 129        # [pixel feature (128) | 1]; 1 with pixel_features: false

model:
  name: coff_predator
  select: all_valid     # all_valid | predicted | oracle_gt (the official CoFF test path: uses the ground truth)
  pixel_features: true
  fusion_placement: after_projection   # after proj_gnn (default) | before_gnn (after bottle)
  points_per_node: 64   # level-1 points per node patch, for the GT node pairs (oracle_gt, patch loss)
  pyramid:
    num_stages: ${backbone.num_stages}
    voxel_size: ${backbone.voxel_size}
    base_radius: ${backbone.base_radius}
    neighbor_limits: [38, 36, 36, 38]
  backbone: ${backbone}
  matcher: ${matcher}
  estimator: ${estimator}
  fusion: ${fusion}
  patch_encoder: ${patch_encoder}
  # the image side, for registering raw RGB-D fragments (coff register --ref-views/--src-views):
  pixel_encoder: ${pixel_encoder}   # needs its own weights: pixel_encoder.checkpoint=resnet_50_pri3d.pth
  view_selector: ${view_selector}
  patch_builder: ${patch_builder}
  depth_threshold: 0.1
