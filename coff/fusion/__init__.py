"""Fusion of image features into the geometric superpoint features (CoFF stage 2, SPEC 7)."""

from coff.fusion.linear_concat import FusedRows, LinearConcatFusion
from coff.fusion.none import NoFusion

__all__ = ["FusedRows", "LinearConcatFusion", "NoFusion"]
