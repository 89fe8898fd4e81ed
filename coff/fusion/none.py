from __future__ import annotations

from torch import nn

from coff.fusion.linear_concat import FusedRows
from coff.registry import register


@register("fusion", "none")
class NoFusion(nn.Module):
    """No image features at the superpoint level: the rows stay geometric (the "pixel only" ablation)."""

    uses_images = False  # models skip building and encoding patches

    def __init__(self):  # no arguments: a misspelt config key is an error, not silently dropped
        super().__init__()

    def forward(self, feats, nodes, image_feats) -> FusedRows:
        empty = feats.new_zeros((0, feats.shape[1]))
        return FusedRows(feats, empty, empty)
