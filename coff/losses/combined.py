"""The training targets (computed from the ground truth OUTSIDE the model) and the weighted total
``L = w_c L_coarse + w_f L_fine + w_i L_img`` (SPEC 9, weights 1.0 each).

    targets = training_targets(model, inputs, sampler=SuperpointTargetSampler(seed=7351))
    out = model.run(inputs, node_targets=targets.node_targets)   # fine matching on the GT targets
    parts = TotalLoss()(out, targets)                              # {"loss", "coarse", "fine"[, "img"]}
    parts["loss"].backward()
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from coff.containers import ModelInputs
from coff.matchers.targets import NodeCorrespondences, SuperpointTargetSampler, ground_truth_node_correspondences
from coff.registry import build, register


@dataclass
class TrainingTargets:
    """What the losses need from the ground truth of one pair: ``transform`` (4x4 src->ref),
    ``gt_node_corr`` (every node pair with patch overlap > 0, SPEC 8.2) and ``node_targets`` (the
    <= 128 pairs with overlap > 0.1 that fine matching runs on in training, SPEC 8.5; None without
    a sampler); ``patch_pairs`` (the trainer's GT pairs for the patch loss of an ``all_valid``
    model)."""

    transform: torch.Tensor
    gt_node_corr: NodeCorrespondences
    node_targets: NodeCorrespondences | None = None
    patch_pairs: NodeCorrespondences | None = None  # GT pairs for L_img when fusion is unpaired (all_valid)


def training_targets(model, inputs: ModelInputs, sampler: SuperpointTargetSampler | None = None,
                     matching_radius: float = 0.05) -> TrainingTargets:
    """The targets of ``inputs`` (on their device) from their GT transform, with ``model``'s point-to-
    node partition (the same one its forward computes). ``matching_radius``: SPEC 8.2's 0.05 m."""
    if inputs.transform is None:
        raise ValueError("training targets need the pair's ground-truth transform (ModelInputs.transform is None)")
    pyramid = inputs.pyramid
    last = pyramid.num_levels - 1
    ref_points_c, src_points_c = pyramid.ref_points(last), pyramid.src_points(last)
    ref_partition = model.matcher.partition(pyramid.ref_points(1), ref_points_c)
    src_partition = model.matcher.partition(pyramid.src_points(1), src_points_c)
    transform = inputs.transform.to(ref_points_c)
    gt = ground_truth_node_correspondences(ref_points_c, src_points_c, ref_partition, src_partition, transform,
                                           matching_radius)
    return TrainingTargets(transform, gt, None if sampler is None else sampler(gt))


def _loss_config(config: Mapping[str, Any] | str | Any) -> Mapping[str, Any] | str:
    return config if isinstance(config, (str, Mapping)) else dict(config)


@register("loss", "total")
class TotalLoss(nn.Module):
    """The weighted sum of ``coarse`` (a ``weighted_circle`` config), ``fine`` (``point_nll``) and,
    for outputs with patch features (CoFF), ``img`` (``patch_circle``); with ``weight_backbone`` > 0
    also ``backbone``, a circle loss on the backbone's superpoint features (deep supervision, not
    official; docs/results.md 3.2); with ``weight_point`` > 0 also ``point``, a point-level circle loss
    on the fine features (``point_circle``, not official; docs/results.md 3.3). Returns a dict with the
    total under ``loss`` and each part under its name (no ``img`` for geometry-only outputs)."""

    def __init__(self, coarse: Mapping[str, Any] | str = "weighted_circle", fine: Mapping[str, Any] | str = "point_nll",
                 img: Mapping[str, Any] | str = "patch_circle", weight_coarse: float = 1.0, weight_fine: float = 1.0,
                 weight_img: float = 1.0, backbone: Mapping[str, Any] | str | None = None,
                 weight_backbone: float = 0.0, point: Mapping[str, Any] | str = "point_circle",
                 weight_point: float = 0.0):
        super().__init__()
        self.coarse = build("loss", _loss_config(coarse))
        self.fine = build("loss", _loss_config(fine))
        self.img = build("loss", _loss_config(img))
        self.backbone = build("loss", _loss_config(backbone or {"name": "weighted_circle", "on_backbone": True}))
        self.point = build("loss", _loss_config(point))
        self.weights = {"coarse": float(weight_coarse), "fine": float(weight_fine), "img": float(weight_img),
                        "backbone": float(weight_backbone), "point": float(weight_point)}

    def forward(self, output, targets: TrainingTargets) -> dict[str, torch.Tensor]:
        parts = {"coarse": self.coarse(output, targets), "fine": self.fine(output, targets)}
        if hasattr(output, "fusion_pairs"):
            parts["img"] = self.img(output, targets)
        if self.weights["backbone"] > 0:
            parts["backbone"] = self.backbone(output, targets)
        if self.weights["point"] > 0:
            parts["point"] = self.point(output, targets)
        total = sum(self.weights[name] * value for name, value in parts.items())
        return {"loss": total, **parts}
