"""FPFH (Rusu et al. 2009), the classical 33-d geometric descriptor, through Open3D."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from coff.registry import register


@register("backbone", "fpfh")
class FPFHDescriptor:
    """Per-point FPFH of an (N, 3) cloud, (N, 33) float32. No downsampling here: pass a cloud already
    voxelised at about ``voxel_size``, which sets the search radii (``normal_radius_factor`` and
    ``feature_radius_factor`` times it, at most ``max_nn_normal`` / ``max_nn_feature`` neighbours).

    ``orient_normals_towards``: the point normals are flipped to face this location before FPFH,
    whose histograms depend on the normals' signs. The default, the origin, is the sensor of a
    3DMatch-style fragment (stored in its first camera's frame); it raised the share of correct
    mutual matches on the 3DMatch demo pair from 6 % to 9 % over Open3D's arbitrary signs. None keeps
    Open3D's signs.
    """

    def __init__(self, voxel_size: float = 0.025, normal_radius_factor: float = 2.0, feature_radius_factor: float = 5.0,
                 max_nn_normal: int = 30, max_nn_feature: int = 100,
                 orient_normals_towards: Sequence[float] | None = (0.0, 0.0, 0.0)):
        if voxel_size <= 0:
            raise ValueError(f"voxel_size must be positive, got {voxel_size}")
        self.voxel_size = voxel_size
        self.normal_radius = normal_radius_factor * voxel_size
        self.feature_radius = feature_radius_factor * voxel_size
        self.max_nn_normal = max_nn_normal
        self.max_nn_feature = max_nn_feature
        self.orient_normals_towards = None if orient_normals_towards is None else np.asarray(orient_normals_towards, dtype=np.float64)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        import open3d as o3d

        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"FPFH needs an (N, 3) array of points, got shape {points.shape}")
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=self.normal_radius, max_nn=self.max_nn_normal))
        if self.orient_normals_towards is not None:
            cloud.orient_normals_towards_camera_location(self.orient_normals_towards)
        features = o3d.pipelines.registration.compute_fpfh_feature(
            cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=self.feature_radius, max_nn=self.max_nn_feature))
        return np.asarray(features.data, dtype=np.float32).T.copy()
