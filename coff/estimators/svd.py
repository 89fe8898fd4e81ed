"""One weighted Procrustes on all correspondences (the official evaluation's ``svd`` estimator)."""

from __future__ import annotations

import torch

from coff.containers import Correspondences, TransformEstimate
from coff.estimators.procrustes import apply_transform, degeneracy, weighted_procrustes
from coff.registry import register


@register("estimator", "svd")
class SVDEstimator:
    """``use_scores``: weight each correspondence by its score (else uniformly); ``inlier_threshold``:
    residual (m, strict ``<``) under which a correspondence counts in ``num_inliers``; ``rank_rtol``:
    relative tolerance of the degeneracy check. Degenerate input gives the identity with
    ``success=False`` instead of an exception."""

    def __init__(self, use_scores: bool = True, inlier_threshold: float = 0.1, rank_rtol: float = 1e-6):
        self.use_scores = use_scores
        self.inlier_threshold = inlier_threshold
        self.rank_rtol = rank_rtol

    @torch.no_grad()
    def __call__(self, corr: Correspondences) -> TransformEstimate:
        weights = corr.scores if self.use_scores else torch.ones_like(corr.scores)
        reason = degeneracy(corr.src_points, corr.ref_points, weights, rtol=self.rank_rtol)
        if reason:
            eye = torch.eye(4, dtype=corr.src_points.dtype, device=corr.src_points.device)
            return TransformEstimate(eye, success=False, reason=reason, num_inliers=0)
        transform = weighted_procrustes(corr.src_points, corr.ref_points, weights)
        residuals = torch.linalg.norm(corr.ref_points - apply_transform(corr.src_points, transform), dim=1)
        return TransformEstimate(transform, success=True, num_inliers=int(torch.count_nonzero(residuals < self.inlier_threshold)))
