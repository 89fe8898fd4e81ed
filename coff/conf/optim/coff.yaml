# CoFF's optimiser: Adam, lr 1e-4, gradient norm clipped at 10 (SPEC 10).
defaults:
  - adam
