# @package _global_
# GeoTransformer (3DMatch): KPConv-FPN + geometric transformer + LGR, no image features.
defaults:
  - override /backbone: kpconv_fpn
  - override /matcher: geotransformer
  - override /estimator: lgr

model:
  name: geotransformer
  pyramid:
    num_stages: ${backbone.num_stages}
    voxel_size: ${backbone.voxel_size}
    base_radius: ${backbone.base_radius}
    neighbor_limits: [38, 36, 36, 38]   # the official 3DMatch demo values (SPEC 3.3)
  input_features: ones   # per level-0 point: ones (official) or fpfh ([FPFH/100 | 1], needs backbone.input_dim=34)
  backbone: ${backbone}
  matcher: ${matcher}
  estimator: ${estimator}
