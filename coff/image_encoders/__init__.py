"""Image encoders (pixel-wise and patch-wise) for CoFF's cross-modal stages; registry kind ``image_encoder``."""
