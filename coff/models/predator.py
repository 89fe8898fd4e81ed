"""Predator as a registration pipeline (SPEC_PREDATOR): pyramid -> ``backbone: predator`` (descriptors,
overlap and saliency per point) -> ``matcher: predator_sampling`` (N points per cloud by overlap x
saliency, nearest descriptor) -> ``estimator: ransac`` with Predator's settings.

The model never sees a ground-truth transform; the training targets (GT point correspondences) are
computed outside it, in ``training_targets``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from coff.backbones.predator import PredatorFeatures
from coff.containers import Correspondences, ModelInputs, PointPyramid, TransformEstimate
from coff.models.pyramid_model import PyramidModel
from coff.registry import register


@dataclass
class PredatorOutput:
    """One forward, split by cloud. Level 0: ``*_points``, ``*_feats_f`` (descriptors), ``*_overlap``,
    ``*_saliency``; bottleneck nodes: ``*_points_c``, ``*_feats_c`` (L2-normalised node features, what
    the cross-overlap score compared; the feature-collapse diagnostic reads them); the correspondences
    RANSAC used and its estimate (``estimated_transform`` is None when the forward ran without
    registration, as in training); ``features``: everything the network computed, stacked [ref; src]."""

    ref_points: torch.Tensor
    src_points: torch.Tensor
    ref_points_c: torch.Tensor
    src_points_c: torch.Tensor
    ref_feats_f: torch.Tensor
    src_feats_f: torch.Tensor
    ref_overlap: torch.Tensor
    src_overlap: torch.Tensor
    ref_saliency: torch.Tensor
    src_saliency: torch.Tensor
    ref_feats_c: torch.Tensor
    src_feats_c: torch.Tensor
    features: PredatorFeatures
    ref_corr_points: torch.Tensor | None = None
    src_corr_points: torch.Tensor | None = None
    corr_scores: torch.Tensor | None = None
    ref_sample_index: torch.Tensor | None = None  # the points the matcher sampled (local indices)
    src_sample_index: torch.Tensor | None = None
    corr: Correspondences | None = None
    estimated_transform: torch.Tensor | None = None
    registration_success: bool = False
    registration_reason: str = "not registered (training forward)"

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if isinstance(getattr(self, f.name), torch.Tensor)}

    def correspondences(self) -> Correspondences:
        if self.corr is None:
            raise ValueError("this forward ran without registration (estimate=False): no correspondences")
        return self.corr


@register("model", "predator")
class PredatorModel(PyramidModel):
    """``backbone`` (``predator``), ``matcher`` (``predator_sampling``, or a descriptor matcher such as
    ``mutual_nn`` that matches all points), ``estimator`` (``ransac``, Predator's settings in
    ``conf/estimator/ransac_predator.yaml``), ``pyramid`` (SPEC_PREDATOR 2.2: the same rule as
    GeoTransformer's; 3DMatch neighbour limits [38, 36, 36, 38] as the fixtures). Official Predator
    checkpoints load (``checkpoint_layout``)."""

    checkpoint_layout = "predator"
    output_cls = PredatorOutput

    def __init__(self, backbone: Mapping[str, Any] | str = "predator", matcher: Mapping[str, Any] | str = "predator_sampling",
                 estimator: Mapping[str, Any] | str = "ransac", pyramid: Mapping[str, Any] | None = None):
        super().__init__(backbone, matcher, estimator, pyramid)

    def too_small(self, pyramid: PointPyramid, side: int) -> str:
        """The edge convolutions need more bottleneck nodes than their k."""
        need = max((layer.k for layer in self.backbone.gnn.layers if hasattr(layer, "k")), default=0) + 1
        nodes = int(pyramid.lengths[-1][side])
        return f"{nodes} nodes at the coarsest level (needs >= {need})" if nodes < need else ""

    def run(self, inputs: ModelInputs) -> PredatorOutput:
        """``forward`` on prepared inputs (the ground truth is not used)."""
        return self(inputs.pyramid)

    def forward(self, pyramid: PointPyramid, feats: torch.Tensor | None = None, estimate: bool = True) -> PredatorOutput:
        """``estimate=False`` skips the sampling and RANSAC (the training forward)."""
        return self._forward(pyramid, self.input_features(pyramid) if feats is None else feats, estimate)

    def _forward(self, pyramid: PointPyramid, feats: torch.Tensor, estimate: bool, fuse=None, fuse_at: str = "after_projection",
                 **extras) -> PredatorOutput:
        """The shared forward; ``fuse`` / ``fuse_at`` go to the backbone (CoFF stage 2), ``extras`` to
        the output."""
        features: PredatorFeatures = self.backbone(feats, pyramid, fuse=fuse, fuse_at=fuse_at)
        last = pyramid.num_levels - 1
        ref_points, src_points = pyramid.split(0, pyramid.points[0])
        ref_feats_f, src_feats_f = pyramid.split(0, features.feats)
        ref_overlap, src_overlap = pyramid.split(0, features.overlap)
        ref_saliency, src_saliency = pyramid.split(0, features.saliency)
        ref_feats_c, src_feats_c = pyramid.split(last, features.node_feats_normalized)
        out = self.output_cls(
            ref_points=ref_points, src_points=src_points,
            ref_points_c=pyramid.ref_points(last), src_points_c=pyramid.src_points(last),
            ref_feats_f=ref_feats_f, src_feats_f=src_feats_f, ref_overlap=ref_overlap, src_overlap=src_overlap,
            ref_saliency=ref_saliency, src_saliency=src_saliency, ref_feats_c=ref_feats_c, src_feats_c=src_feats_c,
            features=features, **features.fusion, **extras,
        )
        if estimate:
            with torch.no_grad():
                if hasattr(self.matcher, "sample_pair"):  # Predator's sampling
                    ref_index, src_index = self.matcher.sample_pair(ref_overlap * ref_saliency, src_overlap * src_saliency)
                    corr = self.matcher.match(ref_points, src_points, ref_feats_f, src_feats_f, ref_index, src_index)
                    out.ref_sample_index, out.src_sample_index = torch.from_numpy(ref_index), torch.from_numpy(src_index)
                else:  # a descriptor matcher on all points (e.g. mutual_nn)
                    corr = self.matcher(ref_points, src_points, ref_feats_f, src_feats_f)
                result: TransformEstimate = self.estimator(corr)
            out.corr, out.ref_corr_points, out.src_corr_points, out.corr_scores = corr, corr.ref_points, corr.src_points, corr.scores
            out.estimated_transform = result.transform
            out.registration_success, out.registration_reason = result.success, result.reason
        return out

    # ------------------------------------------------------------------------------------- training
    def training_targets(self, inputs: ModelInputs, options: Mapping[str, Any], step_seed: list[int] | None):
        """GT point correspondences within ``options["overlap_radius"]`` (SPEC_PREDATOR 2.1 step 4) and,
        in training (``step_seed`` given), the random stream the circle loss subsamples them with."""
        from coff.losses.predator import predator_targets

        rng = None if step_seed is None else np.random.default_rng([*step_seed, 0])
        return predator_targets(inputs, float(options["overlap_radius"]), rng)

    def training_forward(self, inputs: ModelInputs, targets, options: Mapping[str, Any], training: bool) -> PredatorOutput:
        """The forward of a training (no registration) or validation step."""
        return self(inputs.pyramid, estimate=not training)
