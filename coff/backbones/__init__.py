"""Backbones (registry kind ``backbone``): learned point-feature networks and classical descriptors."""

from coff.backbones.fpfh import FPFHDescriptor
from coff.backbones.kpconv_fpn import BackboneOutput, KPConvFPN
from coff.backbones.predator import PredatorBackbone, PredatorFeatures

__all__ = ["BackboneOutput", "FPFHDescriptor", "KPConvFPN", "PredatorBackbone", "PredatorFeatures"]
