# @package _global_
# What mini_synthetic (CoFF) and mini_synthetic_geometry (its geometry-only twin) share: sized for CPU
# training (<= 60 min on 2 cores) on the default synthetic benchmark (docs/results.md). Every stage as in
# CoFF; narrower widths and a 4 cm voxel (lengths scaled by 1.6 from 3DMatch's 2.5 cm). Data: fragments
# pre-subsampled to 4 cm with their pixel features from a pre-trained small U-Net (docs/results.md):
#   coff pretrain-pixel-encoder SYN --out encoder.pth
#   coff extract-pixel-features --fragments SYN/data --frames SYN/image --out MINI/data --voxel-size 0.04 \
#       --encoder small_unet --checkpoint encoder.pth encoder.widths=[16,32,64,128]
#   (MINI/metadata and MINI/image: links to SYN's)
backbone: {voxel_size: 0.04, init_dim: 32, group_norm: 8}
matcher: {input_dim: 512, hidden_dim: 128, sigma_d: 0.32, num_points_in_patch: 32, num_correspondences: 128}
estimator: {acceptance_radius: 0.16}
model:
  pyramid: {neighbor_limits: null}   # calibrated on the training pairs
loss:
  fine: {positive_radius: 0.08}

data:
  train: {root: "???", benchmark: train, split: train}
  val: {root: "${data.train.root}", benchmark: val, split: train}

optim: {lr: 1.0e-3}   # x10 the official rate: a CPU budget of ~1.5k steps instead of ~800k (SPEC 10)
training: {matching_radius: 0.08}
trainer: {max_epochs: 2, limit_val_batches: 50, log_every_n_steps: 20}
checkpoint: {every_n_train_steps: 200}
