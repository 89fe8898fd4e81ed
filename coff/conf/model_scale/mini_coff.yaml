# @package _global_
# CoFF's CPU size: its geometric part as mini_geotransformer.
defaults:
  - mini_geotransformer
