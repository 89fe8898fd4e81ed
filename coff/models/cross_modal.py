"""CoFF's two image stages (SPEC 5-7) as a mixin that a geometric model takes on: ``coff`` =
``CrossModalStages`` + GeoTransformer, ``coff_predator`` = ``CrossModalStages`` + Predator.

Stage 1 (input): each point's 128-d pixel-wise feature, concatenated with the constant 1, is the
backbone input (129-d). Stage 2 (superpoints): the 256-d PatchNet feature of a superpoint's image
patch is fused into its normalised geometric feature (``fusion`` plugin).

Which superpoints are fused (``select``):

* ``all_valid`` (default): every superpoint with a valid patch, ref and src independently. Uses no
  ground truth.
* ``predicted``: the paper's description; match once without fusion, fuse the superpoints of the
  predicted coarse correspondences that have patches on both sides.
* ``oracle_gt``: the official test path (SPEC 17.1): fuse the ground-truth superpoint pairs, so the
  ground truth leaks into inference. Only for parity and for measuring the leak: it needs the GT
  transform, warns, and its outputs say ``uses_ground_truth=True``.
"""

from __future__ import annotations

import inspect
import logging
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch

from coff.containers import ImagePatches, ModelInputs, PairItem, PipelineOutput, PointPyramid, TransformEstimate
from coff.cross_modal.pixel_features import extract_pixel_features
from coff.data.cameras import FragmentViews
from coff.matchers.targets import NodeCorrespondences
from coff.models.pyramid_model import GEOMETRIC_INPUTS, _config
from coff.registry import build, registry

log = logging.getLogger(__name__)

SELECTIONS = ("all_valid", "predicted", "oracle_gt")

#: ``candidates(selection) -> NodeCorrespondences``: the superpoint pairs ``predicted`` / ``oracle_gt``
#: fuse (local indices), before keeping those with patches on both sides.
PairCandidates = Callable[[str], NodeCorrespondences]


# Below this fraction of a cloud's points with a pixel feature, or of its superpoints with an image
# patch, a registration with an image model is not trusted (README: "CoFF on your own RGB-D fragments").
MIN_IMAGE_COVERAGE = 0.3


def coverage_warnings(coverage: Mapping[str, float], names: tuple[str, str]) -> list[str]:
    """One line per cloud and image stage whose coverage is below ``MIN_IMAGE_COVERAGE``."""
    warnings = []
    for side, name in zip(("ref", "src"), names):
        for stage, what in (("pixel", "points have a pixel feature"), ("patch", "superpoints have an image patch")):
            value = coverage.get(f"{side}_{stage}_coverage")
            if value is not None and value < MIN_IMAGE_COVERAGE:
                warnings.append(f"{name}: only {value:.1%} of its {what} (below {MIN_IMAGE_COVERAGE:.0%}): its cameras "
                                f"see too little of it for an image model, so the registration is not trusted; "
                                f"check the views' poses and intrinsics")
    return warnings


def _with_node_dim(fusion, node_dim: int) -> dict[str, Any]:
    """The fusion config with ``geometric_dim`` / ``output_dim`` filled in from the model where unset."""
    config = {"name": fusion} if isinstance(fusion, str) else {str(k): v for k, v in dict(_config(fusion)).items()}
    try:
        accepted = inspect.signature(registry("fusion").get(config.get("name", ""))).parameters
    except (TypeError, ValueError, LookupError):
        return config  # build() reports the bad config with the known plugin names
    for key in ("geometric_dim", "output_dim"):
        if key in accepted and config.get(key) is None:
            config[key] = int(node_dim)
    return config


class CrossModalStages:
    """The image side of a CoFF model. ``patch_encoder``: image_encoder plugin for patches
    (``lcd_patchnet``); ``fusion``: fusion plugin (``linear_concat``; ``none`` = no stage 2);
    ``select``: see the module docstring; ``pixel_features``: stage 1 on (backbone input 129-d) or off
    (the constant 1 alone; both + 33 with the model's ``input_features="fpfh"``); ``matching_radius``: of the ground-truth superpoint pairs that
    ``oracle_gt`` fuses (SPEC 8.2).

    For registering raw RGB-D fragments (``register_points``) the model also holds ``pixel_encoder``
    (image_encoder plugin; its weights come from its own checkpoint, e.g. Pri3D, not from an official
    CoFF checkpoint), ``view_selector``, ``patch_builder`` and ``depth_threshold``. Models fed
    precomputed pixel features and patches (the official data layout) need none of them.
    """

    uses_images = True
    external_weight_prefixes = ("pixel_encoder.",)  # not in official CoFF checkpoints

    def _init_cross_modal(self, patch_encoder, fusion, select: str, pixel_features: bool, matching_radius: float,
                          pixel_encoder, view_selector, patch_builder, depth_threshold: float, node_dim: int) -> None:
        """``node_dim``: the width of the superpoint features fused into; a fusion plugin taking
        ``geometric_dim`` / ``output_dim`` gets it where its config leaves them unset (null)."""
        self.matching_radius = matching_radius  # of the ground-truth superpoint pairs (SPEC 8.2), oracle_gt only
        if select not in SELECTIONS:
            raise ValueError(f"select must be one of {', '.join(SELECTIONS)}, got {select!r}")
        self.select = select
        self.pixel_features = bool(pixel_features)
        expected_input = (128 if self.pixel_features else 0) + GEOMETRIC_INPUTS[self.geometric_input]
        if self.backbone.input_dim != expected_input:
            raise ValueError(f"pixel_features={self.pixel_features} with input_features={self.geometric_input} needs a "
                             f"backbone with input_dim {expected_input}, got {self.backbone.input_dim}")
        self.fusion = build("fusion", _with_node_dim(fusion, node_dim))
        self.patch_encoder = build("image_encoder", _config(patch_encoder)) if self.fusion.uses_images else None
        self.pixel_encoder = build("image_encoder", _config(pixel_encoder)) if pixel_encoder and self.pixel_features else None
        if self.pixel_encoder is not None:
            self.pixel_encoder.requires_grad_(False)  # the pixel-wise stage is frozen (SPEC 5.1)
        self.view_selector = build("view_selector", _config(view_selector))
        self.patch_builder = build("patch_builder", _config(patch_builder))
        self.depth_threshold = depth_threshold

    def input_features(self, pyramid: PointPyramid, pixel_feats: torch.Tensor | None = None) -> torch.Tensor:
        """[pixel feature | 1] per level-0 point (SPEC 4.4, 7.1), or the constant 1 when stage 1 is off; with
        ``input_features="fpfh"`` (not official) the 1 becomes [FPFH / 100 | 1] (``PyramidModel.input_features``)."""
        geometric = super().input_features(pyramid)
        if not self.pixel_features:
            return geometric
        n = pyramid.points[0].shape[0]
        if pixel_feats is None or pixel_feats.shape != (n, 128):
            got = None if pixel_feats is None else tuple(pixel_feats.shape)
            raise ValueError(f"CoFF with pixel_features=True needs per-point pixel features of shape ({n}, 128) "
                             f"(ref rows, then src rows), got {got}")
        return torch.cat([pixel_feats.to(geometric), geometric], dim=1)

    def register_points(self, ref_points: np.ndarray, src_points: np.ndarray, names: tuple[str, str] = ("REF", "SRC"),
                        ref_views: FragmentViews | None = None, src_views: FragmentViews | None = None) -> PipelineOutput:
        """Register two raw fragments with their RGB-D views: pixel features and patches are computed
        here (SPEC 5, 6.1); no ground truth is involved."""
        if self.select == "oracle_gt":
            raise ValueError("select=oracle_gt needs the ground truth, which registration does not have; "
                             "use select=all_valid (default) or predicted")
        if ref_views is None or src_views is None:
            raise ValueError("a CoFF model registers fragments together with their RGB-D views: give the cameras "
                             "of both (ref_views / src_views, e.g. --ref-views cams.json); for geometry only "
                             "use model=geotransformer or model=predator")
        item = PairItem(scene="input", ref_id=names[0], src_id=names[1], ref_points=ref_points, src_points=src_points,
                        ref_views=ref_views, src_views=src_views)
        inputs = self.prepare(item, names)
        out = self.run(inputs.to(next(self.parameters()).device))
        coverage = self.coverage(inputs)
        output = self.pipeline_output(out, coverage)
        warnings = coverage_warnings(coverage, names)
        if not warnings:
            return output
        # Too little of the pair is seen by its cameras: the model ran on mostly geometry-only input (the
        # constant feature of unseen points, as in training), which it was not trained to register alone.
        estimate = TransformEstimate(output.estimate.transform, False, warnings[0], output.estimate.num_inliers)
        return output._replace(estimate=estimate, warnings=tuple(warnings))

    def prepare(self, item: PairItem, names: tuple[str, str] | None = None) -> ModelInputs:
        """Pyramid, pixel features (the item's precomputed ones, else computed from its views with the
        pixel encoder) and patches (from its views, undoing its augmentation), on CPU."""
        names = names or (f"{item.scene} fragment {item.ref_id}", f"{item.scene} fragment {item.src_id}")
        inputs = super().prepare(item)
        if self.pixel_features:
            parts = []
            for side, name in zip(("ref", "src"), names):
                feats, views = getattr(item, f"{side}_pixel_feats"), getattr(item, f"{side}_views")
                if feats is None:
                    if views is None or self.pixel_encoder is None:
                        raise ValueError(f"{name}: pixel_features=true needs precomputed pixel features or the "
                                         f"fragment's views and a pixel_encoder to compute them")
                    points = getattr(item, f"{side}_points")
                    if item.augmentation is not None:
                        points = item.augmentation.undo(points, side)
                    feats = extract_pixel_features(points, views, self.pixel_encoder, self.view_selector,
                                                   depth_threshold=self.depth_threshold).feats
                parts.append(torch.as_tensor(np.asarray(feats), dtype=torch.float32))
            inputs.pixel_feats = torch.cat(parts)
        if self.patch_encoder is not None:
            if item.ref_views is None or item.src_views is None:
                raise ValueError(f"{names[0]} / {names[1]}: the patch stage needs both fragments' views")
            inputs.patches = self.patch_builder(inputs.pyramid, item.ref_views, item.src_views,
                                                augmentation=item.augmentation)
        return inputs

    @staticmethod
    def pairs_with_patches(pairs: NodeCorrespondences, patches: ImagePatches,
                           num_superpoints: tuple[int, int]) -> NodeCorrespondences:
        """The superpoint pairs (local indices) whose ref and src superpoints both have a patch;
        ``num_superpoints`` = (ref, src) superpoint counts."""
        index = patches.superpoint_index.to(pairs.indices.device)
        has = torch.zeros(sum(num_superpoints), dtype=torch.bool, device=index.device)
        has[index] = True
        keep = has[pairs.indices[:, 0]] & has[pairs.indices[:, 1] + num_superpoints[0]]
        return NodeCorrespondences(pairs.indices[keep], pairs.scores[keep])

    @staticmethod
    def coverage(inputs: ModelInputs) -> dict[str, float]:
        """Fraction of points with a pixel feature (not all ones) and of superpoints with a patch."""
        info: dict[str, float] = {}
        lengths = [inputs.pyramid.lengths[0].tolist(), inputs.pyramid.lengths[-1].tolist()]
        if inputs.pixel_feats is not None:
            seen = ~(inputs.pixel_feats == 1).all(dim=1)
            info["ref_pixel_coverage"] = float(seen[:lengths[0][0]].float().mean())
            info["src_pixel_coverage"] = float(seen[lengths[0][0]:].float().mean())
        if inputs.patches is not None:
            info["ref_patch_coverage"] = int(inputs.patches.lengths[0]) / max(lengths[1][0], 1)
            info["src_patch_coverage"] = int(inputs.patches.lengths[1]) / max(lengths[1][1], 1)
        return info

    def patch_pair_targets(self, inputs: ModelInputs, gt_node_corr: NodeCorrespondences, options: Mapping[str, Any],
                           step_seed: list[int] | None) -> NodeCorrespondences | None:
        """The GT superpoint pairs of the patch loss: those with patches on both sides, at most
        ``options["num_patch_pairs"]`` drawn in training (SPEC 6.3); None without patches."""
        if inputs.patches is None:
            return None
        counts = tuple(int(n) for n in inputs.pyramid.lengths[-1])
        usable = self.pairs_with_patches(gt_node_corr, inputs.patches, counts)
        limit = options["num_patch_pairs"]
        if step_seed is not None and len(usable) > limit:
            chosen = np.sort(np.random.default_rng([*step_seed, 1]).choice(len(usable), limit, replace=False))
            chosen = torch.from_numpy(chosen).to(usable.indices.device)
            usable = NodeCorrespondences(usable.indices[chosen], usable.scores[chosen])
        return usable

    # ------------------------------------------------------------------------------------------ fusion
    def _fuse(self, ref_norm: torch.Tensor, src_norm: torch.Tensor, patches: ImagePatches | None,
              candidates: PairCandidates, fusion_pairs: NodeCorrespondences | None = None):
        """Fuse the selected superpoints' patch features into ``ref_norm`` / ``src_norm`` (normalised
        superpoint features); returns the new features and the output fields of what was fused.
        ``fusion_pairs`` (training) replaces the selection."""
        num_ref = ref_norm.shape[0]
        device = ref_norm.device
        ref_rows_of = torch.full((num_ref,), -1, dtype=torch.long, device=device)
        src_rows_of = torch.full((src_norm.shape[0],), -1, dtype=torch.long, device=device)
        n_ref_patches = 0
        if patches is not None:
            n_ref_patches = int(patches.lengths[0])
            index = patches.superpoint_index.to(device)
            ref_rows_of[index[:n_ref_patches]] = torch.arange(n_ref_patches, device=device)
            src_rows_of[index[n_ref_patches:] - num_ref] = torch.arange(index.numel() - n_ref_patches, device=device)

        pairs = torch.zeros((0, 2), dtype=torch.long, device=device)
        overlaps = torch.zeros((0,), dtype=torch.float32, device=device)
        selection = self.select if fusion_pairs is None else "given_pairs"
        if selection == "all_valid":
            ref_nodes = torch.nonzero(ref_rows_of >= 0, as_tuple=True)[0]
            src_nodes = torch.nonzero(src_rows_of >= 0, as_tuple=True)[0]
        else:
            if selection == "given_pairs":
                found = fusion_pairs
            else:
                if selection == "oracle_gt":
                    log.warning("select=oracle_gt: superpoint fusion uses the ground truth (SPEC 17.1); the results "
                                "measure the official leaky test path, not a registration that could run without GT")
                found = candidates(selection)
            both = (ref_rows_of[found.indices[:, 0]] >= 0) & (src_rows_of[found.indices[:, 1]] >= 0)
            pairs, overlaps = found.indices[both], found.scores[both]
            if selection == "predicted":
                overlaps = torch.zeros((0,), dtype=torch.float32, device=device)
            ref_nodes, src_nodes = pairs[:, 0], pairs[:, 1]

        ref_rows, src_rows = ref_rows_of[ref_nodes], src_rows_of[src_nodes]
        if self.patch_encoder is not None and patches is not None and (ref_nodes.numel() or src_nodes.numel()):
            images = patches.images.to(device)
            ref_patch_feats = self.patch_encoder.encode(images[:n_ref_patches][ref_rows])
            src_patch_feats = self.patch_encoder.encode(images[n_ref_patches:][src_rows])
        else:
            ref_nodes, src_nodes = ref_nodes[:0], src_nodes[:0]
            ref_rows, src_rows = ref_rows[:0], src_rows[:0]
            ref_patch_feats = src_patch_feats = ref_norm.new_zeros((0, 256))
        ref_fused = self.fusion(ref_norm, ref_nodes, ref_patch_feats)
        src_fused = self.fusion(src_norm, src_nodes, src_patch_feats)
        extras = dict(
            ref_feats_c_prefusion=ref_norm, src_feats_c_prefusion=src_norm,
            fused_ref_nodes=ref_nodes, fused_src_nodes=src_nodes, ref_patch_rows=ref_rows, src_patch_rows=src_rows,
            ref_patch_feats=ref_patch_feats, src_patch_feats=src_patch_feats,
            ref_mlp_input=ref_fused.mlp_input, src_mlp_input=src_fused.mlp_input,
            ref_feats_c_fuse=ref_fused.fused, src_feats_c_fuse=src_fused.fused,
            fusion_pairs=pairs, fusion_pair_overlaps=overlaps,
            selection=selection, uses_ground_truth=selection in ("oracle_gt", "given_pairs"),
        )
        return ref_fused.feats, src_fused.feats, extras
