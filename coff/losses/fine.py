"""L_fine: the negative log-likelihood of the ground-truth point matches on the Sinkhorn
log-assignment of each superpoint patch pair (SPEC 9.4, ``point_nll``)."""

from __future__ import annotations

import torch
from torch import nn

from coff.estimators.procrustes import apply_transform
from coff.matchers.partition import pairwise_sq_distance
from coff.registry import register


def point_match_labels(ref_knn_points: torch.Tensor, src_knn_points: torch.Tensor, ref_knn_masks: torch.Tensor,
                       src_knn_masks: torch.Tensor, transform: torch.Tensor, positive_radius: float = 0.05) -> torch.Tensor:
    """Boolean labels (P, K+1, L+1) of the augmented assignment: ``G_jl`` = valid points closer than
    ``positive_radius`` once the src patch is moved by the GT ``transform``; a valid row (column)
    without a match is labelled in the dustbin column (row); the dustbin-dustbin entry never is."""
    src_knn_points = apply_transform(src_knn_points, transform.to(src_knn_points))
    dists = pairwise_sq_distance(ref_knn_points, src_knn_points)  # OFF's matmul form, clamped at 0
    valid = ref_knn_masks.unsqueeze(2) & src_knn_masks.unsqueeze(1)
    gt_corr_map = torch.lt(dists, positive_radius**2) & valid
    slack_rows = torch.eq(gt_corr_map.sum(2), 0) & ref_knn_masks
    slack_cols = torch.eq(gt_corr_map.sum(1), 0) & src_knn_masks
    p, k, l = gt_corr_map.shape
    labels = torch.zeros((p, k + 1, l + 1), dtype=torch.bool, device=gt_corr_map.device)
    labels[:, :-1, :-1] = gt_corr_map
    labels[:, :-1, -1] = slack_rows
    labels[:, -1, :-1] = slack_cols
    return labels


def point_nll_loss(matching_scores: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """``-mean(A[labels])``: ONE mean over the labelled entries of all patch pairs pooled (SPEC 17.16;
    the paper averages per-pair sums). No labelled entry at all (no patch pair, where OFF gives NaN):
    an exact 0 still attached to the graph, so every gradient it sends is 0."""
    if matching_scores.shape != labels.shape:
        raise ValueError(f"matching scores {tuple(matching_scores.shape)} and labels {tuple(labels.shape)} differ in shape")
    if not bool(labels.any()):
        return matching_scores.sum() * 0.0
    return -matching_scores[labels].mean()


@register("loss", "point_nll")
class PointNLLLoss(nn.Module):
    """L_fine (SPEC 9.4) on a model output's patch pairs (in training the GT node targets passed to
    ``run(node_targets=...)``) with the GT transform of ``coff.losses.training_targets``."""

    def __init__(self, positive_radius: float = 0.05):
        super().__init__()
        self.positive_radius = float(positive_radius)

    def forward(self, output, targets) -> torch.Tensor:
        labels = point_match_labels(output.ref_node_corr_knn_points, output.src_node_corr_knn_points,
                                    output.ref_node_corr_knn_masks, output.src_node_corr_knn_masks,
                                    targets.transform, self.positive_radius)
        return point_nll_loss(output.matching_scores, labels)
