"""The planar ("ambiguous geometry") score of a pair (SPEC 13): how much of the overlap one plane explains."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def overlap_region(ref_points: np.ndarray, src_points: np.ndarray, transform: np.ndarray, radius: float = 0.1) -> np.ndarray:
    """The ref points matched by GT-aligned src points within ``radius`` (nearest ref point per src
    point; duplicates kept, as the official scripts do)."""
    aligned = np.asarray(src_points, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]
    ref = np.asarray(ref_points, dtype=np.float64)
    distances, index = cKDTree(ref).query(aligned, distance_upper_bound=radius)
    return ref[index[np.isfinite(distances)]]


def plane_inlier_ratio(points: np.ndarray, threshold: float = 0.1, iterations: int = 1000, seed: int = 0) -> float:
    """Fraction of ``points`` within ``threshold`` of the best plane of a seeded RANSAC over random
    3-point samples (the official scripts use pyransac3d's unseeded ``Plane().fit``, 1000 iterations,
    inliers with distance <= threshold)."""
    n = len(points)
    if n < 3:
        return 0.0
    rng = np.random.default_rng(seed)
    samples = points[rng.integers(0, n, size=(iterations, 3))]  # (I, 3, 3)
    normals = np.cross(samples[:, 1] - samples[:, 0], samples[:, 2] - samples[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    usable = norms > 1e-12
    if not usable.any():
        return 0.0
    normals = normals[usable] / norms[usable, None]
    offsets = -np.einsum("ij,ij->i", normals, samples[usable, 0])
    best = 0
    for start in range(0, len(normals), 64):  # bounded (64, N) distance blocks
        distances = np.abs(points @ normals[start:start + 64].T + offsets[start:start + 64])
        best = max(best, int((distances <= threshold).sum(axis=0).max()))
    return best / n


def planar_score(ref_points: np.ndarray, src_points: np.ndarray, transform: np.ndarray, *, overlap_radius: float = 0.1,
                 plane_threshold: float = 0.1, iterations: int = 1000, seed: int = 0) -> float:
    """``r`` of SPEC 13: the plane-inlier ratio of the pair's overlap region (0 with no overlap). A pair
    belongs to a planar subset when ``r >= 0.7`` (0.8 for IndoorLRS)."""
    region = overlap_region(ref_points, src_points, transform, overlap_radius)
    return plane_inlier_ratio(region, plane_threshold, iterations, seed)
