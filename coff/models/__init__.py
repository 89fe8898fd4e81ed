"""Whole registration pipelines (registry kind ``model``), composed from the other registries."""

from coff.models.classical import FeatureMatchingPipeline
from coff.models.coff import CoFFModel, CoFFOutput
from coff.models.geotransformer import GeoTransformerModel, GeoTransformerOutput, PyramidSettings

__all__ = ["CoFFModel", "CoFFOutput", "FeatureMatchingPipeline", "GeoTransformerModel", "GeoTransformerOutput", "PyramidSettings"]
