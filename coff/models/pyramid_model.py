"""What every learned model on the stacked point pyramid shares (GeoTransformer, CoFF, Predator,
CoFF-in-Predator): the pyramid settings, the plugins it is composed of, and its inference entry
points (``register_points`` for raw clouds, ``prepare`` / ``run`` for dataset pairs)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from coff.containers import ModelInputs, PairItem, PipelineOutput, PointPyramid, TransformEstimate
from coff.registry import build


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


# What the backbone reads per level-0 point of a geometry-only model, and its width. "ones" is the official
# GeoTransformer input; "fpfh" ([FPFH / 100 | 1], not official) gives the backbone a local shape signal from
# step 0, with which the twin's superpoint matching escapes the collapse of docs/results.md 3.1 (section 3.2).
GEOMETRIC_INPUTS = {"ones": 1, "fpfh": 34}


def _config(value: Mapping[str, Any] | str | Any) -> Mapping[str, Any] | str:
    return value if isinstance(value, (str, Mapping)) else dict(value)


class PyramidModel(nn.Module):
    """A registration model built from ``backbone``, ``matcher`` and ``estimator`` plugin configs on the
    pyramid of ``pyramid`` (``PyramidSettings``). Subclasses define ``forward`` (whose output has
    ``estimated_transform``, ``registration_success``, ``registration_reason`` and
    ``correspondences()``), ``run`` and ``too_small``; the model never sees a ground truth at
    inference."""

    checkpoint_layout: str
    uses_images = False  # models with image stages check their own input width (CrossModalStages)

    def __init__(self, backbone: Mapping[str, Any] | str, matcher: Mapping[str, Any] | str,
                 estimator: Mapping[str, Any] | str, pyramid: Mapping[str, Any] | None = None,
                 input_features: str = "ones"):
        super().__init__()
        if input_features not in GEOMETRIC_INPUTS:
            raise ValueError(f"input_features must be one of {sorted(GEOMETRIC_INPUTS)}, got {input_features!r}")
        self.geometric_input = input_features
        self.pyramid_settings = PyramidSettings(**dict(pyramid or {}))
        self.backbone = build("backbone", _config(backbone))
        self.matcher = build("matcher", _config(matcher))
        self.estimator = build("estimator", _config(estimator))
        if not self.uses_images and self.backbone.input_dim != GEOMETRIC_INPUTS[input_features]:
            raise ValueError(f"input_features={input_features} needs a backbone with input_dim "
                             f"{GEOMETRIC_INPUTS[input_features]}, got {self.backbone.input_dim}")
        stages = getattr(self.backbone, "num_stages", None)
        if stages is not None and stages != self.pyramid_settings.num_stages:
            raise ValueError(f"backbone has {stages} stages but the pyramid settings say {self.pyramid_settings.num_stages}")

    @property
    def input_dim(self) -> int:
        return self.backbone.input_dim

    @property
    def voxel_size(self) -> float:
        return self.pyramid_settings.voxel_size

    def too_small(self, pyramid: PointPyramid, side: int) -> str:
        """Why cloud ``side`` (0 ref, 1 src) of ``pyramid`` is too small for this model ("" if it is not)."""
        return ""

    def build_pyramid(self, ref_points: np.ndarray, src_points: np.ndarray,
                      names: tuple[str, str] = ("REF", "SRC")) -> PointPyramid:
        """The pyramid of a pair, checked to be large enough for this model."""
        from coff.data.io import PointCloudError

        pyramid = self.pyramid_settings.build(ref_points, src_points)
        for side, name in enumerate(names):
            if reason := self.too_small(pyramid, side):
                raise PointCloudError(f"{name}: too few points for this model: {reason}; the cloud is too small or too "
                                      f"sparse (input: {len(ref_points if side == 0 else src_points)} points)")
        return pyramid

    def input_features(self, pyramid: PointPyramid) -> torch.Tensor:
        """Geometry-only input per level-0 point: a constant 1, or with ``input_features="fpfh"`` each
        cloud's FPFH (radii from the pyramid's voxel size; unchanged by rigid motions) / 100 before it."""
        points = pyramid.points[0]
        ones = torch.ones((points.shape[0], 1), dtype=torch.float32, device=points.device)
        if self.geometric_input == "ones":
            return ones
        from coff.backbones.fpfh import FPFHDescriptor

        describe, n_ref = FPFHDescriptor(voxel_size=self.voxel_size), int(pyramid.lengths[0][0])
        fpfh = np.concatenate([describe(cloud.detach().cpu().numpy()) for cloud in (points[:n_ref], points[n_ref:])])
        return torch.cat([torch.from_numpy(fpfh / 100.0).to(ones), ones], dim=1)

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

    @staticmethod
    def pipeline_output(out, info: dict[str, Any] | None = None) -> PipelineOutput:
        estimate = TransformEstimate(out.estimated_transform, out.registration_success, out.registration_reason)
        return PipelineOutput(out.correspondences(), estimate, info or {})
