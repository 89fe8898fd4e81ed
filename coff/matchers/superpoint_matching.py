"""Superpoint (coarse) matching: Gaussian correlation, dual normalisation, global top-k (SPEC 8.4)."""

from __future__ import annotations

import torch

from coff.matchers.partition import pairwise_sq_distance
from coff.matchers.targets import NodeCorrespondences


class SuperpointMatching:
    def __init__(self, num_correspondences: int = 256, dual_normalization: bool = True):
        self.num_correspondences = num_correspondences
        self.dual_normalization = dual_normalization

    @torch.no_grad()
    def __call__(self, ref_feats, src_feats, ref_masks, src_masks) -> NodeCorrespondences:
        ref_valid = torch.nonzero(ref_masks, as_tuple=True)[0]
        src_valid = torch.nonzero(src_masks, as_tuple=True)[0]
        # SPEC 17.2: the unit-norm formula 2 - 2 x·y is used even for fused (non-unit) rows.
        scores = torch.exp(-pairwise_sq_distance(ref_feats[ref_valid], src_feats[src_valid], normalized=True))
        if self.dual_normalization:
            scores = (scores / scores.sum(dim=1, keepdim=True)) * (scores / scores.sum(dim=0, keepdim=True))
        k = min(self.num_correspondences, scores.numel())
        top_scores, flat = scores.reshape(-1).topk(k=k, largest=True)
        ref_idx = ref_valid[torch.div(flat, scores.shape[1], rounding_mode="floor")]
        src_idx = src_valid[flat % scores.shape[1]]
        return NodeCorrespondences(torch.stack([ref_idx, src_idx], dim=1), top_scores)
