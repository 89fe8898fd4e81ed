"""ScanNet++ (iPhone RGB-D) in OFF's layout (SPEC 2.3)::

    <root>/metadata/ScanNetpp_test.pkl, ScanNetpp_test_planar.pkl   # pcd0 = cloud_bin_j (ref, larger id)
    <root>/metadata/benchmarks/<benchmark>/<scene>/gt.log           # block "i j 50" maps i into j
    <root>/data/test/<scene>/cloud_bin_<k>.npz                      # xyz, rgb, img_feats, idx_img_feats_valid
    <root>/data/test/<scene>/cloud_bin_<k>.pose.txt                 # line 1: "<scene> <scene> <sid> <eid>"
    <root>/image/<scene>/rgb/frame_XXXXXX.jpg                       # 1920x1440 colour (.png tried first)
    <root>/image/<scene>/depth/frame_XXXXXX.png                     # 256x192 16-bit millimetres
    <root>/image/<scene>/pose_intrinsic_imu.json                    # {frame: {"pose": 4x4 cam->world,
                                                                    #  "intrinsic": 3x3 at 1920x1440}, ...}

Views [first, last, middle] = frames sid, eid, (sid+eid)//2; the JSON's frames are taken in file
order and indexed by the integer frame id (as OFF). The fragment is in the first view's camera frame.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from coff.cross_modal.pixel_features import official_frame_ids, read_info_file
from coff.data.cameras import Camera, CameraError, FragmentViews
from coff.data.datasets.threedmatch import BenchmarkPairDataset
from coff.data.io import PointCloudError
from coff.data.subset import EVERY_PAIR
from coff.registry import register

COLOR_SIZE = (1920, 1440)  # (width, height)
DEPTH_SIZE = (256, 192)


def read_pose_intrinsic_json(path: Path) -> list[tuple[str, object, object]]:
    """(frame key, pose, intrinsic) of every frame of a ``pose_intrinsic_imu.json``, in file order."""
    if not path.is_file():
        raise CameraError(f"{path}: camera file not found")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise CameraError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise CameraError(f"{path}: expected an object {{frame: {{'pose': ..., 'intrinsic': ...}}}}, got a "
                          f"{type(data).__name__}")
    frames = []
    for key, value in data.items():
        if not isinstance(value, dict) or "pose" not in value or "intrinsic" not in value:
            raise CameraError(f"{path}: frame {key!r} needs 'pose' and 'intrinsic'")
        frames.append((key, value["pose"], value["intrinsic"]))
    return frames


@register("dataset", "scannetpp")
class ScanNetppDataset(BenchmarkPairDataset):
    """ScanNetpp_test and ScanNetpp_test_planar (SPEC 2.3). Above ``point_limit`` (30 000 at test,
    SPEC 17.25) a fragment is first restricted to its points with a pixel feature
    (``idx_img_feats_valid``), then cropped; ``crop_bug: true`` reproduces OFF's misaligned features
    (the full-length ``img_feats`` indexed with the subset's indices, SPEC 3.1). Fragments without
    ``idx_img_feats_valid`` are cropped over all points."""

    DEFAULT_BENCHMARK = "ScanNetpp_test"
    FRAGMENT_NAME = "cloud_bin_{}.npz"
    GT_LOG_REF_FIRST = False  # a gt.log block "i j" maps i into j: j is the ref (SPEC 1)

    def __init__(self, root: str, benchmark: str | None = None, source: str = "auto", metadata: str | None = None,
                 split: str = "test", point_limit: int | None = 30000, pixel_features: bool = True, views: bool = True,
                 num_images: int = 3, check_depth: bool = True, augment: bool = False, aug_rotation: str = "euler_zyx",
                 aug_rotation_factor: float = 1.0, aug_noise: str = "uniform", aug_noise_scale: float = 0.005,
                 aug_scale: Sequence[float] | None = None, seed: int = 7351, crop_bug: bool = False,
                 subset: Mapping[str, Any] | None = EVERY_PAIR):
        self.crop_bug = bool(crop_bug)
        super().__init__(root, benchmark, source, metadata, split, point_limit, pixel_features, views, num_images,
                         check_depth, augment, aug_rotation, aug_rotation_factor, aug_noise, aug_noise_scale,
                         aug_scale, seed, subset)

    def _crop(self, path: Path, xyz: np.ndarray, feats: np.ndarray | None, valid: np.ndarray | None,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | None]:
        limit = self.transforms.point_limit
        if limit is None or xyz.shape[0] <= limit or valid is None:
            return self.transforms.crop(xyz, feats, rng)
        if valid.size and (valid.min() < 0 or valid.max() >= xyz.shape[0]):
            raise PointCloudError(f"{path}: idx_img_feats_valid holds indices outside [0, {xyz.shape[0]})")
        index = rng.permutation(valid.size)[:limit]
        points = xyz[valid][index]
        if feats is None:
            return points, None
        return points, feats[index] if self.crop_bug else feats[valid][index]

    def _scene_frames(self, scene: str) -> dict:
        if scene not in self._scene_cache:
            path = self.image_dir / scene / "pose_intrinsic_imu.json"
            self._scene_cache[scene] = {"path": path, "frames": read_pose_intrinsic_json(path)}
        return self._scene_cache[scene]

    def _build_views(self, entry: dict, which: str, path: Path) -> FragmentViews:
        pose_file = path.with_suffix(".pose.txt")
        if not pose_file.is_file():
            raise CameraError(f"{pose_file}: fragment pose file not found (line 1: '<scene> <scene> <sid> <eid>')")
        _, _, first, last = read_info_file(pose_file)
        scene = entry["scene_name"]
        cameras_file = self._scene_frames(scene)
        frames = cameras_file["frames"]
        scene_dir = self.image_dir / scene
        frame_ids = official_frame_ids(first, last, self.num_images)
        # .png first, else .jpg, decided from the first view for all (OFF)
        color_ext = ".png" if (scene_dir / "rgb" / f"frame_{frame_ids[0]:06d}.png").is_file() else ".jpg"
        cameras = []
        for fid in frame_ids:
            if not 0 <= fid < len(frames):
                raise CameraError(f"{cameras_file['path']}: holds {len(frames)} frames; frame {fid} (from {pose_file}) "
                                  f"is not among them")
            key, pose, intrinsic = frames[fid]
            try:
                cameras.append(Camera(intrinsic, pose, *COLOR_SIZE, scene_dir / "rgb" / f"frame_{fid:06d}{color_ext}",
                                      scene_dir / "depth" / f"frame_{fid:06d}.png", fid, depth_size=DEPTH_SIZE))
            except CameraError as exc:
                raise CameraError(f"{cameras_file['path']}: frame {key!r}: {exc}") from None
        return FragmentViews(cameras, frame_ids=frame_ids)
