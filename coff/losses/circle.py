"""Overlap-aware circle losses (SPEC 9.1-9.3): the generic weighted circle loss, the superpoint loss
``weighted_circle`` (L_coarse) and the patch image-feature loss ``patch_circle`` (L_img).

Empty sets: OFF takes the mean over the valid rows and over the valid columns unguarded, which is
NaN when there are none (e.g. a handful of patch pairs without a positive). Here a term over an
empty set is left out (``L`` = the other term alone) and, when both are empty, the loss is an exact
0 that is still attached to the graph: ``backward`` works and every gradient it sends is 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from coff.matchers.partition import pairwise_sq_distance
from coff.matchers.targets import NodeCorrespondences
from coff.registry import register


@dataclass(frozen=True)
class CircleSettings:
    """The circle-loss constants of SPEC 9.1 (OFF ``coarse_loss.*``; L_img reuses them)."""

    positive_margin: float = 0.1
    negative_margin: float = 1.4
    positive_optimal: float = 0.1
    negative_optimal: float = 1.4
    log_scale: float = 24.0
    positive_overlap: float = 0.1  # O > this is a positive pair (9.2)


def weighted_circle_loss(feat_dists: torch.Tensor, pos_masks: torch.Tensor, neg_masks: torch.Tensor,
                         pos_scales: torch.Tensor | None = None, settings: CircleSettings = CircleSettings()) -> torch.Tensor:
    """SPEC 9.1 on a (n, m) feature-distance matrix with boolean positive/negative masks and optional
    positive scales. The weights are detached; entries that are neither positive nor negative keep
    weight 0, so each still adds ``exp(0) = 1`` inside its row's and column's logsumexp (as OFF)."""
    s = settings
    row_masks = (torch.gt(pos_masks.sum(-1), 0) & torch.gt(neg_masks.sum(-1), 0)).detach()
    col_masks = (torch.gt(pos_masks.sum(-2), 0) & torch.gt(neg_masks.sum(-2), 0)).detach()

    # same operation order as OFF, for bit parity in float32
    pos_weights = feat_dists - 1e5 * (~pos_masks).float()
    pos_weights = torch.maximum(torch.zeros_like(pos_weights), pos_weights - s.positive_optimal)
    if pos_scales is not None:
        pos_weights = pos_weights * pos_scales
    pos_weights = pos_weights.detach()
    neg_weights = s.negative_optimal - feat_dists - 1e5 * (~neg_masks).float()
    neg_weights = torch.maximum(torch.zeros_like(neg_weights), neg_weights).detach()

    pos_logits = s.log_scale * (feat_dists - s.positive_margin) * pos_weights
    neg_logits = s.log_scale * (s.negative_margin - feat_dists) * neg_weights
    loss_row = F.softplus(torch.logsumexp(pos_logits, dim=-1) + torch.logsumexp(neg_logits, dim=-1)) / s.log_scale
    loss_col = F.softplus(torch.logsumexp(pos_logits, dim=-2) + torch.logsumexp(neg_logits, dim=-2)) / s.log_scale

    terms = [loss[mask].mean() for loss, mask in ((loss_row, row_masks), (loss_col, col_masks)) if bool(mask.any())]
    if not terms:
        return feat_dists.sum() * 0.0
    return sum(terms) / len(terms)


def correspondence_circle_loss(src_points: torch.Tensor, ref_points: torch.Tensor, src_feats: torch.Tensor,
                               ref_feats: torch.Tensor, positive_radius: float, safe_radius: float,
                               settings: CircleSettings) -> tuple[torch.Tensor, torch.Tensor]:
    """The circle loss over K sampled correspondences (row i = src i, column j = ref j, src already in
    ref's frame; SPEC_PREDATOR 4.3): positives closer than ``positive_radius``, negatives farther than
    ``safe_radius``. Also the feature recall (detached): the fraction of rows with a positive whose
    most similar column is a positive."""
    coords = torch.sqrt(pairwise_sq_distance(src_points, ref_points, min_value=1e-12))
    feats = torch.sqrt(pairwise_sq_distance(src_feats, ref_feats, normalized=True, min_value=1e-12))
    positives, negatives = coords < positive_radius, coords > safe_radius
    loss = weighted_circle_loss(feats, positives, negatives, settings=settings)
    anchors = positives.sum(-1) > 0
    nearest = torch.gather(coords, 1, feats.min(-1)[1][:, None])[anchors]
    recall = (nearest < positive_radius).float().sum() / (anchors.float().sum() + 1e-12)
    return loss, recall.detach()


def normalized_feature_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``sqrt(max(0, 2 - 2 x.y))`` for every pair of rows, whatever the rows' norms (SPEC 9.2).

    As in OFF, an entry clamped at 0 (possible for the unnormalised fused rows, SPEC 17.2) gets a
    non-finite gradient from the square root; OFF's training step then skips the update (SPEC 10)."""
    return torch.sqrt(pairwise_sq_distance(x, y, normalized=True))


def _rows(fused_nodes: torch.Tensor, nodes: torch.Tensor, num_nodes: int) -> torch.Tensor:
    """Row of each of ``nodes`` in the per-fused-superpoint arrays (every one must have been fused)."""
    row_of = torch.full((num_nodes,), -1, dtype=torch.long, device=fused_nodes.device)
    row_of[fused_nodes] = torch.arange(fused_nodes.numel(), device=fused_nodes.device)
    rows = row_of[nodes]
    if bool((rows < 0).any()):
        raise ValueError("patch_pairs name superpoints that were not fused (no patch)")
    return rows


def overlap_matrix(gt: NodeCorrespondences, shape: tuple[int, int], like: torch.Tensor) -> torch.Tensor:
    """Dense (N_ref, N_src) matrix of the GT node-pair overlaps, 0 for every other pair."""
    overlaps = like.new_zeros(shape)
    overlaps[gt.indices[:, 0], gt.indices[:, 1]] = gt.scores.to(overlaps)
    return overlaps


def overlap_circle_loss(feat_dists: torch.Tensor, overlaps: torch.Tensor, settings: CircleSettings) -> torch.Tensor:
    """Positives ``O > positive_overlap``, negatives ``O == 0``, positive scales ``sqrt(O)`` (SPEC 9.2:
    OFF's sqrt; the paper writes O)."""
    pos_masks = torch.gt(overlaps, settings.positive_overlap)
    neg_masks = torch.eq(overlaps, 0)
    pos_scales = torch.sqrt(overlaps * pos_masks.float())
    return weighted_circle_loss(feat_dists, pos_masks, neg_masks, pos_scales, settings)


@register("loss", "weighted_circle")
class CoarseCircleLoss(nn.Module):
    """L_coarse (SPEC 9.2) on the superpoint features and the GT node correspondences of
    ``coff.losses.training_targets``. ``on_fused`` (SPEC 17.3): the features superpoint matching saw
    (``ref_feats_c``, fused rows written in, OFF) or the normalised geometric ones before fusion
    (``ref_feats_c_prefusion``, the paper; CoFF outputs only). ``on_backbone``: instead, the backbone's
    superpoint features, normalised (the transformer's input; not official: the deep-supervision term
    ``loss.weight_backbone`` of ``total``, docs/results.md 3.2)."""

    def __init__(self, positive_margin: float = 0.1, negative_margin: float = 1.4, positive_optimal: float = 0.1,
                 negative_optimal: float = 1.4, log_scale: float = 24.0, positive_overlap: float = 0.1,
                 on_fused: bool = True, on_backbone: bool = False):
        super().__init__()
        self.settings = CircleSettings(positive_margin, negative_margin, positive_optimal, negative_optimal, log_scale,
                                       positive_overlap)
        self.on_fused, self.on_backbone = bool(on_fused), bool(on_backbone)

    def forward(self, output, targets) -> torch.Tensor:
        if self.on_backbone:
            ref_feats = nn.functional.normalize(output.ref_feats_c_backbone, dim=1)
            src_feats = nn.functional.normalize(output.src_feats_c_backbone, dim=1)
            return self._loss(ref_feats, src_feats, targets)
        suffix = "" if self.on_fused else "_prefusion"
        if not hasattr(output, f"ref_feats_c{suffix}"):
            raise ValueError(f"weighted_circle with on_fused=false needs the pre-fusion features of a CoFF output; "
                             f"{type(output).__name__} has no ref_feats_c{suffix}")
        return self._loss(getattr(output, f"ref_feats_c{suffix}"), getattr(output, f"src_feats_c{suffix}"), targets)

    def _loss(self, ref_feats: torch.Tensor, src_feats: torch.Tensor, targets) -> torch.Tensor:
        feat_dists = normalized_feature_distance(ref_feats, src_feats)
        overlaps = overlap_matrix(targets.gt_node_corr, tuple(feat_dists.shape), feat_dists)
        return overlap_circle_loss(feat_dists, overlaps, self.settings)


@register("loss", "patch_circle")
class PatchCircleLoss(CoarseCircleLoss):
    """L_img (SPEC 9.3) on the PatchNet features of the P fused superpoint pairs (``fusion_pairs`` of a
    CoFF output with ``select`` predicted / oracle_gt, or a training selection): a P x P matrix whose
    diagonal holds each pair's GT overlap (looked up in the targets; 0 for a non-GT pair) and whose
    off-diagonal entries are all 0, hence all negatives (even for pairs sharing a node).

    ``select=all_valid`` fuses ref and src superpoints independently, without pairs: the loss then
    runs over ``targets.patch_pairs`` (GT pairs whose both superpoints were fused, e.g. <= 100 drawn
    by the trainer), gathering each side's feature by superpoint; without them it is the attached 0
    of the module docstring."""

    def __init__(self, positive_margin: float = 0.1, negative_margin: float = 1.4, positive_optimal: float = 0.1,
                 negative_optimal: float = 1.4, log_scale: float = 24.0, positive_overlap: float = 0.1):
        super().__init__(positive_margin, negative_margin, positive_optimal, negative_optimal, log_scale,
                         positive_overlap)

    def forward(self, output, targets) -> torch.Tensor:
        if not hasattr(output, "fusion_pairs"):
            raise ValueError(f"patch_circle needs a CoFF output (patch features of fused pairs); got "
                             f"{type(output).__name__}")
        pairs, ref_feats, src_feats = output.fusion_pairs, output.ref_patch_feats, output.src_patch_feats
        if pairs.shape[0] != ref_feats.shape[0] or pairs.shape[0] != src_feats.shape[0]:  # all_valid: unpaired
            given = getattr(targets, "patch_pairs", None)
            if given is None or len(given) == 0:
                return (ref_feats.sum() + src_feats.sum()) * 0.0
            pairs = given.indices
            ref_feats = ref_feats[_rows(output.fused_ref_nodes, pairs[:, 0], output.ref_points_c.shape[0])]
            src_feats = src_feats[_rows(output.fused_src_nodes, pairs[:, 1], output.src_points_c.shape[0])]
        shape = (int(output.ref_points_c.shape[0]), int(output.src_points_c.shape[0]))
        pair_overlaps = overlap_matrix(targets.gt_node_corr, shape, ref_feats)[pairs[:, 0], pairs[:, 1]]
        feat_dists = normalized_feature_distance(ref_feats, src_feats)
        return overlap_circle_loss(feat_dists, torch.diag(pair_overlaps), self.settings)
