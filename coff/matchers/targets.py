"""Ground-truth superpoint correspondences and training targets (SPEC 8.2, 8.5).

These need the ground-truth transform, so they live outside the model's forward: the training path
and the evaluation code call them; inference never does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from coff.estimators.procrustes import apply_transform
from coff.matchers.partition import NodePartition, pairwise_sq_distance


@dataclass
class NodeCorrespondences:
    """Superpoint pairs ``indices`` (C, 2) = (ref node, src node), local indices, with ``scores`` (C,)."""

    indices: torch.Tensor
    scores: torch.Tensor

    def __len__(self) -> int:
        return int(self.indices.shape[0])


def ground_truth_node_correspondences(
    ref_nodes: torch.Tensor,
    src_nodes: torch.Tensor,
    ref_partition: NodePartition,
    src_partition: NodePartition,
    transform: torch.Tensor,
    matching_radius: float = 0.05,
) -> NodeCorrespondences:
    """Node pairs whose patches overlap under ``transform`` (src -> ref), with the overlap ratio as
    score, in row-major order of (ref node, src node)."""
    src_nodes = apply_transform(src_nodes, transform)
    src_knn_points = apply_transform(src_partition.knn_points, transform)
    ref_knn_points = ref_partition.knn_points
    ref_knn_masks, src_knn_masks = ref_partition.knn_masks, src_partition.knn_masks

    # Cheap pre-filter: the patches' enclosing spheres, grown by the radius, must intersect.
    ref_radii = torch.linalg.norm(ref_knn_points - ref_nodes.unsqueeze(1), dim=-1).masked_fill(~ref_knn_masks, 0.0).max(1)[0]
    src_radii = torch.linalg.norm(src_knn_points - src_nodes.unsqueeze(1), dim=-1).masked_fill(~src_knn_masks, 0.0).max(1)[0]
    node_dists = torch.sqrt(pairwise_sq_distance(ref_nodes, src_nodes))
    candidates = torch.gt(ref_radii.unsqueeze(1) + src_radii.unsqueeze(0) + matching_radius - node_dists, 0)
    candidates &= ref_partition.node_masks.unsqueeze(1) & src_partition.node_masks.unsqueeze(0)
    ref_idx, src_idx = torch.nonzero(candidates, as_tuple=True)

    ref_masks, src_masks = ref_knn_masks[ref_idx], src_knn_masks[src_idx]
    sq = pairwise_sq_distance(ref_knn_points[ref_idx], src_knn_points[src_idx])
    sq = sq.masked_fill(~(ref_masks.unsqueeze(2) & src_masks.unsqueeze(1)), 1e12)
    close = torch.lt(sq, matching_radius**2)
    ref_overlap = torch.count_nonzero(close.sum(-1), dim=-1).float() / ref_masks.sum(-1).float()
    src_overlap = torch.count_nonzero(close.sum(-2), dim=-1).float() / src_masks.sum(-1).float()
    overlaps = (ref_overlap + src_overlap) / 2
    keep = torch.gt(overlaps, 0)
    return NodeCorrespondences(torch.stack([ref_idx[keep], src_idx[keep]], dim=1), overlaps[keep])


class SuperpointTargetSampler:
    """Training targets for fine matching: GT node pairs with overlap above ``overlap_threshold``,
    at most ``num_targets`` drawn uniformly without replacement (SPEC 8.5)."""

    def __init__(self, num_targets: int = 128, overlap_threshold: float = 0.1, seed: int | None = None):
        self.num_targets = num_targets
        self.overlap_threshold = overlap_threshold
        self.rng = np.random.default_rng(seed)

    def __call__(self, gt: NodeCorrespondences) -> NodeCorrespondences:
        keep = torch.gt(gt.scores, self.overlap_threshold)
        indices, scores = gt.indices[keep], gt.scores[keep]
        if indices.shape[0] > self.num_targets:
            chosen = torch.from_numpy(self.rng.choice(indices.shape[0], self.num_targets, replace=False)).to(indices.device)
            indices, scores = indices[chosen], scores[chosen]
        return NodeCorrespondences(indices, scores)
