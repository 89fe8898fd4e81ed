# Predator's training loss (SPEC_PREDATOR 4.5): circle + overlap + w_s saliency, w_s switched per epoch.
defaults:
  - predator_total
