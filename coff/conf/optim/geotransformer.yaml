# GeoTransformer's optimiser: Adam, lr 1e-4 (SPEC 10). Clipping at 10 as CoFF's trainer (the official
# GeoTransformer trainer does not clip; see issue H).
defaults:
  - adam
