"""The learned coarse-to-fine registration model: pyramid -> backbone -> matcher -> estimator.

With ``backbone=kpconv_fpn``, ``matcher=geotransformer`` and ``estimator=lgr`` it
is GeoTransformer (3DMatch configuration by default); CoFF adds image features to the same model.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from coff.containers import Correspondences, ModelInputs, PairItem, PipelineOutput, PointPyramid, TransformEstimate
from coff.matchers.partition import NodePartition
from coff.matchers.targets import NodeCorrespondences
from coff.registry import build, register


@dataclass
class PyramidSettings:
    """How the point pyramid is built (SPEC 3.3). ``neighbor_limits`` are the per-level caps of the
    radius neighbourhoods (official GeoTransformer demo: [38, 36, 36, 38]; CoFF test: [53, 34, 34, 38])."""

    num_stages: int = 4
    voxel_size: float = 0.025
    base_radius: float = 2.5
    neighbor_limits: Sequence[int] = (38, 36, 36, 38)

    def __post_init__(self):
        self.neighbor_limits = [int(x) for x in self.neighbor_limits]
        if len(self.neighbor_limits) != self.num_stages:
            raise ValueError(f"need one neighbor limit per stage ({self.num_stages}), got {self.neighbor_limits}")

    def build(self, ref_points: np.ndarray, src_points: np.ndarray) -> PointPyramid:
        from coff.data.pyramid import build_pyramid

        return build_pyramid(ref_points, src_points, num_stages=self.num_stages, voxel_size=self.voxel_size,
                             base_radius=self.base_radius, neighbor_limits=self.neighbor_limits)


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


def _config(value: Mapping[str, Any] | str | Any) -> Mapping[str, Any] | str:
    return value if isinstance(value, (str, Mapping)) else dict(value)


@register("model", "geotransformer")
class GeoTransformerModel(nn.Module):
    """Compose registered plugins: ``backbone`` (on the pyramid), ``matcher`` (coarse-to-fine) and
    ``estimator`` (transform from correspondences).

    The model never sees a ground-truth transform. Training passes ``node_targets`` (computed outside
    from the ground truth, see ``coff.matchers.targets``) to run fine matching on them instead of the
    predicted superpoint matches.
    """

    checkpoint_layout = "geotransformer"

    def __init__(self, backbone: Mapping[str, Any] | str = "kpconv_fpn", matcher: Mapping[str, Any] | str = "geotransformer",
                 estimator: Mapping[str, Any] | str = "lgr", pyramid: Mapping[str, Any] | None = None):
        super().__init__()
        self.pyramid_settings = PyramidSettings(**dict(pyramid or {}))
        self.backbone = build("backbone", _config(backbone))
        self.matcher = build("matcher", _config(matcher))
        self.estimator = build("estimator", _config(estimator))
        stages = getattr(self.backbone, "num_stages", None)
        if stages is not None and stages != self.pyramid_settings.num_stages:
            raise ValueError(f"backbone has {stages} stages but the pyramid settings say {self.pyramid_settings.num_stages}")

    @property
    def input_dim(self) -> int:
        return self.backbone.input_dim

    @property
    def voxel_size(self) -> float:
        return self.pyramid_settings.voxel_size

    def build_pyramid(self, ref_points: np.ndarray, src_points: np.ndarray,
                      names: tuple[str, str] = ("REF", "SRC")) -> PointPyramid:
        """The pyramid of a pair, checked to be large enough for superpoint patches."""
        from coff.data.io import PointCloudError

        pyramid = self.pyramid_settings.build(ref_points, src_points)
        patch = self.matcher.num_points_in_patch
        for side, name in enumerate(names):
            fine, coarse = int(pyramid.lengths[1][side]), int(pyramid.lengths[-1][side])
            if fine < patch or coarse <= self.matcher.transformer.embedding.angle_k:
                raise PointCloudError(
                    f"{name}: too few points for this model: {fine} points at the {2 * self.voxel_size:g} m level "
                    f"(needs >= {patch}) and {coarse} superpoints (needs > {self.matcher.transformer.embedding.angle_k}); "
                    f"the cloud is too small or too sparse (input: {len(ref_points if side == 0 else src_points)} points)"
                )
        return pyramid

    def register_points(self, ref_points: np.ndarray, src_points: np.ndarray,
                        names: tuple[str, str] = ("REF", "SRC")) -> PipelineOutput:
        """Inference on one pair of (N, 3) arrays: correspondences and the src->ref estimate."""
        device = next(self.parameters()).device
        return self.pipeline_output(self(self.build_pyramid(ref_points, src_points, names).to(device)))

    def prepare(self, item: PairItem) -> ModelInputs:
        """The model's inputs for a dataset pair (on CPU; move them with ``.to(device)``)."""
        names = (f"{item.scene} fragment {item.ref_id}", f"{item.scene} fragment {item.src_id}")
        transform = None if item.transform is None else torch.as_tensor(item.transform, dtype=torch.float32)
        return ModelInputs(self.build_pyramid(item.ref_points, item.src_points, names), transform=transform)

    def run(self, inputs: ModelInputs, node_targets: NodeCorrespondences | None = None) -> GeoTransformerOutput:
        """``forward`` on prepared inputs (the ground truth is not used)."""
        return self(inputs.pyramid, node_targets=node_targets)

    @staticmethod
    def pipeline_output(out: GeoTransformerOutput, info: dict[str, Any] | None = None) -> PipelineOutput:
        estimate = TransformEstimate(out.estimated_transform, out.registration_success, out.registration_reason)
        return PipelineOutput(out.correspondences(), estimate, info or {})

    def input_features(self, pyramid: PointPyramid) -> torch.Tensor:
        """Geometry-only input: a constant 1 per level-0 point."""
        return torch.ones((pyramid.points[0].shape[0], 1), dtype=torch.float32, device=pyramid.points[0].device)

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
