"""Local-to-global registration (SPEC 8.7): one weighted-Procrustes hypothesis per superpoint patch,
the one with the most global inliers, then iterative re-weighted refinement."""

from __future__ import annotations

import torch

from coff.containers import Correspondences, TransformEstimate
from coff.estimators.procrustes import apply_transform, degeneracy, weighted_procrustes
from coff.registry import register


@register("estimator", "lgr")
class LocalGlobalRegistration:
    """``acceptance_radius``: inlier residual (strict ``<``, not squared — SPEC 17.17), counted over
    *all* correspondences; ``correspondence_threshold``: fewest correspondences a patch needs to give a
    hypothesis; ``num_refinement_steps``: Procrustes solves in the refinement (5 officially);
    ``correspondence_limit``: verify and refine on only the most confident correspondences (None: all);
    ``min_inliers``: fewer inliers under the final transform than this marks the result failed;
    ``min_inlier_ratio``: so does a smaller fraction of the correspondences agreeing with it (the
    success rule calibrated per model family in docs/results.md 5)."""

    def __init__(self, acceptance_radius: float = 0.1, correspondence_threshold: int = 3,
                 num_refinement_steps: int = 5, correspondence_limit: int | None = None, min_inliers: int = 3,
                 min_inlier_ratio: float = 0.0):
        if num_refinement_steps < 1:
            raise ValueError(f"num_refinement_steps must be >= 1, got {num_refinement_steps}")
        self.acceptance_radius = acceptance_radius
        self.correspondence_threshold = correspondence_threshold
        self.num_refinement_steps = num_refinement_steps
        self.correspondence_limit = correspondence_limit
        self.min_inliers = min_inliers
        self.min_inlier_ratio = min_inlier_ratio

    @property
    def inlier_threshold(self) -> float:
        return self.acceptance_radius

    def _inliers(self, corr: Correspondences, transform: torch.Tensor) -> torch.Tensor:
        residuals = torch.linalg.norm(corr.ref_points - apply_transform(corr.src_points, transform), dim=1)
        return torch.lt(residuals, self.acceptance_radius)

    def _inlier_weights(self, corr: Correspondences, transform: torch.Tensor) -> torch.Tensor:
        return corr.scores * self._inliers(corr, transform).float()

    def _patch_hypotheses(self, corr: Correspondences) -> torch.Tensor | None:
        """(B, 4, 4) transforms of the patches with enough correspondences, or None."""
        patch = corr.patch_index
        starts = torch.cat([patch.new_zeros(1), torch.nonzero(patch[1:] != patch[:-1], as_tuple=True)[0] + 1])
        ends = torch.cat([starts[1:], patch.new_tensor([patch.shape[0]])])
        sizes = ends - starts
        keep = sizes >= self.correspondence_threshold
        if not bool(keep.any()):
            return None
        starts, sizes = starts[keep], sizes[keep]
        # Pad every kept patch to the longest one with zero-weight rows and solve them as one batch.
        longest = int(sizes.max())
        offsets = torch.arange(longest, device=patch.device)
        rows = starts.unsqueeze(1) + offsets
        valid = offsets < sizes.unsqueeze(1)
        rows = torch.where(valid, rows, torch.zeros_like(rows))
        src = torch.where(valid.unsqueeze(2), corr.src_points[rows], 0.0)
        ref = torch.where(valid.unsqueeze(2), corr.ref_points[rows], 0.0)
        return weighted_procrustes(src, ref, torch.where(valid, corr.scores[rows], 0.0))

    @torch.no_grad()
    def __call__(self, corr: Correspondences) -> TransformEstimate:
        if corr.patch_index is None:
            raise ValueError(
                "the 'lgr' estimator needs correspondences grouped by superpoint patch (from the "
                "'geotransformer' matcher); use estimator=svd or estimator=ransac for other matchers"
            )
        eye = torch.eye(4, dtype=corr.ref_points.dtype, device=corr.ref_points.device)
        if len(corr) < 3:
            return TransformEstimate(eye, success=False, reason=f"only {len(corr)} correspondences (need >= 3)", num_inliers=0)

        hypotheses = self._patch_hypotheses(corr)
        verify = corr
        if self.correspondence_limit is not None and len(corr) > self.correspondence_limit:
            scores, chosen = corr.scores.topk(k=self.correspondence_limit, largest=True)
            verify = Correspondences(corr.ref_points[chosen], corr.src_points[chosen], scores)
        if hypotheses is None:
            # no patch qualifies: start from all correspondences
            weights = self._inlier_weights(verify, weighted_procrustes(verify.src_points, verify.ref_points, verify.scores))
        else:
            aligned = apply_transform(verify.src_points.unsqueeze(0), hypotheses)
            inliers = torch.lt(torch.linalg.norm(verify.ref_points.unsqueeze(0) - aligned, dim=2), self.acceptance_radius)
            best = inliers.sum(dim=1).argmax()  # first on ties
            weights = verify.scores * inliers[best].float()

        transform = weighted_procrustes(verify.src_points, verify.ref_points, weights)
        for _ in range(self.num_refinement_steps - 1):
            transform = weighted_procrustes(verify.src_points, verify.ref_points, self._inlier_weights(verify, transform))

        inliers = self._inliers(verify, transform)
        num_inliers = int(torch.count_nonzero(inliers))
        if num_inliers < self.min_inliers:
            reason = f"only {num_inliers} correspondences agree with the estimate (need >= {self.min_inliers})"
        elif num_inliers < self.min_inlier_ratio * len(verify):
            reason = (f"only {num_inliers} of {len(verify)} correspondences ({num_inliers / len(verify):.1%}) agree with "
                      f"the estimate (need >= {self.min_inlier_ratio:.1%})")
        else:
            reason = degeneracy(verify.src_points[inliers], verify.ref_points[inliers])
        return TransformEstimate(transform, success=not reason, reason=reason, num_inliers=num_inliers)
