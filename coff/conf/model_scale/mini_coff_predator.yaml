# @package _global_
# CoFF-in-Predator's CPU size: mini_predator's network; node patches of 32 level-1 points.
defaults:
  - mini_predator
model: {points_per_node: 32}
