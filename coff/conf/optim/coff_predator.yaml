# CoFF-in-Predator: Predator's SGD settings (no official recipe exists).
defaults:
  - predator
