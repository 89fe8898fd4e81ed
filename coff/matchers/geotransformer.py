"""The GeoTransformer coarse-to-fine matcher (SPEC 8): superpoint patches, Geometric Transformer,
superpoint matching, Sinkhorn fine matching inside the matched patch pairs, and dense correspondences.

The stages are separate methods so that a model can act between them (CoFF fuses image features
into the normalised superpoint features before superpoint matching).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from coff.containers import Correspondences
from coff.matchers.fine_matching import LearnableSinkhorn, MutualTopKExtractor
from coff.matchers.geometric_transformer import GeometricTransformer
from coff.matchers.partition import NodePartition, point_to_node_partition
from coff.matchers.superpoint_matching import SuperpointMatching
from coff.matchers.targets import NodeCorrespondences
from coff.registry import register


@dataclass
class FineMatching:
    """The patch pairs of the node correspondences and what fine matching made of them."""

    ref_knn_points: torch.Tensor  # (P, K, 3)
    src_knn_points: torch.Tensor
    ref_knn_masks: torch.Tensor  # (P, K)
    src_knn_masks: torch.Tensor
    matching_scores: torch.Tensor  # (P, K+1, K+1) log-assignment incl. dustbins
    correspondences: Correspondences


@register("matcher", "geotransformer")
class GeoTransformerMatcher(nn.Module):
    def __init__(
        self,
        input_dim: int = 1024,
        hidden_dim: int = 256,
        output_dim: int = 256,
        num_heads: int = 4,
        blocks: tuple[str, ...] | list[str] = ("self", "cross", "self", "cross", "self", "cross"),
        sigma_d: float = 0.2,
        sigma_a: float = 15.0,
        angle_k: int = 3,
        reduction_a: str = "max",
        num_points_in_patch: int = 64,
        num_correspondences: int = 256,
        dual_normalization: bool = True,
        num_sinkhorn_iterations: int = 100,
        topk: int = 3,
        confidence_threshold: float = 0.05,
        mutual: bool = True,
        use_dustbin: bool = False,
        use_global_score: bool = False,
        center_features: bool = False,
    ):
        """``center_features``: subtract each cloud's mean transformer output before the features are
        normalised, so that no vector shared by a whole cloud can carry them (not in the official code;
        a remedy tried against the collapse of docs/results.md 3.1, measured in 3.2)."""
        super().__init__()
        self.num_points_in_patch = num_points_in_patch
        self.center_features = bool(center_features)
        self.transformer = GeometricTransformer(input_dim, hidden_dim, output_dim, num_heads, tuple(blocks),
                                                sigma_d, sigma_a, angle_k, reduction_a)
        self.sinkhorn = LearnableSinkhorn(num_sinkhorn_iterations)
        self.superpoint_matching = SuperpointMatching(num_correspondences, dual_normalization)
        self.extractor = MutualTopKExtractor(topk, confidence_threshold, mutual, use_dustbin, use_global_score)

    def partition(self, points_f: torch.Tensor, points_c: torch.Tensor) -> NodePartition:
        return point_to_node_partition(points_f, points_c, self.num_points_in_patch)

    def superpoint_features(self, ref_points_c, src_points_c, ref_feats_c, src_feats_c):
        """Transformer output (not normalised) for both clouds."""
        ref, src = self.transformer(ref_points_c, src_points_c, ref_feats_c, src_feats_c)
        if self.center_features:
            ref, src = ref - ref.mean(dim=0, keepdim=True), src - src.mean(dim=0, keepdim=True)
        return ref, src

    def match_superpoints(self, ref_feats_c, src_feats_c, ref_partition: NodePartition,
                          src_partition: NodePartition) -> NodeCorrespondences:
        return self.superpoint_matching(ref_feats_c, src_feats_c, ref_partition.node_masks, src_partition.node_masks)

    def fine_match(self, node_corr: NodeCorrespondences, ref_partition: NodePartition, src_partition: NodePartition,
                   ref_feats_f: torch.Tensor, src_feats_f: torch.Tensor) -> FineMatching:
        ref_nodes, src_nodes = node_corr.indices[:, 0], node_corr.indices[:, 1]
        ref_knn = ref_partition.knn_indices[ref_nodes]
        src_knn = src_partition.knn_indices[src_nodes]
        ref_knn_masks, src_knn_masks = ref_partition.knn_masks[ref_nodes], src_partition.knn_masks[src_nodes]
        ref_knn_feats = torch.cat([ref_feats_f, torch.zeros_like(ref_feats_f[:1])], 0)[ref_knn]  # (P, K, C)
        src_knn_feats = torch.cat([src_feats_f, torch.zeros_like(src_feats_f[:1])], 0)[src_knn]
        scores = torch.einsum("bnd,bmd->bnm", ref_knn_feats, src_knn_feats) / ref_feats_f.shape[1] ** 0.5
        log_assignment = self.sinkhorn(scores, ref_knn_masks, src_knn_masks)
        ref_knn_points = ref_partition.knn_points[ref_nodes]
        src_knn_points = src_partition.knn_points[src_nodes]
        correspondences = self.extractor(log_assignment, ref_knn_points, src_knn_points, ref_knn_masks, src_knn_masks,
                                         node_corr.scores)
        return FineMatching(ref_knn_points, src_knn_points, ref_knn_masks, src_knn_masks, log_assignment, correspondences)
