"""Matchers (registry kind ``matcher``): from features to point correspondences."""

from coff.matchers.feature_nn import MutualNearestNeighbourMatcher
from coff.matchers.geotransformer import GeoTransformerMatcher
from coff.matchers.predator_sampling import ProbabilisticSamplingMatcher

__all__ = ["GeoTransformerMatcher", "MutualNearestNeighbourMatcher", "ProbabilisticSamplingMatcher"]
