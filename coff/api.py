"""Inference API: register one pair of point clouds with any composed pipeline.

    import coff
    result = coff.register("ref.ply", "src.ply")                       # classical FPFH + RANSAC
    result = coff.register(ref, src, checkpoint="geotransformer-3dmatch.pth.tar")   # learned
    result.transform   # 4x4 float64, maps src into ref's frame

No ground truth is needed or used; learned models always run in eval mode.
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import yaml
from omegaconf import DictConfig, OmegaConf

from coff.config import ConfigError, compose
from coff.containers import Correspondences, RegistrationResult, TransformEstimate
from coff.data.cameras import FragmentViews
from coff.data.io import PointCloudError, read_points, validate_points, voxel_downsample
from coff.registry import build, check_config, registry

PointsLike = str | Path | np.ndarray

# The model coff register uses when both clouds come with their RGB-D views and no model is chosen:
# the project's CPU-trained CoFF (docs/results.md); without views the default is FPFH + RANSAC.
DEFAULT_IMAGE_MODEL = Path(__file__).resolve().parent / "weights" / "coff_mini_synthetic.pth"


def _model_choice(overrides: Sequence[str]) -> str | None:
    """The model an override picks (``model=NAME``), if any; ``model.KEY=...`` only sets its keys."""
    choices = [o.split("=", 1)[1] for o in overrides if o.split("=", 1)[0].lstrip("+~") == "model" and "=" in o]
    return choices[-1] if choices else None


def _chooses_model(overrides: Sequence[str]) -> bool:
    return _model_choice(overrides) is not None


# Keys of the register config that are not model settings.
_RUN_KEYS = ("model", "checkpoint", "device", "voxelize", "dataset", "hydra")


def pipeline_config(overrides: Sequence[str] = (), checkpoint: str | Path | None = None,
                    config_name: str = "register") -> DictConfig:
    """The composed ``register`` config (or ``config_name``, one that holds it: ``eval``). A coff
    checkpoint that carries its model config (``coff train`` writes one) defines the model, unless the overrides pick another model: overrides of
    its keys (``model.KEY=VALUE``) and of its stages (``estimator=svd``, ``estimator.KEY=VALUE``)
    apply on top, so ``model=<its own name>`` keeps the checkpoint's config. Any other checkpoint
    without an explicit ``model=`` selects the learned GeoTransformer model."""
    from coff.checkpoints import embedded_config

    overrides = list(overrides)
    embedded = embedded_config(checkpoint) if checkpoint is not None else None
    choice = _model_choice(overrides)
    own_model = embedded is not None and choice in (None, embedded.get("name"))
    if embedded is not None and embedded.get("name") not in registry("model"):
        raise ConfigError(f"checkpoint {checkpoint}: its model config names model '{embedded.get('name')}', which is "
                          f"not a known model ({', '.join(registry('model').names())}); is a plugin missing?")
    if checkpoint is not None and choice is None:
        overrides.append(f"model={embedded['name']}" if embedded else "model=geotransformer")
    # model.KEY overrides of a checkpoint's own model apply to its config, not to the preset's
    # (whose stages are interpolations that Hydra does not let an override reach into)
    cfg = compose(config_name, [o for o in overrides if not (own_model and o.lstrip("+~").startswith("model."))])
    if own_model:
        model = OmegaConf.create(embedded)
        for override in overrides:
            key = override.split("=", 1)[0].lstrip("+~")
            group = key.split(".", 1)[0]
            if key.startswith("model."):
                OmegaConf.update(model, key[len("model."):], yaml.safe_load(override.split("=", 1)[1]), force_add=True)
            elif group not in _RUN_KEYS and group in model and group in cfg:  # a stage the user swapped or set
                value = OmegaConf.select(cfg, key)
                value = OmegaConf.to_container(value, resolve=True) if isinstance(value, DictConfig) else value
                OmegaConf.update(model, key, value, force_add=True, merge=False)
        cfg.model = model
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
                f"model '{cfg.model.name}' is learned and needs weights: pass --checkpoint PATH (a model.pth that "
                f"`coff train` wrote, an official checkpoint, or for model=coff the shipped {DEFAULT_IMAGE_MODEL.name})"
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
    check_dataset_config(cfg)
    check_config("model", cfg.model)
    model = build_pipeline(cfg, resolve_device(device or cfg.get("device")))
    return cfg, model, build_dataset(cfg, overrides, getattr(model, "uses_images", False))


def check_dataset_config(cfg: DictConfig) -> None:
    """``cfg.dataset`` has every required key (``???``) set."""
    missing = sorted(OmegaConf.missing_keys(cfg.dataset))
    if missing:
        raise ConfigError(f"dataset '{cfg.dataset.name}' needs {', '.join(f'dataset.{k}' for k in missing)}: pass "
                          + " ".join(f"dataset.{k}=..." for k in missing))


def build_dataset(cfg: DictConfig, overrides: Sequence[str], model_uses_images: bool):
    """The dataset plugin of ``cfg.dataset``; for a model that reads no images it loads no image
    data unless the ``overrides`` set ``dataset.pixel_features`` / ``dataset.views``."""
    if not model_uses_images:
        given = {o.split("=", 1)[0] for o in overrides}
        for key in ("pixel_features", "views"):
            if key in cfg.dataset and f"dataset.{key}" not in given:
                cfg.dataset[key] = False
    return build("dataset", cfg.dataset)


def _load(points: PointsLike, name: str) -> tuple[np.ndarray, str]:
    """float64 points: a georeferenced cloud keeps its millimetres until it is moved to a local frame."""
    if isinstance(points, (str, Path)):
        return read_points(points, dtype=np.float64), str(points)
    return validate_points(np.asarray(points), name, dtype=np.float64), name


def _load_views(views: FragmentViews | str | Path | None, name: str) -> FragmentViews | None:
    if views is None:
        return None
    return views if isinstance(views, FragmentViews) else FragmentViews.from_json(views)


def _config_voxel_size(cfg: DictConfig) -> float | None:
    model = cfg.model
    value = model.get("voxel_size", None)
    if value is None and isinstance(model.get("pyramid", None), DictConfig):
        value = model.pyramid.get("voxel_size", None)
    return None if value is None else float(value)


@dataclass(frozen=True)
class LocalFrame:
    """Each cloud moved to its own local frame (its float64 centroid at the origin): models work in
    float32, which has ~6 cm resolution at 1e6 m, so georeferenced (UTM) scans lose their geometry
    unless moved first. ``to_input_frame`` composes a local estimate back."""

    ref_origin: np.ndarray
    src_origin: np.ndarray

    @classmethod
    def of(cls, ref_points: np.ndarray, src_points: np.ndarray) -> LocalFrame:
        """Origins at the centroids rounded to whole metres: a cloud moved by whole metres then gets
        bit-identical local coordinates (float64 holds p + offset exactly), so the same result."""
        return cls(np.round(ref_points.mean(axis=0, dtype=np.float64)), np.round(src_points.mean(axis=0, dtype=np.float64)))

    def to_input_frame(self, local_transform: np.ndarray) -> np.ndarray:
        """T = move(+ref_origin) @ T_local @ move(-src_origin)."""
        transform = np.array(local_transform, dtype=np.float64)
        transform[:3, 3] = transform[:3, 3] + self.ref_origin - transform[:3, :3] @ self.src_origin
        return transform


def register(ref: PointsLike, src: PointsLike, *, checkpoint: str | Path | None = None, overrides: Sequence[str] = (),
             device: str | torch.device | None = None, voxelize: bool | None = None,
             inlier_threshold: float | None = None, ref_views: FragmentViews | str | Path | None = None,
             src_views: FragmentViews | str | Path | None = None,
             progress: Callable[[str], None] | None = None) -> RegistrationResult:
    """Estimate the transform mapping ``src`` into ``ref``'s frame.

    ``ref``/``src``: file paths (.ply, .pcd, .npy, .npz, .pth) or (N, 3) arrays, in metres; any offset
    (e.g. UTM coordinates) is fine: each cloud is registered in a local frame around its centroid
    (float64) and the transform composed back. ``overrides``: Hydra overrides of the ``register``
    config (``model=...``, ``estimator=svd``, ...). ``voxelize``: voxel-downsample the inputs to the
    model's voxel size first (default from the config: on). ``inlier_threshold``: residual below which
    a correspondence counts as inlier in the result (default: the estimator's own threshold).
    ``ref_views``/``src_views``: the RGB-D views of each cloud for image-based models (``model=coff``),
    as ``FragmentViews`` or a cameras JSON file (see ``FragmentViews.from_json``). With views and
    neither a checkpoint nor ``model=`` given, the shipped CoFF model (``DEFAULT_IMAGE_MODEL``)
    registers them. ``progress``: called with a line per stage (the CLI prints them).

    Everything a user can get wrong (files, views, config values) is checked before the model loads.
    """
    say = progress or (lambda message: None)
    timings: dict[str, float] = {}
    start = time.perf_counter()
    if checkpoint is None and not _chooses_model(overrides) and (ref_views is not None or src_views is not None):
        if not DEFAULT_IMAGE_MODEL.is_file():
            raise ConfigError(f"the default image model {DEFAULT_IMAGE_MODEL} is missing from this installation; "
                              f"pass --checkpoint and model=coff")
        checkpoint = DEFAULT_IMAGE_MODEL
    cfg = pipeline_config(overrides, checkpoint)
    check_config("model", cfg.model)
    device = resolve_device(device or cfg.get("device"))
    images = uses_images(cfg.model)
    if not images and (ref_views is not None or src_views is not None):
        raise ConfigError(f"model '{cfg.model.name}' does not use images, so the camera views cannot be used "
                          f"(model=coff and model=coff_predator do)")
    # what register_points gets besides the clouds: the views (image models), the input frames' origins
    extra = {"ref_views": _load_views(ref_views, "REF"), "src_views": _load_views(src_views, "SRC")} if images else {}
    if images and any(v is None for v in extra.values()):
        side = "REF" if extra["ref_views"] is None else "SRC"
        raise ConfigError(f"{side}: no camera views given; model '{cfg.model.name}' uses images and needs the views "
                          f"of both clouds (--ref-views / --src-views)")
    ref_points, ref_name = _load(ref, "REF")
    src_points, src_name = _load(src, "SRC")
    voxel_size = _config_voxel_size(cfg)
    for points, name in ((ref_points, ref_name), (src_points, src_name)):
        validate_points(points, name, voxel_size=voxel_size, dtype=np.float64)
    say(f"read {ref_name} ({len(ref_points):,} points) and {src_name} ({len(src_points):,} points)")

    frame = LocalFrame.of(ref_points, src_points)
    ref_local = (ref_points - frame.ref_origin).astype(np.float32)
    src_local = (src_points - frame.src_origin).astype(np.float32)
    if images:
        extra = {"ref_views": extra["ref_views"].shifted(frame.ref_origin),
                 "src_views": extra["src_views"].shifted(frame.src_origin)}
    say(f"building model '{cfg.model.name}'" + (f" with {checkpoint}" if checkpoint is not None else ""))
    pipeline = build_pipeline(cfg, device)
    voxel_size = float(pipeline.voxel_size)
    if cfg.voxelize if voxelize is None else voxelize:
        counts = len(ref_local), len(src_local)
        ref_local, src_local = voxel_downsample(ref_local, voxel_size), voxel_downsample(src_local, voxel_size)
        say(f"voxel downsampling at {voxel_size:g} m: {counts[0]:,} -> {len(ref_local):,} and "
            f"{counts[1]:,} -> {len(src_local):,} points")
        for points, name, before in ((ref_local, ref_name, counts[0]), (src_local, src_name, counts[1])):
            validate_points(points, name, min_points=getattr(pipeline, "min_points", 3), before_voxelizing=before,
                            voxel_size_used=voxel_size)
    timings["load"] = time.perf_counter() - start

    say(f"registering with '{cfg.model.name}' on {device.type}")
    start = time.perf_counter()
    if "input_origins" in inspect.signature(pipeline.register_points).parameters:
        extra["input_origins"] = (-frame.ref_origin, -frame.src_origin)
    with torch.no_grad():
        out = pipeline.register_points(ref_local, src_local, names=(ref_name, src_name), **extra)
    timings["register"] = time.perf_counter() - start
    say(f"registered in {timings['register']:.1f} s")
    threshold = float(inlier_threshold if inlier_threshold is not None else pipeline.estimator.inlier_threshold)
    result = make_result(out.correspondences, out.estimate, ref_local, src_local, threshold, str(cfg.model.name),
                         timings, frame)
    result.info.update(out.info)
    result.warnings.extend(out.warnings)
    return result


def uses_images(model_cfg: DictConfig) -> bool:
    """Whether the configured model reads images (its class says so), without building it."""
    return bool(getattr(registry("model").get(model_cfg.name), "uses_images", False))


def make_result(corr: Correspondences, estimate: TransformEstimate, ref_points: np.ndarray, src_points: np.ndarray,
                threshold: float, pipeline: str, timings: dict[str, float],
                frame: LocalFrame | None = None) -> RegistrationResult:
    """The result of a registration computed in ``frame`` (local coordinates; None: the input frame):
    inliers, fitness and RMSE are measured there, the transform and correspondences are given back
    in the input frame."""
    import open3d as o3d

    local = estimate.transform.detach().cpu().double().numpy()
    ref_c = corr.ref_points.detach().cpu().double().numpy()
    src_c = corr.src_points.detach().cpu().double().numpy()
    success, reason = bool(estimate.success), estimate.reason
    if not np.isfinite(local).all():
        success, reason = False, "the estimated transform is not finite"
        local = np.eye(4)
    residuals = np.linalg.norm(ref_c - (src_c @ local[:3, :3].T + local[:3, 3]), axis=1)
    num_inliers = int(np.count_nonzero(residuals < threshold))
    if success and num_inliers < 3:
        success, reason = False, f"only {num_inliers} correspondences are inliers of the estimate (need >= 3)"

    def cloud(points):
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))

    evaluation = o3d.pipelines.registration.evaluate_registration(cloud(src_points), cloud(ref_points), threshold, local)
    transform = local if frame is None else frame.to_input_frame(local)
    if frame is not None:
        ref_c, src_c = ref_c + frame.ref_origin, src_c + frame.src_origin
    return RegistrationResult(
        transform=transform, success=success, reason=reason if not success else (reason or "ok"),
        ref_corr_points=ref_c, src_corr_points=src_c,
        corr_scores=corr.scores.detach().cpu().numpy().astype(np.float32),
        num_inliers=num_inliers, inlier_ratio=num_inliers / max(len(corr), 1),
        fitness=float(evaluation.fitness), inlier_rmse=float(evaluation.inlier_rmse),
        inlier_threshold=threshold, pipeline=pipeline, timings=timings,
    )


__all__ = ["LocalFrame", "register", "uses_images", "pipeline_config", "build_pipeline", "make_result", "PointCloudError"]
