"""The learned coarse-to-fine registration model: pyramid -> backbone -> matcher -> estimator.

With ``backbone=kpconv_fpn``, ``matcher=geotransformer`` and ``estimator=lgr`` it
is GeoTransformer (3DMatch configuration by default); CoFF adds image features to the same model.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from coff.containers import Correspondences, ModelInputs, PointPyramid, TransformEstimate
from coff.matchers.partition import NodePartition
from coff.matchers.targets import NodeCorrespondences
from coff.models.pyramid_model import PyramidModel, PyramidSettings
from coff.registry import register

__all__ = ["GeoTransformerModel", "GeoTransformerOutput", "PyramidSettings"]


@dataclass
class GeoTransformerOutput:
    """Everything one forward produces. Field names are the official output keys (SPEC 11.5)."""

    ref_points_c: torch.Tensor
    src_points_c: torch.Tensor
    ref_points_f: torch.Tensor
    src_points_f: torch.Tensor
    ref_points: torch.Tensor
    src_points: torch.Tensor
    ref_feats_c_backbone: torch.Tensor
    src_feats_c_backbone: torch.Tensor
    ref_feats_f: torch.Tensor
    src_feats_f: torch.Tensor
    ref_feats_c_transformer: torch.Tensor
    src_feats_c_transformer: torch.Tensor
    ref_feats_c: torch.Tensor  # normalised, then fused (if any) - what superpoint matching sees
    src_feats_c: torch.Tensor
    ref_point_to_node: torch.Tensor
    ref_node_masks: torch.Tensor
    ref_node_knn_indices: torch.Tensor
    ref_node_knn_masks: torch.Tensor
    src_point_to_node: torch.Tensor
    src_node_masks: torch.Tensor
    src_node_knn_indices: torch.Tensor
    src_node_knn_masks: torch.Tensor
    ref_node_corr_indices: torch.Tensor
    src_node_corr_indices: torch.Tensor
    node_corr_scores: torch.Tensor
    ref_node_corr_knn_points: torch.Tensor
    src_node_corr_knn_points: torch.Tensor
    ref_node_corr_knn_masks: torch.Tensor
    src_node_corr_knn_masks: torch.Tensor
    matching_scores: torch.Tensor
    ref_corr_points: torch.Tensor
    src_corr_points: torch.Tensor
    corr_scores: torch.Tensor
    corr_patch_index: torch.Tensor
    estimated_transform: torch.Tensor
    registration_success: bool
    registration_reason: str

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if isinstance(getattr(self, f.name), torch.Tensor)}

    def partition(self, side: str) -> NodePartition:
        """The superpoint patches of ``side`` ('ref' or 'src'), e.g. for ground-truth targets."""
        points_f = getattr(self, f"{side}_points_f")
        knn = getattr(self, f"{side}_node_knn_indices")
        padded = torch.cat([points_f, torch.zeros_like(points_f[:1])], 0)
        return NodePartition(getattr(self, f"{side}_point_to_node"), getattr(self, f"{side}_node_masks"), knn,
                             getattr(self, f"{side}_node_knn_masks"), padded[knn])

    def correspondences(self) -> Correspondences:
        return Correspondences(self.ref_corr_points, self.src_corr_points, self.corr_scores, self.corr_patch_index)


@register("model", "geotransformer")
class GeoTransformerModel(PyramidModel):
    """Compose registered plugins: ``backbone`` (on the pyramid), ``matcher`` (coarse-to-fine) and
    ``estimator`` (transform from correspondences).

    The model never sees a ground-truth transform. Training passes ``node_targets`` (computed outside
    from the ground truth, see ``coff.matchers.targets``) to run fine matching on them instead of the
    predicted superpoint matches.
    """

    checkpoint_layout = "geotransformer"

    def __init__(self, backbone: Mapping[str, Any] | str = "kpconv_fpn", matcher: Mapping[str, Any] | str = "geotransformer",
                 estimator: Mapping[str, Any] | str = "lgr", pyramid: Mapping[str, Any] | None = None,
                 input_features: str = "ones"):
        super().__init__(backbone, matcher, estimator, pyramid, input_features)

    def too_small(self, pyramid: PointPyramid, side: int) -> str:
        """Superpoint patches need enough level-1 points and superpoints."""
        patch, angle_k = self.matcher.num_points_in_patch, self.matcher.transformer.embedding.angle_k
        fine, coarse = int(pyramid.lengths[1][side]), int(pyramid.lengths[-1][side])
        if fine < patch or coarse <= angle_k:
            return (f"{fine} points at the {2 * self.voxel_size:g} m level (needs >= {patch}) and {coarse} superpoints "
                    f"(needs > {angle_k})")
        return ""

    def run(self, inputs: ModelInputs, node_targets: NodeCorrespondences | None = None) -> GeoTransformerOutput:
        """``forward`` on prepared inputs (the ground truth is not used)."""
        return self(inputs.pyramid, node_targets=node_targets)

    def training_targets(self, inputs: ModelInputs, options: Mapping[str, Any], step_seed: list[int] | None):
        """Loss targets from the ground truth (SPEC 8.2); in training (``step_seed`` given) also the
        <= ``options["num_fine_targets"]`` superpoint pairs fine matching is trained on (SPEC 8.5)."""
        from coff.losses.combined import training_targets
        from coff.matchers.targets import SuperpointTargetSampler

        sampler = None
        if step_seed is not None:
            sampler = SuperpointTargetSampler(options["num_fine_targets"], options["fine_overlap_threshold"],
                                              seed=[*step_seed, 0])
        return training_targets(self, inputs, sampler, options["matching_radius"])

    def training_forward(self, inputs: ModelInputs, targets, options: Mapping[str, Any], training: bool):
        """The forward of a training step (fine matching on the targets' pairs) or a validation step."""
        return self(inputs.pyramid, node_targets=targets.node_targets) if training else self(inputs.pyramid)

    def forward(self, pyramid: PointPyramid, feats: torch.Tensor | None = None,
                node_targets: NodeCorrespondences | None = None) -> GeoTransformerOutput:
        return self._forward(pyramid, self.input_features(pyramid) if feats is None else feats, node_targets)

    def _forward(self, pyramid: PointPyramid, feats: torch.Tensor, node_targets: NodeCorrespondences | None,
                 fuse=None, output_cls=GeoTransformerOutput):
        """The shared forward. ``fuse(ref_norm, src_norm, ref_partition, src_partition)`` (CoFF) may
        replace the normalised superpoint features before superpoint matching; it returns the new
        ones and a dict of extra output fields for ``output_cls``."""
        last = pyramid.num_levels - 1
        ref_points_c, src_points_c = pyramid.ref_points(last), pyramid.src_points(last)
        ref_points_f, src_points_f = pyramid.ref_points(1), pyramid.src_points(1)
        ref_partition = self.matcher.partition(ref_points_f, ref_points_c)
        src_partition = self.matcher.partition(src_points_f, src_points_c)

        backbone_out = self.backbone(feats, pyramid)
        ref_feats_c, src_feats_c = pyramid.split(last, backbone_out.feats_c)
        ref_feats_f, src_feats_f = pyramid.split(1, backbone_out.feats_f)

        ref_t, src_t = self.matcher.superpoint_features(ref_points_c, src_points_c, ref_feats_c, src_feats_c)
        ref_norm = nn.functional.normalize(ref_t, p=2, dim=1)
        src_norm = nn.functional.normalize(src_t, p=2, dim=1)
        extras: dict[str, Any] = {}
        ref_match_feats, src_match_feats = ref_norm, src_norm
        if fuse is not None:
            ref_match_feats, src_match_feats, extras = fuse(ref_norm, src_norm, ref_partition, src_partition)

        node_corr = self.matcher.match_superpoints(ref_match_feats, src_match_feats, ref_partition, src_partition)
        fine_corr = node_corr if node_targets is None else node_targets
        fine = self.matcher.fine_match(fine_corr, ref_partition, src_partition, ref_feats_f, src_feats_f)
        estimate: TransformEstimate = self.estimator(fine.correspondences)
        corr = fine.correspondences
        return output_cls(
            ref_points_c=ref_points_c, src_points_c=src_points_c, ref_points_f=ref_points_f, src_points_f=src_points_f,
            ref_points=pyramid.ref_points(0), src_points=pyramid.src_points(0),
            ref_feats_c_backbone=ref_feats_c, src_feats_c_backbone=src_feats_c,
            ref_feats_f=ref_feats_f, src_feats_f=src_feats_f,
            ref_feats_c_transformer=ref_t, src_feats_c_transformer=src_t,
            ref_feats_c=ref_match_feats, src_feats_c=src_match_feats,
            ref_point_to_node=ref_partition.point_to_node, ref_node_masks=ref_partition.node_masks,
            ref_node_knn_indices=ref_partition.knn_indices, ref_node_knn_masks=ref_partition.knn_masks,
            src_point_to_node=src_partition.point_to_node, src_node_masks=src_partition.node_masks,
            src_node_knn_indices=src_partition.knn_indices, src_node_knn_masks=src_partition.knn_masks,
            ref_node_corr_indices=fine_corr.indices[:, 0], src_node_corr_indices=fine_corr.indices[:, 1],
            node_corr_scores=fine_corr.scores,
            ref_node_corr_knn_points=fine.ref_knn_points, src_node_corr_knn_points=fine.src_knn_points,
            ref_node_corr_knn_masks=fine.ref_knn_masks, src_node_corr_knn_masks=fine.src_knn_masks,
            matching_scores=fine.matching_scores,
            ref_corr_points=corr.ref_points, src_corr_points=corr.src_points, corr_scores=corr.scores,
            corr_patch_index=corr.patch_index,
            estimated_transform=estimate.transform,
            registration_success=estimate.success, registration_reason=estimate.reason,
            **extras,
        )
