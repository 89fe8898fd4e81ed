"""Predator (OverlapPredator, Huang et al. CVPR 2021) as a backbone plugin: ``backbone: predator``."""

from coff.backbones.predator.network import FUSION_PLACEMENTS, PredatorBackbone, PredatorFeatures

__all__ = ["FUSION_PLACEMENTS", "PredatorBackbone", "PredatorFeatures"]
