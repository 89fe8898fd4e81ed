# @package _global_
# The geometry-only twin of mini_synthetic: the same backbone, matcher, data and budget, no images.
defaults:
  - mini_common
  - override /model: geotransformer

data:
  train: {pixel_features: false, views: false}
  val: {pixel_features: false, views: false}
