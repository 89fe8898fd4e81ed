# @package _global_
# CoFF inside Predator for CPU training on the default synthetic benchmark: mini_synthetic_predator's
# network with both fusion stages (all_valid), the pixel encoder of mini_synthetic.
defaults:
  - mini_common
  - override /model: coff_predator
  - override /image_encoder@pixel_encoder: small_unet

pixel_encoder: {widths: [16, 32, 64, 128], checkpoint: null}   # its pre-trained checkpoint, for raw RGB-D input
