# @package _global_
# Predator for CPU training on the default synthetic benchmark, the budget of the other mini presets;
# geometry only (see mini_common, model_scale/mini_predator).
defaults:
  - mini_common
  - override /model: predator

data:
  train: {pixel_features: false, views: false}
  val: {pixel_features: false, views: false}
