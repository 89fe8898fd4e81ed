"""Image patches per superpoint (CoFF stage 2, SPEC 6.1): the bounding box of each superpoint's
neighbourhood in every view of its fragment, the largest usable box, cut and resized to 64x64.

Vectorised over superpoints and views: every level-2 point is projected once per view, then one
gather per cloud and masked min/max reductions give all boxes; only the crops and resizes run per
patch (Pillow, for parity with the official patches).

Difference from OFF: each fragment is projected with its own cameras' intrinsics; OFF uses the ref
scene's intrinsics for both fragments (the same file for 3DMatch pairs, which share a scene).
"""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image

from coff.containers import Augmentation, ImagePatches, PointPyramid
from coff.data.cameras import Camera, CameraError, FragmentViews
from coff.registry import register


@register("patch_builder", "bbox_largest")
class LargestBoxPatchBuilder:
    """One ``patch_size`` x ``patch_size`` RGB patch per superpoint from the view where its
    neighbourhood's bounding box is largest (SPEC 6.1, 17.12).

    ``min_size``: both box sides must have at least this many pixels. ``color_size`` = (W, H):
    resize colour images of another size to it first (OpenCV ``INTER_AREA``, intrinsics scaled by the
    size ratio; ScanNet++: ``(640, 480)``, SPEC 6.1 step 4); ``None`` keeps each camera's resolution.
    """

    def __init__(self, patch_size: int = 64, min_size: int = 10, color_size: Sequence[int] | None = None):
        self.patch_size = int(patch_size)
        self.min_size = int(min_size)
        self.color_size = None if color_size is None else (int(color_size[0]), int(color_size[1]))

    def __call__(self, pyramid: PointPyramid, ref_views: FragmentViews, src_views: FragmentViews,
                 ref_images: Sequence[np.ndarray] | None = None, src_images: Sequence[np.ndarray] | None = None,
                 augmentation: Augmentation | None = None) -> ImagePatches:
        """Patches of every superpoint (``pyramid.points[-1]``) whose neighbourhood is
        ``pyramid.subsampling[-1]`` (level-2 points, global indices, padded).

        ``ref_images`` / ``src_images``: each view's (H, W, 3) uint8 RGB colour image, in the views'
        order; ``None`` reads the needed ones from the cameras' ``color_path`` (with Pillow, as OFF).
        """
        support = pyramid.points[-2].detach().cpu().numpy()
        neighbours = pyramid.subsampling[-1].detach().cpu().numpy()
        support_lengths = [int(n) for n in pyramid.lengths[-2]]
        node_lengths = [int(n) for n in pyramid.lengths[-1]]
        if neighbours.shape[0] != sum(node_lengths):
            raise ValueError(f"subsampling[-1] has {neighbours.shape[0]} rows but the pyramid has "
                             f"{sum(node_lengths)} superpoints")

        cuts, index, lengths, views, boxes = [], [], [], [], []
        node_offset, support_offset = 0, 0
        clouds = (("ref", ref_views, ref_images), ("src", src_views, src_images))
        pool = ThreadPoolExecutor(max_workers=2)  # Pillow releases the GIL while decoding and resizing
        for (cloud, fragment, colors), n_nodes, n_support in zip(clouds, node_lengths, support_lengths):
            points = support[support_offset:support_offset + n_support]
            if augmentation is not None:
                points = augmentation.undo(points, cloud)
            rows = neighbours[node_offset:node_offset + n_nodes] - support_offset
            chosen, box = self._select(points, rows, fragment)
            keep = np.flatnonzero(chosen >= 0)
            cuts.append(pool.submit(self._cut, fragment, colors, chosen[keep], box[keep], cloud))
            index.append(keep + node_offset)
            lengths.append(keep.size)
            views.append(chosen[keep])
            boxes.append(box[keep])
            node_offset += n_nodes
            support_offset += n_support

        codes = np.concatenate([cut.result() for cut in cuts])
        pool.shutdown()
        return ImagePatches(
            images=torch.from_numpy(np.divide(codes, np.float32(255), dtype=np.float32)),  # = float32(code) / 255
            superpoint_index=torch.from_numpy(np.concatenate(index).astype(np.int64)),
            lengths=torch.tensor(lengths, dtype=torch.int64),
            views=torch.from_numpy(np.concatenate(views).astype(np.int64)),
            boxes=torch.from_numpy(np.concatenate(boxes).astype(np.int64)),
        )

    # --------------------------------------------------------------------------------- geometry
    def _frame(self, camera: Camera) -> tuple[np.ndarray, int, int]:
        """Intrinsics and image size the boxes are computed for."""
        if self.color_size is None or self.color_size == camera.size:
            return camera.intrinsics, camera.width, camera.height
        width, height = self.color_size
        k = camera.intrinsics.copy()
        # fx, cx by the width ratio, fy, cy by the height ratio. OFF swaps the two ratios, which only
        # matters when the aspect ratio changes (ScanNet++ 1920x1440 -> 640x480: 1/3 for all four).
        k[0] *= width / camera.width
        k[1] *= height / camera.height
        return k, width, height

    def _select(self, points: np.ndarray, rows: np.ndarray, fragment: FragmentViews) -> tuple[np.ndarray, np.ndarray]:
        """Per superpoint (row of local neighbour indices; out-of-range = padding): the chosen view
        (-1: none) and the box (u0, v0, u1, v1) in it."""
        valid = (rows >= 0) & (rows < points.shape[0])
        gather = np.where(valid, rows, 0)
        num_views = len(fragment)
        box = np.empty((num_views, rows.shape[0], 4), dtype=np.int32)
        for view in range(num_views):
            k, width, height = self._frame(fragment.cameras[view])
            cam = fragment.to_camera(points, view)
            # Arithmetic in the camera points' dtype: float32 for the identity view, float64 otherwise
            # (README item 17); np.round is half-to-even. No z > 0 test (SPEC 6.1 step 5).
            real = cam.dtype.type
            with np.errstate(divide="ignore", invalid="ignore"):
                u = np.round(cam[:, 0] * real(k[0, 0]) / cam[:, 2] + real(k[0, 2]))
                v = np.round(cam[:, 1] * real(k[1, 1]) / cam[:, 2] + real(k[1, 2]))
            for axis, coord, limit in ((0, u, width), (1, v, height)):
                values = coord[gather]
                # fmin/fmax skip NaN (0/0, a point at the camera centre), where OFF is undefined.
                low = np.fmin.reduce(np.where(valid, values, np.inf), axis=1)
                high = np.fmax.reduce(np.where(valid, values, -np.inf), axis=1)
                box[view, :, axis] = np.clip(low, 0, limit).astype(np.int32)
                box[view, :, axis + 2] = np.clip(high, 0, limit).astype(np.int32)
        sides = box[:, :, 2:] - box[:, :, :2]
        usable = (sides >= self.min_size).all(axis=2)  # empty neighbourhoods give negative sides
        total = sides.sum(axis=2)
        # Cascade of SPEC 6.1 step 6, for any number of views: view v wins if usable, strictly larger
        # than every earlier view and at least as large as every later one; the last view needs only
        # to be usable.
        chosen = np.full(rows.shape[0], -1, dtype=np.int64)
        for view in range(num_views):
            wins = usable[view] & (chosen < 0)
            if view < num_views - 1:
                wins &= (total[view] > total[:view]).all(axis=0) & (total[view] >= total[view + 1:]).all(axis=0)
            chosen[wins] = view
        picked = box[np.maximum(chosen, 0), np.arange(rows.shape[0])]
        return chosen, picked

    # --------------------------------------------------------------------------------- pixels
    def _cut(self, fragment: FragmentViews, colors: Sequence[np.ndarray] | None, views: np.ndarray,
             boxes: np.ndarray, cloud: str) -> np.ndarray:
        """(P, S, S, 3) uint8: ``image[v0:v1, u0:u1]`` resized with Pillow's default filter (bicubic)."""
        size = self.patch_size
        if colors is not None and len(colors) != len(fragment):
            raise ValueError(f"{cloud}: {len(colors)} colour images for {len(fragment)} views")
        pixels: list[bytes] = [b""] * views.size
        for view in np.unique(views):
            image = Image.fromarray(self._color(fragment.cameras[view], None if colors is None else colors[view], cloud))
            for i in np.flatnonzero(views == view):
                pixels[i] = image.crop(boxes[i].tolist()).resize((size, size)).tobytes()
        return np.frombuffer(b"".join(pixels), dtype=np.uint8).reshape(views.size, size, size, 3)

    def _color(self, camera: Camera, color: np.ndarray | None, cloud: str) -> np.ndarray:
        color = camera.read_color() if color is None else np.asarray(color)
        if color.dtype != np.uint8 or color.ndim != 3 or color.shape[2] != 3:
            raise CameraError(f"{cloud} view of frame {camera.frame_id}: colour must be (H, W, 3) uint8 RGB, "
                              f"got {color.dtype} {color.shape}")
        if color.shape[:2] != (camera.height, camera.width):
            raise CameraError(f"{cloud} view of frame {camera.frame_id}: colour image is {color.shape[1]}x"
                              f"{color.shape[0]} but the camera expects {camera.width}x{camera.height}")
        if self.color_size is not None and self.color_size != camera.size:
            import cv2

            color = cv2.resize(color, self.color_size, interpolation=cv2.INTER_AREA)
        return color
