# @package _global_
# CoFF (both fusion stages, all_valid) for CPU training on the default synthetic benchmark; see mini_common.
defaults:
  - mini_common
  - override /model: coff
  - override /image_encoder@pixel_encoder: small_unet

pixel_encoder: {widths: [16, 32, 64, 128], checkpoint: null}   # its pre-trained checkpoint, for raw RGB-D input
