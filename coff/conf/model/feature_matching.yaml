# @package _global_
# Classical pipeline: descriptors (FPFH) -> nearest-neighbour matching -> RANSAC.
defaults:
  - override /backbone: fpfh
  - override /matcher: mutual_nn
  - override /estimator: ransac

model:
  name: feature_matching
  voxel_size: ${backbone.voxel_size}
  backbone: ${backbone}
  matcher: ${matcher}
  estimator: ${estimator}
