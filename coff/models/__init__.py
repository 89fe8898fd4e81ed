"""Whole registration pipelines (registry kind ``model``), composed from the other registries."""

from coff.models.classical import FeatureMatchingPipeline
from coff.models.coff import CoFFModel, CoFFOutput
from coff.models.coff_predator import CoFFPredatorModel, CoFFPredatorOutput
from coff.models.geotransformer import GeoTransformerModel, GeoTransformerOutput, PyramidSettings
from coff.models.predator import PredatorModel, PredatorOutput

__all__ = ["CoFFModel", "CoFFOutput", "CoFFPredatorModel", "CoFFPredatorOutput", "FeatureMatchingPipeline",
           "GeoTransformerModel", "GeoTransformerOutput", "PredatorModel", "PredatorOutput", "PyramidSettings"]
