# @package _global_
# What the CPU presets share: sized for CPU training (<= 60 min on 2 cores) on the default synthetic
# benchmark (docs/results.md). The model sizes come from model_scale/mini_<model>.yaml (every length of
# the 3DMatch configuration scaled by 1.6 for a 4 cm voxel). Data: fragments pre-subsampled to 4 cm
# with their pixel features from a pre-trained small U-Net (docs/results.md):
#   coff pretrain-pixel-encoder SYN --out encoder.pth
#   coff extract-pixel-features --fragments SYN/data --frames SYN/image --out MINI/data --voxel-size 0.04 \
#       --encoder small_unet --checkpoint encoder.pth encoder.widths=[16,32,64,128]
#   (MINI/metadata and MINI/image: links to SYN's)
defaults:
  - override /scale: mini

model:
  pyramid: {neighbor_limits: null}   # calibrated on the training pairs

data:
  train: {root: "???", benchmark: train, split: train}
  val: {root: "${data.train.root}", benchmark: val, split: train}

trainer: {max_epochs: 2, limit_val_batches: 50, log_every_n_steps: 20}
checkpoint: {every_n_train_steps: 200}
