"""``point_circle``: a point-level descriptor loss on the fine features of a GeoTransformer-family
output (not official; issue 12 point 3, docs/results.md 3.3). Predator's circle loss (SPEC_PREDATOR
4.3) on up to ``max_points`` GT correspondences between the fine points (pyramid level 1): the dense
supervision FCGF and Predator train their backbones with, here to pre-train the backbone before the
transformer (``loss.weight_coarse=0 loss.weight_fine=0 loss.weight_point=1``, then resume with the
normal weights) or beside the official terms.

The correspondences come from the targets' GT transform, in the loss (the training path), never in
the model's forward.
"""

from __future__ import annotations

import torch
from torch import nn

from coff.losses.circle import CircleSettings, correspondence_circle_loss
from coff.losses.predator import ground_truth_point_correspondences
from coff.registry import register


@register("loss", "point_circle")
class PointCircleLoss(nn.Module):
    """Circle loss on the L2-normalised fine features of ``max_points`` random (ref, src) fine-point
    pairs closer than ``positive_radius`` under the GT (every pair in that radius, as Predator's targets):
    positives closer than ``positive_radius``, negatives farther than ``safe_radius``. The draw uses
    torch's global generator (seeded by ``coff train``). A pair without any correspondence gives an
    exact 0 that is attached to the graph."""

    def __init__(self, positive_radius: float = 0.05, safe_radius: float = 0.125, positive_margin: float = 0.1,
                 negative_margin: float = 1.4, positive_optimal: float = 0.1, negative_optimal: float = 1.4,
                 log_scale: float = 16.0, max_points: int = 256):
        super().__init__()
        if not 0 < positive_radius < safe_radius:
            raise ValueError(f"point_circle needs 0 < positive_radius < safe_radius, got {positive_radius} and {safe_radius}")
        self.positive_radius, self.safe_radius, self.max_points = float(positive_radius), float(safe_radius), int(max_points)
        self.settings = CircleSettings(positive_margin, negative_margin, positive_optimal, negative_optimal, log_scale)

    def forward(self, output, targets) -> torch.Tensor:
        transform = targets.transform.to(output.src_points_f)
        moved = output.src_points_f @ transform[:3, :3].T + transform[:3, 3]
        corr = ground_truth_point_correspondences(output.ref_points_f.detach().cpu().numpy(),
                                                  output.src_points_f.detach().cpu().numpy(),
                                                  targets.transform.detach().cpu().double().numpy(), self.positive_radius)
        corr = torch.from_numpy(corr).to(moved.device)
        if corr.shape[0] == 0:
            return output.ref_feats_f.sum() * 0.0
        if corr.shape[0] > self.max_points:
            corr = corr[torch.randperm(corr.shape[0])[:self.max_points].to(moved.device)]
        # the fine features are not unit vectors (fine matching takes their raw dot products); the
        # circle loss's distance assumes unit vectors, and on raw ones it clamps to 0 with no gradient
        src_feats = nn.functional.normalize(output.src_feats_f[corr[:, 1]], dim=1)
        ref_feats = nn.functional.normalize(output.ref_feats_f[corr[:, 0]], dim=1)
        loss, _ = correspondence_circle_loss(moved[corr[:, 1]], output.ref_points_f[corr[:, 0]], src_feats, ref_feats,
                                             self.positive_radius, self.safe_radius, self.settings)
        return loss
