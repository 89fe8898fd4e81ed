"""Nearest neighbours in descriptor space, for per-point descriptors such as FPFH."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from coff.containers import Correspondences
from coff.registry import register


def _array(values, name: str) -> np.ndarray:
    if isinstance(values, torch.Tensor):
        values = values.detach().cpu().numpy()
    values = np.asarray(values)
    if values.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array, got shape {values.shape}")
    return values


def distance_scores(distances: np.ndarray) -> np.ndarray:
    """Confidence of matches from their feature distances ``d``: ``1 / (1 + d / mean(d))``, in (0, 1],
    1 for identical features and 0.5 at the mean distance, independent of the descriptor's scale."""
    scale = float(distances.mean()) if distances.shape[0] else 0.0
    return 1.0 / (1.0 + distances / scale) if scale > 0 else np.ones_like(distances)


@register("matcher", "mutual_nn")
class MutualNearestNeighbourMatcher:
    """Match every src point to its nearest ref point in feature space (Euclidean distance, exact
    KD-tree search); ``mutual``: keep only the pairs that are also each other's nearest neighbour from
    the ref side; ``max_correspondences``: keep only that many, the most similar ones.

    ``scores``: ``distance_scores`` of the kept pairs' feature distances.
    """

    def __init__(self, mutual: bool = True, max_correspondences: int | None = None):
        self.mutual = mutual
        self.max_correspondences = max_correspondences

    def __call__(self, ref_points, src_points, ref_feats, src_feats) -> Correspondences:
        ref_points, src_points = _array(ref_points, "ref_points"), _array(src_points, "src_points")
        ref_feats, src_feats = _array(ref_feats, "ref_feats"), _array(src_feats, "src_feats")
        if ref_feats.shape[0] != ref_points.shape[0] or src_feats.shape[0] != src_points.shape[0]:
            raise ValueError(
                f"one feature row per point needed: {ref_points.shape[0]} ref points with {ref_feats.shape[0]} features, "
                f"{src_points.shape[0]} src points with {src_feats.shape[0]} features")
        if ref_feats.shape[1] != src_feats.shape[1]:
            raise ValueError(f"ref and src features differ in width: {ref_feats.shape[1]} vs {src_feats.shape[1]}")

        src_index = np.arange(src_points.shape[0])
        ref_index = np.zeros(0, dtype=np.int64)
        distances = np.zeros(0)
        if ref_points.shape[0] and src_points.shape[0]:
            distances, ref_index = cKDTree(ref_feats).query(src_feats, k=1, workers=-1)
            if self.mutual:
                _, back = cKDTree(src_feats).query(ref_feats, k=1, workers=-1)
                keep = back[ref_index] == src_index
                src_index, ref_index, distances = src_index[keep], ref_index[keep], distances[keep]
        else:
            src_index = src_index[:0]
        if self.max_correspondences is not None and distances.shape[0] > self.max_correspondences:
            best = np.argsort(distances, kind="stable")[: self.max_correspondences]
            src_index, ref_index, distances = src_index[best], ref_index[best], distances[best]

        scores = distance_scores(distances)
        return Correspondences(
            ref_points=torch.from_numpy(np.ascontiguousarray(ref_points[ref_index], dtype=np.float32)),
            src_points=torch.from_numpy(np.ascontiguousarray(src_points[src_index], dtype=np.float32)),
            scores=torch.from_numpy(scores.astype(np.float32)),
        )
