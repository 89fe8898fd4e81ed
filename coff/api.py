"""Inference API: register one pair of point clouds with any composed pipeline.

    import coff
    result = coff.register("ref.ply", "src.ply")                       # classical FPFH + RANSAC
    result = coff.register(ref, src, checkpoint="geotransformer-3dmatch.pth.tar")   # learned
    result.transform   # 4x4 float64, maps src into ref's frame

No ground truth is needed or used; learned models always run in eval mode.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import yaml
from omegaconf import DictConfig, OmegaConf

from coff.config import ConfigError, compose
from coff.containers import Correspondences, RegistrationResult, TransformEstimate
from coff.data.cameras import FragmentViews
from coff.data.io import PointCloudError, read_points, validate_points, voxel_downsample
from coff.registry import build

PointsLike = str | Path | np.ndarray

# The model coff register uses when both clouds come with their RGB-D views and no model is chosen:
# the project's CPU-trained CoFF (docs/results.md); without views the default is FPFH + RANSAC.
DEFAULT_IMAGE_MODEL = Path(__file__).resolve().parent / "weights" / "coff_mini_synthetic.pth"


def _chooses_model(overrides: Sequence[str]) -> bool:
    """Whether the overrides pick the model (``model=...``), not only set its keys."""
    return any(o.split("=", 1)[0].lstrip("+~") == "model" for o in overrides)


def pipeline_config(overrides: Sequence[str] = (), checkpoint: str | Path | None = None) -> DictConfig:
    """The composed ``register`` config. A coff checkpoint that carries its model config (``coff
    train`` writes one) defines the model, with ``model.KEY=VALUE`` overrides applied on top; any
    other checkpoint without an explicit ``model=`` selects the learned GeoTransformer model."""
    from coff.checkpoints import embedded_config

    overrides = list(overrides)
    chosen = _chooses_model(overrides)
    embedded = embedded_config(checkpoint) if checkpoint is not None else None
    if checkpoint is not None and not chosen:
        overrides.append(f"model={embedded['name']}" if embedded else "model=geotransformer")
    cfg = compose("register", overrides)
    if embedded is not None and not chosen:
        cfg.model = OmegaConf.create(embedded)
        for override in overrides:
            key, _, value = override.partition("=")
            if key.startswith("model."):
                OmegaConf.update(cfg, key, yaml.safe_load(value), force_add=True)
    if checkpoint is not None:
        OmegaConf.update(cfg, "checkpoint", str(checkpoint))
    return cfg


def resolve_device(device: str | torch.device | None) -> torch.device:
    device = torch.device(device or "cpu")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device 'cuda' was requested but no CUDA device is available (use --device cpu)")
    return device


def build_pipeline(cfg: DictConfig, device: torch.device, require_weights: bool = True):
    """Instantiate ``cfg.model`` and load ``cfg.checkpoint`` into it when it has weights
    (``require_weights=False`` keeps a learned model's seeded initial weights when there is none)."""
    pipeline = build("model", cfg.model)
    if isinstance(pipeline, torch.nn.Module):
        if cfg.get("checkpoint") is None and not require_weights:
            return pipeline.to(device).eval()
        if cfg.get("checkpoint") is None:
            raise ConfigError(
                f"model '{cfg.model.name}' is learned and needs weights: pass --checkpoint PATH (e.g. an official "
                f"GeoTransformer 3DMatch checkpoint); coff ships no pretrained weights yet"
            )
        from coff.checkpoints import load_checkpoint

        load_checkpoint(pipeline, cfg.checkpoint)
        pipeline.to(device).eval()
    elif cfg.get("checkpoint") is not None:
        raise ConfigError(f"model '{cfg.model.name}' has no weights, so checkpoint={cfg.checkpoint} cannot be used")
    return pipeline


def pipeline_and_dataset(dataset: str, overrides: Sequence[str] = (), checkpoint: str | Path | None = None,
                         device: str | torch.device | None = None):
    """``(cfg, model, dataset)`` for running a model over a dataset plugin (``coff eval`` and the
    tools): the ``register`` config with ``+dataset=NAME`` and the overrides, the model with its
    weights on ``device`` (default: the config's), and the dataset. A geometry-only model does not
    load the dataset's image data unless ``dataset.pixel_features`` / ``dataset.views`` say so."""
    cfg = pipeline_config([f"+dataset={dataset}", *overrides], checkpoint)
    model = build_pipeline(cfg, resolve_device(device or cfg.get("device")))
    if not getattr(model, "uses_images", False):
        given = {o.split("=", 1)[0] for o in overrides}
        for key in ("pixel_features", "views"):
            if key in cfg.dataset and f"dataset.{key}" not in given:
                cfg.dataset[key] = False
    return cfg, model, build("dataset", cfg.dataset)


def _load(points: PointsLike, name: str) -> tuple[np.ndarray, str]:
    if isinstance(points, (str, Path)):
        return read_points(points), str(points)
    return validate_points(np.asarray(points), name), name


def _load_views(views: FragmentViews | str | Path | None, name: str) -> FragmentViews:
    if views is None:
        raise ConfigError(f"{name}: no camera views given; image-based models need the views of both clouds")
    return views if isinstance(views, FragmentViews) else FragmentViews.from_json(views)


def register(ref: PointsLike, src: PointsLike, *, checkpoint: str | Path | None = None, overrides: Sequence[str] = (),
             device: str | torch.device | None = None, voxelize: bool | None = None,
             inlier_threshold: float | None = None, ref_views: FragmentViews | str | Path | None = None,
             src_views: FragmentViews | str | Path | None = None) -> RegistrationResult:
    """Estimate the transform mapping ``src`` into ``ref``'s frame.

    ``ref``/``src``: file paths (.ply, .pcd, .npy, .npz, .pth) or (N, 3) arrays. ``overrides``: Hydra
    overrides of the ``register`` config (``model=...``, ``estimator=svd``, ...). ``voxelize``: voxel-
    downsample the inputs to the model's voxel size first (default from the config: on).
    ``inlier_threshold``: residual below which a correspondence counts as inlier in the result
    (default: the estimator's own threshold). ``ref_views``/``src_views``: the RGB-D views of each
    cloud for image-based models (``model=coff``), as ``FragmentViews`` or a cameras JSON file (see
    ``FragmentViews.from_json``). With views and neither a checkpoint nor ``model=`` given, the shipped
    CoFF model (``DEFAULT_IMAGE_MODEL``) registers them.
    """
    timings: dict[str, float] = {}
    start = time.perf_counter()
    if checkpoint is None and not _chooses_model(overrides) and (ref_views is not None or src_views is not None):
        if not DEFAULT_IMAGE_MODEL.is_file():
            raise ConfigError(f"the default image model {DEFAULT_IMAGE_MODEL} is missing from this installation; "
                              f"pass --checkpoint and model=coff")
        checkpoint = DEFAULT_IMAGE_MODEL
    cfg = pipeline_config(overrides, checkpoint)
    device = resolve_device(device or cfg.get("device"))
    pipeline = build_pipeline(cfg, device)
    views = {}
    if getattr(pipeline, "uses_images", False):
        views = {"ref_views": _load_views(ref_views, "REF"), "src_views": _load_views(src_views, "SRC")}
    elif ref_views is not None or src_views is not None:
        raise ConfigError(f"model '{cfg.model.name}' does not use images, so the camera views cannot be used "
                          f"(model=coff and model=coff_predator do)")
    voxel_size = float(pipeline.voxel_size)
    ref_points, ref_name = _load(ref, "REF")
    src_points, src_name = _load(src, "SRC")
    for points, name in ((ref_points, ref_name), (src_points, src_name)):
        validate_points(points, name, voxel_size=voxel_size)
    if cfg.voxelize if voxelize is None else voxelize:
        ref_points, src_points = voxel_downsample(ref_points, voxel_size), voxel_downsample(src_points, voxel_size)
    timings["load"] = time.perf_counter() - start

    start = time.perf_counter()
    with torch.no_grad():
        out = pipeline.register_points(ref_points, src_points, names=(ref_name, src_name), **views)
    timings["register"] = time.perf_counter() - start
    threshold = float(inlier_threshold if inlier_threshold is not None else pipeline.estimator.inlier_threshold)
    result = make_result(out.correspondences, out.estimate, ref_points, src_points, threshold, str(cfg.model.name), timings)
    result.info.update(out.info)
    return result


def make_result(corr: Correspondences, estimate: TransformEstimate, ref_points: np.ndarray, src_points: np.ndarray,
                threshold: float, pipeline: str, timings: dict[str, float]) -> RegistrationResult:
    import open3d as o3d

    transform = estimate.transform.detach().cpu().double().numpy()
    ref_c = corr.ref_points.detach().cpu().double().numpy()
    src_c = corr.src_points.detach().cpu().double().numpy()
    success, reason = bool(estimate.success), estimate.reason
    if not np.isfinite(transform).all():
        success, reason = False, "the estimated transform is not finite"
        transform = np.eye(4)
    residuals = np.linalg.norm(ref_c - (src_c @ transform[:3, :3].T + transform[:3, 3]), axis=1)
    num_inliers = int(np.count_nonzero(residuals < threshold))
    if success and num_inliers < 3:
        success, reason = False, f"only {num_inliers} correspondences are inliers of the estimate (need >= 3)"

    def cloud(points):
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))

    evaluation = o3d.pipelines.registration.evaluate_registration(cloud(src_points), cloud(ref_points), threshold, transform)
    return RegistrationResult(
        transform=transform, success=success, reason=reason if not success else (reason or "ok"),
        ref_corr_points=ref_c.astype(np.float32), src_corr_points=src_c.astype(np.float32),
        corr_scores=corr.scores.detach().cpu().numpy().astype(np.float32),
        num_inliers=num_inliers, inlier_ratio=num_inliers / max(len(corr), 1),
        fitness=float(evaluation.fitness), inlier_rmse=float(evaluation.inlier_rmse),
        inlier_threshold=threshold, pipeline=pipeline, timings=timings,
    )


__all__ = ["register", "pipeline_config", "build_pipeline", "make_result", "PointCloudError"]
