# GeoTransformer's optimiser as its official trainer runs it: Adam, lr 1e-4 (SPEC 10), no gradient
# clipping (CoFF's trainer clips at 10: optim/coff.yaml). A non-finite gradient still skips the step.
defaults:
  - adam
  - _self_

grad_clip: null
