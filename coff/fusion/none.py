from __future__ import annotations

from torch import nn

from coff.registry import register


@register("fusion", "none")
class NoFusion(nn.Module):
    """Geometry only: superpoint features pass unchanged (the GeoTransformer baseline)."""

    def forward(self, ref_feats_c, src_feats_c, **context):
        return ref_feats_c, src_feats_c
