"""Image encoders (registry kind ``image_encoder``): pixel-wise feature maps and patch descriptors."""

from coff.image_encoders.patchnet import PatchNet
from coff.image_encoders.res50unet import Res50UNet
from coff.image_encoders.small_unet import SmallUNet

__all__ = ["PatchNet", "Res50UNet", "SmallUNet"]
