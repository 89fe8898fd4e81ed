# @package _global_
# The smallest CoFF training run, for CI and smoke tests: mini_synthetic's model on
# `coff make-synthetic --size tiny` (pixel features computed from the views on the fly), a few steps.
defaults:
  - mini_synthetic

pixel_encoder: {widths: [8, 8, 16, 16]}

data:
  train: {pixel_features: false, point_limit: 3000}
  val: {benchmark: 3DMatch, split: test, pixel_features: false, point_limit: 3000}

training: {num_fine_targets: 16, num_patch_pairs: 16}
trainer: {max_epochs: 1, max_steps: 3, limit_val_batches: 1, log_every_n_steps: 1, accelerator: cpu}
checkpoint: {every_n_train_steps: 1}
