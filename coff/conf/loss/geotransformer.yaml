# GeoTransformer's training loss: L_coarse + L_fine (SPEC 9).
defaults:
  - total
