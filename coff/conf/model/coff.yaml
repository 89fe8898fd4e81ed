# @package _global_
# CoFF (3DMatch): image features fused at the input (pixel-wise, stage 1) and at the superpoints
# (patch-wise, stage 2) of a KPConv-FPN + geometric transformer + LGR model.
defaults:
  - override /backbone: kpconv_fpn
  - override /matcher: geotransformer
  - override /estimator: lgr
  - override /fusion: linear_concat

backbone:
  input_dim: 129        # [pixel feature (128) | 1]; 1 with pixel_features: false
  init_dim: 256
matcher:
  input_dim: 4096       # = init_dim * 2**num_stages

model:
  name: coff
  select: all_valid     # all_valid | predicted | oracle_gt (official test path: uses the ground truth)
  pixel_features: true
  input_features: ones  # the geometric part of the input: ones (official) or fpfh ([pixel | FPFH/100 | 1], backbone.input_dim=162)
  pyramid:
    num_stages: ${backbone.num_stages}
    voxel_size: ${backbone.voxel_size}
    base_radius: ${backbone.base_radius}
    neighbor_limits: [53, 34, 34, 38]   # the official CoFF test values (SPEC 3.3)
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
