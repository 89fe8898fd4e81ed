"""Where geometry meets images (CoFF): projecting points into views, choosing views, pixel-wise
features per point (stage 1) and image patches per superpoint (stage 2)."""

from coff.cross_modal.patches import LargestBoxPatchBuilder, RotationAugmentation

__all__ = ["LargestBoxPatchBuilder", "RotationAugmentation"]
