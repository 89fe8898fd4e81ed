"""Fusion of image features into the geometric features (CoFF stage 2, SPEC 7).

A fusion plugin is called on the L2-normalised superpoint features of both clouds, before
superpoint matching, and returns the features to match with.
"""

from coff.fusion.none import NoFusion

__all__ = ["NoFusion"]
