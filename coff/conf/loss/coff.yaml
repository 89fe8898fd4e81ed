# CoFF's training loss: L_coarse + L_fine + L_img (SPEC 9).
defaults:
  - total
