"""Image encoders (registry kind ``image_encoder``): pixel-wise feature maps and patch descriptors."""

from coff.image_encoders.patchnet import PatchNet

__all__ = ["PatchNet"]
