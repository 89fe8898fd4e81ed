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

    ``orient_normals_towards``: FPFH histograms depend on the normals' signs. None (default): Open3D's
    own signs, as the usual FPFH + RANSAC baseline runs it; they depend on the neighbourhoods only, so
    a moved copy of a cloud gets the same descriptors (coff.register's local frame relies on that).
    ``"centroid"``: flip them to face the cloud's centroid (also unchanged by any rigid motion); a
    fixed ``[x, y, z]``: to face that location, e.g. the sensor of a fragment stored in its camera's
    frame (the previous default, the origin: 93.2 % RR on the real redkitchen 3DMatch pairs against
    82.5 % with Open3D's signs, but the descriptors then depend on where the cloud is, so a pair
    moved by 100 m failed). The default was chosen on the synthetic val pairs, where FPFH + RANSAC
    registered 3 of every 3rd pair (83) with Open3D's signs and 1 with the centroid (docs/results.md 5).
    """

    def __init__(self, voxel_size: float = 0.025, normal_radius_factor: float = 2.0, feature_radius_factor: float = 5.0,
                 max_nn_normal: int = 30, max_nn_feature: int = 100,
                 orient_normals_towards: str | Sequence[float] | None = None):
        if voxel_size <= 0:
            raise ValueError(f"voxel_size must be positive, got {voxel_size}")
        self.voxel_size = voxel_size
        self.normal_radius = normal_radius_factor * voxel_size
        self.feature_radius = feature_radius_factor * voxel_size
        self.max_nn_normal = max_nn_normal
        self.max_nn_feature = max_nn_feature
        if isinstance(orient_normals_towards, str) and orient_normals_towards != "centroid":
            raise ValueError(f"orient_normals_towards must be 'centroid', [x, y, z] or null, got {orient_normals_towards!r}")
        self.orient_normals_towards = (orient_normals_towards if orient_normals_towards in (None, "centroid")
                                       else np.asarray(orient_normals_towards, dtype=np.float64))

    def __call__(self, points: np.ndarray, input_origin: np.ndarray | None = None) -> np.ndarray:
        """``input_origin``: where the input frame's origin is in ``points``' coordinates (a fixed
        ``orient_normals_towards`` location is in the input frame; default: these coordinates are it)."""
        import open3d as o3d

        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"FPFH needs an (N, 3) array of points, got shape {points.shape}")
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=self.normal_radius, max_nn=self.max_nn_normal))
        if isinstance(self.orient_normals_towards, str):
            cloud.orient_normals_towards_camera_location(points.mean(axis=0))
        elif self.orient_normals_towards is not None:
            offset = 0.0 if input_origin is None else np.asarray(input_origin, dtype=np.float64)
            cloud.orient_normals_towards_camera_location(self.orient_normals_towards + offset)
        features = o3d.pipelines.registration.compute_fpfh_feature(
            cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=self.feature_radius, max_nn=self.max_nn_feature))
        return np.asarray(features.data, dtype=np.float32).T.copy()
