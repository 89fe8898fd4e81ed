# @package _global_
# Predator (3DMatch): KPConv encoder + overlap attention + decoder -> probabilistic sampling of 5000
# points per cloud -> RANSAC (SPEC_PREDATOR). Loads official OverlapPredator checkpoints.
defaults:
  - override /backbone: predator
  - override /matcher: predator_sampling
  - override /estimator: ransac_predator

model:
  name: predator
  pyramid:
    num_stages: ${backbone.num_stages}
    voxel_size: ${backbone.voxel_size}
    base_radius: ${backbone.base_radius}
    neighbor_limits: [38, 36, 36, 38]   # the parity fixtures' values (SPEC_PREDATOR 2.2)
  backbone: ${backbone}
  matcher: ${matcher}
  estimator: ${estimator}
