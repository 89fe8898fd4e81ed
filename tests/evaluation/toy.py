"""A toy benchmark in OFF's 3DMatch layout: the real redkitchen fragment 0 (5 cm voxels) and two
rigidly moved copies as fragments 1 and 2, with the moves as gt.log and the real gt.info matrices of
the pairs (0, 1) and (0, 2). Pair (0, 1) is consecutive, so only (0, 2) counts for registration recall."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from coff.data.benchmark import LogEntry, read_gt_info, write_gt_info, write_gt_log
from coff.data.io import read_points, voxel_downsample

SCENE = "7-scenes-redkitchen"
VOXEL = 0.05


def move(rotvec, translation) -> np.ndarray:
    transform = np.eye(4)
    transform[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    transform[:3, 3] = translation
    return transform


TRANSFORMS = {1: move([0.1, 0.4, -0.2], [0.3, -0.1, 0.2]), 2: move([-0.5, 0.2, 0.3], [-0.4, 0.2, 0.1])}


def make_toy_benchmark(root: Path, shared_path) -> Path:
    """Write the toy dataset under ``root``; returns ``root``."""
    source = shared_path("data", "redkitchen_fragments")
    points = voxel_downsample(read_points(source / "fragments" / "cloud_bin_0.npz"), VOXEL).astype(np.float64)
    data = root / "data" / "test" / SCENE
    data.mkdir(parents=True)
    np.savez(data / "cloud_bin_0.npz", xyz=points.astype(np.float32))
    for k, transform in TRANSFORMS.items():  # src = T^-1 ref, so that T maps src into ref
        inverse = np.linalg.inv(transform)
        np.savez(data / f"cloud_bin_{k}.npz", xyz=(points @ inverse[:3, :3].T + inverse[:3, 3]).astype(np.float32))
    bench = root / "metadata" / "benchmarks" / "3DMatch" / SCENE
    bench.mkdir(parents=True)
    write_gt_log(bench / "gt.log", [LogEntry(0, k, 60, t) for k, t in TRANSFORMS.items()])
    infos = {(e.i, e.j): e for e in read_gt_info(source / "benchmarks" / "3DMatch" / "gt.info")}
    write_gt_info(bench / "gt.info", [infos[(0, 1)], infos[(0, 2)]])
    return root


def toy_dataset(root: Path):
    from coff.registry import build

    return build("dataset", {"name": "threedmatch", "root": str(root), "source": "gt_log", "pixel_features": False,
                             "views": False})


def classical_pipeline():
    from coff.models.classical import FeatureMatchingPipeline

    return FeatureMatchingPipeline(voxel_size=VOXEL)
