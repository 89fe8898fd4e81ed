"""Where geometry meets images (CoFF): projecting points into views, choosing views, pixel-wise
features per point (stage 1) and image patches per superpoint (stage 2)."""

from coff.cross_modal.patches import LargestBoxPatchBuilder
from coff.cross_modal.pixel_features import extract_pixel_features
from coff.cross_modal.view_selectors import ComplementSelector, MeanSelector, RandomSelector

__all__ = [
    "ComplementSelector",
    "LargestBoxPatchBuilder",
    "MeanSelector",
    "RandomSelector",
    "extract_pixel_features",
]
