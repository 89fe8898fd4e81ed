# CoFF-in-Predator: Predator's loss plus CoFF's patch loss on the bottleneck nodes (weight_img).
defaults:
  - predator_total
