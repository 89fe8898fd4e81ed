"""Point-to-node partition: the patch of fine (level-1) points around each superpoint (SPEC 8.1)."""

from __future__ import annotations

from dataclasses import dataclass

import torch


def pairwise_sq_distance(x: torch.Tensor, y: torch.Tensor, normalized: bool = False,
                         min_value: float = 0.0) -> torch.Tensor:
    """Squared distances in the matmul form ``|x|² - 2 x·y + |y|²`` clamped at ``min_value`` (or
    ``2 - 2 x·y`` for unit vectors). The official codes decide assignments and patch order on exactly
    these float32 values, which differ in the last bits from ``|x - y|²`` (fixture README, item 8).
    GeoTransformer clamps at 0, Predator at 1e-12 (SPEC_PREDATOR 9); the sums come out the same in
    either code's operation order."""
    xy = torch.matmul(x, y.transpose(-1, -2))
    if normalized:
        sq = 2.0 - 2.0 * xy
    else:
        x2 = torch.sum(x**2, dim=-1).unsqueeze(-1)
        y2 = torch.sum(y**2, dim=-1).unsqueeze(-2)
        sq = x2 - 2 * xy + y2
    return sq.clamp(min=min_value)


@dataclass
class NodePartition:
    """Per cloud: ``point_to_node`` (N,), ``node_masks`` (M,) — node has >= 1 point,
    ``knn_indices`` (M, K) local point indices nearest first, padded with N, ``knn_masks`` (M, K),
    ``knn_points`` (M, K, 3) with padding rows at the origin."""

    point_to_node: torch.Tensor
    node_masks: torch.Tensor
    knn_indices: torch.Tensor
    knn_masks: torch.Tensor
    knn_points: torch.Tensor


def point_to_node_partition(points: torch.Tensor, nodes: torch.Tensor, points_per_node: int) -> NodePartition:
    """Assign each point to its nearest node (first on ties) and keep each node's ``points_per_node``
    nearest assigned points."""
    num_points = points.shape[0]
    if num_points < points_per_node:
        raise ValueError(
            f"a cloud has {num_points} level-1 points but a superpoint patch takes {points_per_node}; "
            f"the cloud is too small (or too sparse) for this model"
        )
    sq = pairwise_sq_distance(nodes, points)  # (M, N)
    point_to_node = sq.min(dim=0)[1]
    node_masks = torch.zeros(nodes.shape[0], dtype=torch.bool, device=points.device)
    node_masks[point_to_node] = True
    member = torch.zeros_like(sq, dtype=torch.bool)
    member[point_to_node, torch.arange(num_points, device=points.device)] = True
    sq = sq.masked_fill(~member, 1e12)
    knn_indices = sq.topk(k=points_per_node, dim=1, largest=False)[1]
    knn_masks = torch.eq(point_to_node[knn_indices], torch.arange(nodes.shape[0], device=points.device).unsqueeze(1))
    knn_indices = knn_indices.masked_fill(~knn_masks, num_points)
    padded = torch.cat([points, torch.zeros_like(points[:1])], dim=0)
    return NodePartition(point_to_node, node_masks, knn_indices, knn_masks, padded[knn_indices])
