"""CoFF: the GeoTransformer model with image features fused at two levels (SPEC 5-7); the image
stages and the superpoint selection (``all_valid`` / ``predicted`` / ``oracle_gt``) are described in
``coff.models.cross_modal``."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch

from coff.containers import ImagePatches, ModelInputs, PointPyramid
from coff.matchers.targets import NodeCorrespondences, ground_truth_node_correspondences
from coff.models.cross_modal import SELECTIONS, CrossModalStages
from coff.models.geotransformer import GeoTransformerModel, GeoTransformerOutput
from coff.registry import register

__all__ = ["SELECTIONS", "CoFFModel", "CoFFOutput"]


@dataclass
class CoFFOutput(GeoTransformerOutput):
    """GeoTransformer's outputs plus what the image stages did. ``ref_feats_c`` is the post-fusion
    feature (what superpoint matching saw); ``*_prefusion`` the normalised geometric one."""

    input_feats: torch.Tensor
    ref_feats_c_prefusion: torch.Tensor
    src_feats_c_prefusion: torch.Tensor
    fused_ref_nodes: torch.Tensor  # (P_r,) ref superpoints fused, in write order (repeats possible)
    fused_src_nodes: torch.Tensor
    ref_patch_rows: torch.Tensor  # (P_r,) row of each one's patch within the ref patches
    src_patch_rows: torch.Tensor
    ref_patch_feats: torch.Tensor  # (P_r, 256) PatchNet features
    src_patch_feats: torch.Tensor
    ref_mlp_input: torch.Tensor  # (P_r, 512) [f3D, f2D]
    src_mlp_input: torch.Tensor
    ref_feats_c_fuse: torch.Tensor  # (P_r, 256) fusion output
    src_feats_c_fuse: torch.Tensor
    fusion_pairs: torch.Tensor  # (P, 2) fused node pairs (predicted / oracle_gt), (0, 2) for all_valid
    fusion_pair_overlaps: torch.Tensor  # (P,) GT overlaps of oracle_gt pairs, else empty
    selection: str
    uses_ground_truth: bool


@register("model", "coff")
class CoFFModel(CrossModalStages, GeoTransformerModel):
    """GeoTransformer (``backbone``, ``matcher``, ``estimator``, ``pyramid``) with CoFF's image stages
    (the other arguments; see ``CrossModalStages``)."""

    checkpoint_layout = "coff"

    def __init__(self, backbone: Mapping[str, Any] | str = "kpconv_fpn", matcher: Mapping[str, Any] | str = "geotransformer",
                 estimator: Mapping[str, Any] | str = "lgr", pyramid: Mapping[str, Any] | None = None,
                 patch_encoder: Mapping[str, Any] | str = "lcd_patchnet", fusion: Mapping[str, Any] | str = "linear_concat",
                 select: str = "all_valid", pixel_features: bool = True, matching_radius: float = 0.05,
                 pixel_encoder: Mapping[str, Any] | str | None = None, view_selector: Mapping[str, Any] | str = "complement",
                 patch_builder: Mapping[str, Any] | str = "bbox_largest", depth_threshold: float = 0.1,
                 input_features: str = "ones"):
        super().__init__(backbone, matcher, estimator, pyramid, input_features)
        self._init_cross_modal(patch_encoder, fusion, select, pixel_features, matching_radius, pixel_encoder,
                               view_selector, patch_builder, depth_threshold,
                               node_dim=self.matcher.transformer.out_proj.out_features)

    def forward(self, pyramid: PointPyramid, pixel_feats: torch.Tensor | None = None,
                patches: ImagePatches | None = None, ground_truth: torch.Tensor | None = None,
                node_targets: NodeCorrespondences | None = None,
                fusion_pairs: NodeCorrespondences | None = None) -> CoFFOutput:
        """``pixel_feats`` (N0, 128) stacked [ref; src]; ``patches`` from a patch builder;
        ``ground_truth`` (4x4 src->ref) is read only by ``select=oracle_gt``.

        Training path: ``fusion_pairs`` (superpoint pairs whose both patches exist, e.g. <= 100 random
        ground-truth pairs, SPEC 6.3) replaces ``select``; ``node_targets`` replaces the predicted
        superpoint matches for fine matching (SPEC 8.5)."""
        if self.select == "oracle_gt" and ground_truth is None:
            raise ValueError("select=oracle_gt fuses the ground-truth superpoint pairs (the official test path, "
                             "SPEC 17.1) and needs the GT transform; use select=all_valid or predicted without one")
        feats = self.input_features(pyramid, pixel_feats)

        def fuse(ref_norm, src_norm, ref_part, src_part):
            def candidates(selection: str) -> NodeCorrespondences:
                if selection == "oracle_gt":
                    last = pyramid.num_levels - 1
                    return ground_truth_node_correspondences(pyramid.ref_points(last), pyramid.src_points(last),
                                                             ref_part, src_part, ground_truth.to(ref_norm),
                                                             self.matching_radius)
                return self.matcher.match_superpoints(ref_norm, src_norm, ref_part, src_part)

            ref, src, extras = self._fuse(ref_norm, src_norm, patches, candidates, fusion_pairs)
            return ref, src, {"input_feats": feats, **extras}

        return self._forward(pyramid, feats, node_targets, fuse=fuse, output_cls=CoFFOutput)

    def run(self, inputs: ModelInputs, node_targets: NodeCorrespondences | None = None) -> CoFFOutput:
        """``forward`` on prepared inputs; only ``select=oracle_gt`` reads the ground truth."""
        ground_truth = inputs.transform if self.select == "oracle_gt" else None
        return self(inputs.pyramid, inputs.pixel_feats, inputs.patches, ground_truth=ground_truth, node_targets=node_targets)

    def training_targets(self, inputs: ModelInputs, options: Mapping[str, Any], step_seed: list[int] | None):
        targets = super().training_targets(inputs, options, step_seed)
        targets.patch_pairs = self.patch_pair_targets(inputs, targets.gt_node_corr, options, step_seed)
        return targets

    def training_forward(self, inputs: ModelInputs, targets, options: Mapping[str, Any], training: bool) -> CoFFOutput:
        kwargs: dict[str, Any] = {}
        if training:
            kwargs["node_targets"] = targets.node_targets
            if options["fusion_selection"] == "gt_pairs":
                kwargs["fusion_pairs"] = targets.patch_pairs
        return self(inputs.pyramid, inputs.pixel_feats, inputs.patches,
                    ground_truth=inputs.transform if self.select == "oracle_gt" else None, **kwargs)
