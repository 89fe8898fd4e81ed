"""Predator's test-time matching (SPEC_PREDATOR 5): sample N points per cloud with probability
proportional to overlap x saliency, then match every sampled src point to the sampled ref point with
the nearest descriptor (no mutual check)."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from coff.containers import Correspondences
from coff.matchers.feature_nn import distance_scores
from coff.registry import register


@register("matcher", "predator_sampling")
class ProbabilisticSamplingMatcher:
    """``num_points`` (N, official evaluation 5000; the script's default is 1000): points drawn per
    cloud, without replacement and with probability ``score / sum(score)`` (``score`` = overlap x
    saliency, float32 as the official); a cloud with fewer than N points is drawn N times uniformly
    with replacement, as the official. ``seed``: of the draws, src first, then ref (Predator's tgt),
    with numpy's legacy generator seeded afresh per pair (the official script seeds once, at start, so
    its first pair draws exactly these).

    The correspondences carry the sampled clouds (``ref_cloud``, ``src_cloud``) so that RANSAC scores
    against all sampled ref points; ``scores`` are ``distance_scores`` of the descriptor distances.
    """

    def __init__(self, num_points: int = 5000, seed: int = 0):
        if num_points < 3:
            raise ValueError(f"num_points must be >= 3 (RANSAC needs 3 correspondences), got {num_points}")
        self.num_points, self.seed = int(num_points), int(seed)

    def sample(self, scores: torch.Tensor, rng: np.random.RandomState) -> np.ndarray:
        """Indices of the N points drawn from one cloud's (n,) scores."""
        n = int(scores.shape[0])
        if n < self.num_points:
            return rng.choice(n, self.num_points)
        probabilities = (scores / scores.sum()).detach().cpu().numpy().ravel()
        if not np.isfinite(probabilities).all():  # all-zero scores: nothing to prefer
            probabilities = None
        return rng.choice(np.arange(n), size=self.num_points, replace=False, p=probabilities)

    def sample_pair(self, ref_scores: torch.Tensor, src_scores: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """The sampled (ref, src) point indices; src is drawn first, as the official script."""
        rng = np.random.RandomState(self.seed)  # legacy generator: np.random.choice's exact draws
        src_index = self.sample(src_scores, rng)
        return self.sample(ref_scores, rng), src_index

    def match(self, ref_points: torch.Tensor, src_points: torch.Tensor, ref_feats: torch.Tensor, src_feats: torch.Tensor,
              ref_index: np.ndarray, src_index: np.ndarray) -> Correspondences:
        """Each sampled src point with the sampled ref point of the nearest descriptor."""
        device = ref_points.device
        ref_rows, src_rows = torch.from_numpy(ref_index).to(device), torch.from_numpy(src_index).to(device)
        ref_sampled = ref_feats[ref_rows].detach().cpu().double().numpy()
        src_sampled = src_feats[src_rows].detach().cpu().double().numpy()
        distances, nearest = cKDTree(ref_sampled).query(src_sampled, k=1, workers=-1)
        ref_cloud, src_cloud = ref_points[ref_rows], src_points[src_rows]
        nearest = torch.from_numpy(nearest.astype(np.int64)).to(device)
        return Correspondences(
            ref_points=ref_cloud[nearest], src_points=src_cloud,
            scores=torch.from_numpy(distance_scores(distances).astype(np.float32)).to(device),
            ref_cloud=ref_cloud, src_cloud=src_cloud,
            cloud_index=torch.stack([nearest, torch.arange(len(src_index), device=device)], dim=1),
        )

    def __call__(self, ref_points: torch.Tensor, src_points: torch.Tensor, ref_feats: torch.Tensor,
                 src_feats: torch.Tensor, ref_scores: torch.Tensor, src_scores: torch.Tensor) -> Correspondences:
        return self.match(ref_points, src_points, ref_feats, src_feats, *self.sample_pair(ref_scores, src_scores))
