"""IndoorLRS in OFF's layout (SPEC 2.2)::

    <root>/metadata/IndoorLRS.pkl, IndoorLRS_planar.pkl       # pcd paths test/<scene>/mesh_<k>.ply (-> .npz)
    <root>/metadata/benchmarks/<benchmark>/<scene>/gt.log     # no gt.info
    <root>/data/test/<scene>/mesh_<k>.npz                     # xyz, rgb, img_feats, idx_img_feats_valid
    <root>/image/camera-intrinsics.txt                        # one 3x3 K (640x480) for all scenes
    <root>/image/<scene>/rgb/*, <root>/image/<scene>/depth/*  # only the 3 selected frames per fragment
    <root>/image/pose_<scene>.log                             # 5 lines per selected image: header + 4x4 cam->world
    <root>/image/pose_slac_<scene>.log                        # 5 lines per fragment: header + 4x4 fragment->world

Fragment k's views are images 3k, 3k+1, 3k+2 of the rgb/ and depth/ folders sorted by the first
integer in the file name, in the order [first, middle, last] (not 3DMatch's), with poses from blocks
3k..3k+2 of ``pose_<scene>.log``. The fragment is NOT in its first camera's frame: it sits in the
world by block k of ``pose_slac_<scene>.log``.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from coff.data.cameras import Camera, CameraError, FragmentViews, load_matrix
from coff.data.datasets.threedmatch import BenchmarkPairDataset
from coff.registry import register

IMAGE_SIZE = (640, 480)  # (width, height) of IndoorLRS colour and depth


def read_pose_blocks(path: Path) -> list[np.ndarray]:
    """The 4x4 matrices of a trajectory log: blocks of 5 non-empty lines, the first (header) skipped."""
    if not path.is_file():
        raise CameraError(f"{path}: pose file not found")
    lines = [(no, line.split()) for no, line in enumerate(path.read_text().splitlines(), 1) if line.strip()]
    if len(lines) % 5:
        raise CameraError(f"{path}: {len(lines)} non-empty lines is not a multiple of 5 (a header and a 4x4 pose per block)")
    blocks = []
    for b in range(0, len(lines), 5):
        rows = lines[b + 1:b + 5]
        if any(len(fields) != 4 for _, fields in rows):
            raise CameraError(f"{path}:{rows[0][0]}: block {b // 5} needs a 4x4 pose, got rows of "
                              f"{[len(f) for _, f in rows]} values")
        try:
            blocks.append(np.array([[float(v) for v in fields] for _, fields in rows]))
        except ValueError:
            raise CameraError(f"{path}:{rows[0][0]}: pose rows of block {b // 5} are not numeric") from None
    return blocks


def sorted_images(folder: Path) -> list[Path]:
    """The files of ``folder`` sorted by the first integer in their names (OFF's order)."""
    if not folder.is_dir():
        raise CameraError(f"{folder}: image folder not found")
    files = [p for p in folder.iterdir() if p.is_file()]
    unnumbered = [p.name for p in files if not re.search(r"\d+", p.name)]
    if unnumbered:
        raise CameraError(f"{folder}: file names without a frame number: {unnumbered[:5]}")
    return sorted(files, key=lambda p: int(re.findall(r"\d+", p.name)[0]))


@register("dataset", "indoorlrs")
class IndoorLRSDataset(BenchmarkPairDataset):
    """IndoorLRS and IndoorLRS_planar (SPEC 2.2); views [first, middle, last], fragment frame from
    ``pose_slac`` (``num_images`` is always 3: the image folders hold 3 frames per fragment)."""

    DEFAULT_BENCHMARK = "IndoorLRS"
    FRAGMENT_NAME = "mesh_{}.ply"
    NUM_IMAGES = (3,)

    def _scene_files(self, scene: str) -> dict:
        if scene not in self._scene_cache:
            self._scene_cache[scene] = {
                "rgb": sorted_images(self.image_dir / scene / "rgb"),
                "depth": sorted_images(self.image_dir / scene / "depth"),
                "poses": read_pose_blocks(self.image_dir / f"pose_{scene}.log"),
                "fragments": read_pose_blocks(self.image_dir / f"pose_slac_{scene}.log"),
            }
        return self._scene_cache[scene]

    def _build_views(self, entry: dict, which: str, path: Path) -> FragmentViews:
        scene = entry["scene_name"]
        k = int(entry["frag_id0" if which == "ref" else "frag_id1"])
        files = self._scene_files(scene)
        wanted = range(3 * k, 3 * k + 3)
        for kind, folder in (("rgb", self.image_dir / scene / "rgb"), ("depth", self.image_dir / scene / "depth"),
                             ("poses", self.image_dir / f"pose_{scene}.log")):
            if len(files[kind]) < wanted.stop:
                unit = "pose blocks" if kind == "poses" else "images"
                raise CameraError(f"{folder}: holds {len(files[kind])} {unit}; fragment {k} needs "
                                  f"{unit} {wanted.start}..{wanted.stop - 1} (3 per fragment)")
        if len(files["fragments"]) <= k:
            raise CameraError(f"{self.image_dir / f'pose_slac_{scene}.log'}: holds {len(files['fragments'])} fragment "
                              f"poses; fragment {k} needs block {k}")
        intrinsics = self.image_dir / "camera-intrinsics.txt"
        k_matrix = load_matrix(intrinsics, (3, 3))  # one K for all scenes
        cameras = []
        for i in wanted:
            color, depth = files["rgb"][i], files["depth"][i]
            frame = int(re.findall(r"\d+", color.name)[0])
            try:
                cameras.append(Camera(k_matrix, files["poses"][i], *IMAGE_SIZE, color, depth, frame))
            except CameraError as exc:
                raise CameraError(f"{intrinsics} / {self.image_dir / f'pose_{scene}.log'} block {i}: {exc}") from None
        return FragmentViews(cameras, files["fragments"][k], first_view_is_fragment_frame=False,
                             frame_ids=[c.frame_id for c in cameras])
