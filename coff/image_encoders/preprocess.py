"""The official image preprocessing of CoFF stage 1 (SPEC 5.2; fixture coff_pixel_features_3dmatch,
README steps 3-4), bit-exact without torchvision.

* Colour: uint8 RGB (H, W, 3) -> float32 CHW ``x / 255`` (no mean/std normalisation) -> bilinear
  resize with antialiasing, which is what torchvision's ``Resize`` runs on a tensor since 0.17.
* Depth: nearest resize by PyTorch's rule (source index ``floor(i * H_in / H_out)``, so ``[::4, ::4]``
  for 480 -> 120; PIL's nearest samples other pixels) -> float32 division by the depth scale.
  0 stays 0 (invalid).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

#: (height, width) of the network input and of the feature grid / resized depth (SPEC 5.2).
IMAGE_SIZE = (240, 320)
FEATURE_SIZE = (120, 160)


def preprocess_color(rgb: np.ndarray, size: tuple[int, int] = IMAGE_SIZE) -> torch.Tensor:
    """(H, W, 3) uint8 RGB -> (3, size[0], size[1]) float32 in [0, 1]."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got shape {rgb.shape} dtype {rgb.dtype}")
    x = torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))).float() / 255.0
    return F.interpolate(x[None], size=tuple(size), mode="bilinear", align_corners=False, antialias=True)[0]


def resize_depth(depth: np.ndarray, size: tuple[int, int] = FEATURE_SIZE) -> torch.Tensor:
    """(H, W) depth of any numeric dtype -> (size) float32 by PyTorch nearest sampling (values kept)."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"expected an (H, W) depth image, got shape {depth.shape}")
    # float32 holds every 16-bit depth value exactly, so converting before sampling changes nothing
    x = torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32))
    return F.interpolate(x[None, None], size=tuple(size), mode="nearest")[0, 0]


def preprocess_depth(depth: np.ndarray, size: tuple[int, int] = FEATURE_SIZE, depth_scale: float = 1000.0) -> torch.Tensor:
    """(H, W) raw depth (e.g. uint16 millimetres) -> (size) float32 metres ``= float32(d) / float32(scale)``
    (a float32 division: multiplying by 0.001 gives other bits)."""
    return resize_depth(depth, size) / torch.tensor(depth_scale, dtype=torch.float32)
