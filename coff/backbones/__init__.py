"""Backbones (registry kind ``backbone``): learned point-feature networks and classical descriptors."""

from coff.backbones.fpfh import FPFHDescriptor
from coff.backbones.kpconv_fpn import BackboneOutput, KPConvFPN

__all__ = ["BackboneOutput", "FPFHDescriptor", "KPConvFPN"]
