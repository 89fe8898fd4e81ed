"""CoFF inside Predator (SPEC_PREDATOR 8): no public code does this; it is built here from the two
specifications.

* Stage 1: the per-point pixel features, ``[feature (128) | 1]``, are Predator's input (129-d); only
  the first KPConv changes.
* Stage 2: the patch features of the bottleneck nodes (the coarsest level; their patch is the
  level-2 neighbourhood ``pyramid.subsampling[-1]``, as CoFF's ``subsampling_2``) are fused into the
  L2-normalised node features by the ``fusion`` plugin, ``fusion_placement`` ``after_projection``
  (default: after ``proj_gnn``, so the overlap head, the cross-overlap score and the decoder all see
  the fused features) or ``before_gnn`` (after ``bottle``, so the GNN's attention propagates image
  information too). Unfused rows keep their normalised geometric feature, as in CoFF.
* Selection ``all_valid`` / ``predicted`` / ``oracle_gt`` as model ``coff`` (``coff.models.cross_modal``);
  ``predicted`` matches the pre-fusion node features with GeoTransformer's superpoint matching
  (``num_node_correspondences``, ``dual_normalization``); ``oracle_gt`` and the patch loss use the GT
  node pairs of SPEC 8.2, each node's patch being its ``points_per_node`` nearest level-1 points.

Registration stays Predator's sampling + RANSAC.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from coff.backbones.predator import FUSION_PLACEMENTS
from coff.containers import ImagePatches, ModelInputs, PointPyramid
from coff.matchers.partition import NodePartition, point_to_node_partition
from coff.matchers.superpoint_matching import SuperpointMatching
from coff.matchers.targets import NodeCorrespondences, ground_truth_node_correspondences
from coff.models.cross_modal import CrossModalStages
from coff.models.predator import PredatorModel, PredatorOutput
from coff.registry import register


@dataclass(kw_only=True)
class CoFFPredatorOutput(PredatorOutput):
    """Predator's outputs plus what the image stages did (the fields of ``CoFFOutput``): ``*_feats_c``
    are the fused node features, ``*_feats_c_prefusion`` the normalised geometric ones."""

    input_feats: torch.Tensor
    ref_feats_c_prefusion: torch.Tensor
    src_feats_c_prefusion: torch.Tensor
    fused_ref_nodes: torch.Tensor
    fused_src_nodes: torch.Tensor
    ref_patch_rows: torch.Tensor
    src_patch_rows: torch.Tensor
    ref_patch_feats: torch.Tensor
    src_patch_feats: torch.Tensor
    ref_mlp_input: torch.Tensor
    src_mlp_input: torch.Tensor
    ref_feats_c_fuse: torch.Tensor
    src_feats_c_fuse: torch.Tensor
    fusion_pairs: torch.Tensor
    fusion_pair_overlaps: torch.Tensor
    selection: str
    uses_ground_truth: bool


@register("model", "coff_predator")
class CoFFPredatorModel(CrossModalStages, PredatorModel):
    """Predator (``backbone``, ``matcher``, ``estimator``, ``pyramid``) with CoFF's image stages (see
    ``CrossModalStages`` and the module docstring). An official Predator checkpoint loads into the
    geometric part when the input is geometry-only (``pixel_features=false``); the patch encoder and
    fusion then keep their own weights."""

    checkpoint_layout = "predator"
    external_weight_prefixes = ("pixel_encoder.", "patch_encoder.", "fusion.")
    output_cls = CoFFPredatorOutput

    def __init__(self, backbone: Mapping[str, Any] | str = "predator", matcher: Mapping[str, Any] | str = "predator_sampling",
                 estimator: Mapping[str, Any] | str = "ransac", pyramid: Mapping[str, Any] | None = None,
                 patch_encoder: Mapping[str, Any] | str = "lcd_patchnet", fusion: Mapping[str, Any] | str = "linear_concat",
                 select: str = "all_valid", pixel_features: bool = True, matching_radius: float = 0.05,
                 pixel_encoder: Mapping[str, Any] | str | None = None, view_selector: Mapping[str, Any] | str = "complement",
                 patch_builder: Mapping[str, Any] | str = "bbox_largest", depth_threshold: float = 0.1,
                 fusion_placement: str = "after_projection", points_per_node: int = 64,
                 num_node_correspondences: int = 256, dual_normalization: bool = True):
        super().__init__(backbone, matcher, estimator, pyramid)
        self._init_cross_modal(patch_encoder, fusion, select, pixel_features, matching_radius, pixel_encoder,
                               view_selector, patch_builder, depth_threshold, node_dim=self.backbone.gnn_dim)
        if fusion_placement not in FUSION_PLACEMENTS:
            raise ValueError(f"fusion_placement must be one of {', '.join(FUSION_PLACEMENTS)}, got {fusion_placement!r}")
        self.fusion_placement = fusion_placement
        self.points_per_node = int(points_per_node)
        self.node_matching = SuperpointMatching(num_node_correspondences, dual_normalization)

    def partitions(self, pyramid: PointPyramid) -> tuple[NodePartition, NodePartition]:
        """Each bottleneck node's patch of level-1 points (for the GT node pairs, SPEC 8.1-8.2)."""
        last = pyramid.num_levels - 1
        return tuple(point_to_node_partition(points_f, points_c, self.points_per_node)
                     for points_f, points_c in ((pyramid.ref_points(1), pyramid.ref_points(last)),
                                                (pyramid.src_points(1), pyramid.src_points(last))))

    def ground_truth_node_pairs(self, pyramid: PointPyramid, transform: torch.Tensor) -> NodeCorrespondences:
        """Every bottleneck node pair whose patches overlap under ``transform`` (SPEC 8.2)."""
        last = pyramid.num_levels - 1
        ref_part, src_part = self.partitions(pyramid)
        return ground_truth_node_correspondences(pyramid.ref_points(last), pyramid.src_points(last), ref_part, src_part,
                                                 transform.to(pyramid.points[0]), self.matching_radius)

    def forward(self, pyramid: PointPyramid, pixel_feats: torch.Tensor | None = None, patches: ImagePatches | None = None,
                ground_truth: torch.Tensor | None = None, fusion_pairs: NodeCorrespondences | None = None,
                estimate: bool = True) -> CoFFPredatorOutput:
        """As ``CoFFModel.forward``; ``estimate=False`` skips the sampling and RANSAC (training)."""
        if self.select == "oracle_gt" and ground_truth is None:
            raise ValueError("select=oracle_gt fuses the ground-truth superpoint pairs (the official CoFF test path, "
                             "SPEC 17.1) and needs the GT transform; use select=all_valid or predicted without one")
        feats = self.input_features(pyramid, pixel_feats)

        def fuse(ref_nodes, src_nodes):
            ref_norm, src_norm = (nn.functional.normalize(t, p=2, dim=1) for t in (ref_nodes, src_nodes))

            def candidates(selection: str) -> NodeCorrespondences:
                if selection == "oracle_gt":
                    return self.ground_truth_node_pairs(pyramid, ground_truth)
                every = [torch.ones(t.shape[0], dtype=torch.bool, device=t.device) for t in (ref_norm, src_norm)]
                return self.node_matching(ref_norm, src_norm, *every)

            ref, src, extras = self._fuse(ref_norm, src_norm, patches, candidates, fusion_pairs)
            if not self.fusion.uses_images:  # no stage 2: Predator's own features flow on
                ref, src = ref_nodes, src_nodes
            return ref, src, extras

        return self._forward(pyramid, feats, estimate, fuse=fuse, fuse_at=self.fusion_placement, input_feats=feats)

    def run(self, inputs: ModelInputs) -> CoFFPredatorOutput:
        """``forward`` on prepared inputs; only ``select=oracle_gt`` reads the ground truth."""
        ground_truth = inputs.transform if self.select == "oracle_gt" else None
        return self(inputs.pyramid, inputs.pixel_feats, inputs.patches, ground_truth=ground_truth)

    def training_targets(self, inputs: ModelInputs, options: Mapping[str, Any], step_seed: list[int] | None):
        """Predator's targets plus the GT node pairs of the patch loss (SPEC 6.3, 8.2)."""
        targets = super().training_targets(inputs, options, step_seed)
        targets.gt_node_corr = self.ground_truth_node_pairs(inputs.pyramid, inputs.transform)
        targets.patch_pairs = self.patch_pair_targets(inputs, targets.gt_node_corr, options, step_seed)
        return targets

    def training_forward(self, inputs: ModelInputs, targets, options: Mapping[str, Any], training: bool) -> CoFFPredatorOutput:
        fusion_pairs = targets.patch_pairs if training and options["fusion_selection"] == "gt_pairs" else None
        return self(inputs.pyramid, inputs.pixel_feats, inputs.patches,
                    ground_truth=inputs.transform if self.select == "oracle_gt" else None,
                    fusion_pairs=fusion_pairs, estimate=not training)
