"""Small typed containers the pipeline stages pass to each other.

Conventions (SPEC 1): ``ref`` is the fixed cloud, ``src`` the moving one; every transform maps src
into ref's frame (``p_ref = R p_src + t``). "Stacked" tensors hold the ref rows first, then src rows.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch


def _map_tensors(obj, fn):
    """Apply ``fn`` to every tensor field (also inside lists) of a dataclass, returning a copy."""
    changes = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, torch.Tensor):
            changes[f.name] = fn(value)
        elif isinstance(value, list) and value and isinstance(value[0], torch.Tensor):
            changes[f.name] = [fn(v) for v in value]
    return dataclasses.replace(obj, **changes)


# Predator's collate output names of the pyramid arrays -> ours
_PREDATOR_NAMES = {"stack_lengths": "lengths", "pools": "subsampling", "upsamples": "upsampling"}


@dataclass
class PointPyramid:
    """The stacked multi-level point pyramid of one ref/src pair (SPEC 3.3).

    ``points[i]`` is ``(N_i, 3)`` float32 with ``lengths[i] = [N_ref, N_src]``. Index tensors hold
    *global* indices into the stacked support level, padded with the number of stacked support
    points: ``neighbors[i]`` (level i -> level i), ``subsampling[i]`` (level i+1 -> level i),
    ``upsampling[i]`` (level i -> level i+1).
    """

    points: list[torch.Tensor]
    lengths: list[torch.Tensor]
    neighbors: list[torch.Tensor]
    subsampling: list[torch.Tensor]
    upsampling: list[torch.Tensor]

    def __post_init__(self):
        n = len(self.points)
        if not (len(self.lengths) == len(self.neighbors) == n and len(self.subsampling) == len(self.upsampling) == n - 1):
            raise ValueError(
                f"inconsistent pyramid: {n} point levels, {len(self.lengths)} lengths, {len(self.neighbors)} neighbor "
                f"lists, {len(self.subsampling)} subsampling and {len(self.upsampling)} upsampling lists "
                f"(expected n, n, n-1, n-1)"
            )

    @property
    def num_levels(self) -> int:
        return len(self.points)

    def num_ref(self, level: int) -> int:
        return int(self.lengths[level][0])

    def split(self, level: int, stacked: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Split a stacked per-point tensor of ``level`` into its ref and src parts."""
        n = self.num_ref(level)
        return stacked[:n], stacked[n:]

    def ref_points(self, level: int) -> torch.Tensor:
        return self.split(level, self.points[level])[0]

    def src_points(self, level: int) -> torch.Tensor:
        return self.split(level, self.points[level])[1]

    def to(self, device: torch.device | str) -> PointPyramid:
        return _map_tensors(self, lambda t: t.to(device))

    def swapped(self) -> PointPyramid:
        """The same pyramid stacked the other way round ([src; ref]): every level's two blocks of rows
        exchanged and every index re-pointed (padding stays padding). Each cloud is subsampled and
        searched on its own, so this equals building the pyramid with the clouds in swapped order."""
        sizes = [(int(n[0]), int(n[1])) for n in self.lengths]

        def rows(level: int, t: torch.Tensor) -> torch.Tensor:
            first = sizes[level][0]
            return torch.cat([t[first:], t[:first]])

        def indices(level: int, t: torch.Tensor) -> torch.Tensor:
            first, second = sizes[level]
            return torch.where(t < first, t + second, torch.where(t < first + second, t - first, t))

        last = len(self.points) - 1
        return PointPyramid(
            points=[rows(i, p) for i, p in enumerate(self.points)],
            lengths=[n.flip(0) for n in self.lengths],
            neighbors=[rows(i, indices(i, t)) for i, t in enumerate(self.neighbors)],
            subsampling=[rows(i + 1, indices(i, t)) for i, t in enumerate(self.subsampling[:last])],
            upsampling=[rows(i, indices(i + 1, t)) for i, t in enumerate(self.upsampling[:last])],
        )

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The layout of the official collate output, as in the fixtures' ``pyramid.npz``."""
        arrays: dict[str, np.ndarray] = {}
        for name in ("points", "lengths", "neighbors", "subsampling", "upsampling"):
            for i, t in enumerate(getattr(self, name)):
                arrays[f"{name}_{i}"] = t.detach().cpu().numpy()
        return arrays

    @classmethod
    def from_arrays(cls, arrays, source: str = "pyramid arrays") -> PointPyramid:
        """Read the ``points_i`` / ``lengths_i`` / ``neighbors_i`` / ... layout (e.g. a fixture's pyramid.npz),
        or Predator's collate names (``stack_lengths_i``, ``pools_i``, ``upsamples_i``; stacked as that
        pair is, [src; tgt] for Predator's fixtures: see ``swapped``)."""
        keys = set(arrays.keys())
        if "stack_lengths_0" in keys:
            renamed = {}
            for key in keys:
                name, _, level = key.rpartition("_")
                ours = _PREDATOR_NAMES.get(name, name)
                renamed[f"{ours}_{level}" if level.isdigit() else key] = arrays[key]
            arrays, keys = renamed, set(renamed)
        num_levels = 0
        while f"points_{num_levels}" in keys:
            num_levels += 1
        if num_levels == 0:
            raise ValueError(f"{source}: no 'points_0' array; found keys {sorted(keys)}")
        lists: dict[str, list[torch.Tensor]] = {}
        for name, count in (("points", num_levels), ("lengths", num_levels), ("neighbors", num_levels),
                            ("subsampling", num_levels - 1), ("upsampling", num_levels - 1)):
            missing = [f"{name}_{i}" for i in range(count) if f"{name}_{i}" not in keys]
            if missing:
                raise ValueError(f"{source}: missing arrays {missing} for a {num_levels}-level pyramid")
            dtype = torch.float32 if name == "points" else torch.long
            lists[name] = [torch.from_numpy(np.ascontiguousarray(arrays[f"{name}_{i}"])).to(dtype) for i in range(count)]
        return cls(**lists)


@dataclass
class PixelFeatures:
    """Per-point pixel-wise image features of one fragment (CoFF stage 1, SPEC 5).

    ``feats`` (N, C) float32: the selected view's feature per point, all ones where no view sees the
    point; ``valid_index`` (M,) int64: ascending indices of the points seen by at least one view.
    """

    feats: torch.Tensor
    valid_index: torch.Tensor

    def __post_init__(self):
        if self.feats.ndim != 2:
            raise ValueError(f"pixel features must be (N, C), got shape {tuple(self.feats.shape)}")
        if self.valid_index.ndim != 1:
            raise ValueError(f"valid_index must be 1-D, got shape {tuple(self.valid_index.shape)}")

    @property
    def coverage(self) -> float:
        """Fraction of points with a pixel feature."""
        return int(self.valid_index.numel()) / max(int(self.feats.shape[0]), 1)


@dataclass
class ImagePatches:
    """64x64 RGB image patches of the superpoints that got one (CoFF stage 2, SPEC 6.1).

    ``images`` (P, 64, 64, 3) float32 in [0, 1], ref patches first; ``superpoint_index`` (P,) the
    *stacked* superpoint index of each (src ones offset by the number of ref superpoints);
    ``lengths`` (2,) = [ref patches, src patches]. ``views`` (P,) and ``boxes`` (P, 4) = (u0, v0, u1,
    v1) record where each patch was cut from (for inspection).
    """

    images: torch.Tensor
    superpoint_index: torch.Tensor
    lengths: torch.Tensor
    views: torch.Tensor | None = None
    boxes: torch.Tensor | None = None

    def __post_init__(self):
        p = self.superpoint_index.shape[0]
        if self.images.ndim != 4 or self.images.shape[0] != p or self.images.shape[-1] != 3:
            raise ValueError(f"patches must be (P, H, W, 3) with P = {p} superpoint indices, got {tuple(self.images.shape)}")
        if int(self.lengths.sum()) != p:
            raise ValueError(f"patch lengths {self.lengths.tolist()} do not add up to {p} patches")

    def to(self, device: torch.device | str) -> ImagePatches:
        return _map_tensors(self, lambda t: t.to(device))


@dataclass(frozen=True)
class Augmentation:
    """What training augmentation did to a pair's points, so that image projection can undo it
    (SPEC 3.2, 6.1 step 2): cloud ``cloud`` ("ref" or "src") was rotated as ``X <- X R_a^T`` (row
    vectors, ``rotation`` = R_a), and both clouds were scaled by ``scale`` (the paper's variant; 1 in
    the official one). Noise is not undone."""

    rotation: np.ndarray
    cloud: str
    scale: float = 1.0

    def __post_init__(self):
        if self.cloud not in ("ref", "src"):
            raise ValueError(f"augmentation cloud must be 'ref' or 'src', got {self.cloud!r}")
        rotation = np.asarray(self.rotation, dtype=np.float64)
        if rotation.shape != (3, 3):
            raise ValueError(f"augmentation rotation must be 3x3, got shape {rotation.shape}")
        object.__setattr__(self, "rotation", rotation)

    @classmethod
    def from_official(cls, aug_rotation, aug_src: float) -> Augmentation:
        """From OFF's dataset keys: the ref cloud was rotated iff ``aug_src > 0.5``."""
        return cls(aug_rotation, "ref" if aug_src > 0.5 else "src")

    def undo(self, points: np.ndarray, cloud: str) -> np.ndarray:
        """``points`` of ``cloud`` back in its fragment frame. OFF multiplies by R_a in float32."""
        if self.scale != 1.0:
            points = points / np.float32(self.scale)
        if cloud == self.cloud:
            points = points @ self.rotation.astype(np.float32)
        return points


@dataclass
class ModelInputs:
    """A pair prepared for a learned model: its pyramid, and for CoFF the stacked [ref; src] pixel
    features and the superpoint patches. ``transform`` (4x4, src->ref) is the ground truth, for
    training targets, metrics and the ``oracle_gt`` mode only — never read by inference."""

    pyramid: PointPyramid
    pixel_feats: torch.Tensor | None = None
    patches: ImagePatches | None = None
    transform: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> ModelInputs:
        return ModelInputs(self.pyramid.to(device),
                           None if self.pixel_feats is None else self.pixel_feats.to(device),
                           None if self.patches is None else self.patches.to(device),
                           None if self.transform is None else self.transform.to(device))


@dataclass
class PairItem:
    """One registration pair as every dataset plugin yields it (cf. SPEC 2.5).

    ``transform`` (4x4 float64) maps src into ref (``None`` when unknown); ``ref_pixel_feats`` /
    ``src_pixel_feats`` (N, 128) are precomputed pixel features when the dataset has them; the views
    (``FragmentViews``) let the image stages compute features and patches from the frames;
    ``augmentation`` records what training augmentation did (``None``: nothing).
    """

    scene: str
    ref_id: int | str
    src_id: int | str
    ref_points: np.ndarray
    src_points: np.ndarray
    transform: np.ndarray | None = None
    overlap: float | None = None
    ref_pixel_feats: np.ndarray | None = None
    src_pixel_feats: np.ndarray | None = None
    ref_views: Any = None
    src_views: Any = None
    augmentation: Augmentation | None = None
    benchmark: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        for name in ("ref", "src"):
            points = getattr(self, f"{name}_points")
            if points.ndim != 2 or points.shape[1] != 3:
                raise ValueError(f"{self.scene} {name} fragment {getattr(self, f'{name}_id')}: points must be (N, 3), "
                                 f"got {points.shape}")
            feats = getattr(self, f"{name}_pixel_feats")
            if feats is not None and feats.shape[0] != points.shape[0]:
                raise ValueError(f"{self.scene} {name} fragment {getattr(self, f'{name}_id')}: {feats.shape[0]} pixel "
                                 f"features for {points.shape[0]} points")
        if self.transform is not None and np.asarray(self.transform).shape != (4, 4):
            raise ValueError(f"{self.scene} {self.ref_id}/{self.src_id}: transform must be 4x4, got "
                             f"{np.asarray(self.transform).shape}")


@dataclass
class Correspondences:
    """Putative point correspondences ``ref_points[k] <-> src_points[k]`` with confidence ``scores[k]``.

    ``patch_index`` (optional) groups them by the superpoint patch pair that produced them, in
    contiguous runs (GeoTransformer's fine matching); the ``lgr`` estimator needs it.

    ``ref_cloud`` / ``src_cloud`` (optional, together with ``cloud_index``): the point sets the two
    sides were drawn from (e.g. Predator's sampled points) and the (C, 2) rows (ref row, src row) of
    each correspondence in them; RANSAC then scores hypotheses against the whole ref cloud, as
    Open3D's feature-matching RANSAC does.
    """

    ref_points: torch.Tensor
    src_points: torch.Tensor
    scores: torch.Tensor
    patch_index: torch.Tensor | None = None
    ref_cloud: torch.Tensor | None = None
    src_cloud: torch.Tensor | None = None
    cloud_index: torch.Tensor | None = None

    def __post_init__(self):
        n = self.ref_points.shape[0]
        if self.ref_points.shape != (n, 3) or self.src_points.shape != (n, 3) or self.scores.shape != (n,):
            raise ValueError(
                f"correspondences need ref_points (C,3), src_points (C,3), scores (C,); got "
                f"{tuple(self.ref_points.shape)}, {tuple(self.src_points.shape)}, {tuple(self.scores.shape)}"
            )
        if self.patch_index is not None and self.patch_index.shape != (n,):
            raise ValueError(f"patch_index must have shape ({n},), got {tuple(self.patch_index.shape)}")
        clouds = (self.ref_cloud, self.src_cloud, self.cloud_index)
        if any(c is not None for c in clouds):
            if any(c is None for c in clouds):
                raise ValueError("ref_cloud, src_cloud and cloud_index come together (all or none)")
            if self.cloud_index.shape != (n, 2) or self.ref_cloud.shape[1:] != (3,) or self.src_cloud.shape[1:] != (3,):
                raise ValueError(f"clouds must be (N, 3) and cloud_index ({n}, 2); got {tuple(self.ref_cloud.shape)}, "
                                 f"{tuple(self.src_cloud.shape)}, {tuple(self.cloud_index.shape)}")

    def __len__(self) -> int:
        return int(self.ref_points.shape[0])


@dataclass
class TransformEstimate:
    """What an estimator returns: a src->ref transform and whether it is trustworthy."""

    transform: torch.Tensor  # (4, 4)
    success: bool = True
    reason: str = ""
    num_inliers: int | None = None


class PipelineOutput(NamedTuple):
    """What a pipeline's ``register_points`` returns: the correspondences, the estimate, and ``info``
    about how it went (e.g. the fraction of points that got an image feature)."""

    correspondences: Correspondences
    estimate: TransformEstimate
    info: dict[str, Any] = {}
    warnings: tuple[str, ...] = ()  # what makes the result less trustworthy (e.g. images seeing few points)


@dataclass
class RegistrationResult:
    """The outcome of registering one pair (``coff.register``).

    ``transform`` maps SRC into REF's frame (4x4 float64). ``num_inliers`` / ``inlier_ratio`` count the
    correspondences whose residual under ``transform`` is below ``inlier_threshold``; ``fitness`` is the
    fraction of src points with a ref point within ``inlier_threshold`` after alignment and
    ``inlier_rmse`` the RMS distance of those pairs (Open3D's ``evaluate_registration`` definitions).
    ``success`` is False, with a ``reason``, when the estimate cannot be trusted; ``warnings`` name
    what weakened it (e.g. cameras that see few of the points). The correspondence points are in the
    input clouds' own frames (float64: georeferenced coordinates keep their millimetres).
    """

    transform: np.ndarray
    success: bool
    reason: str
    ref_corr_points: np.ndarray
    src_corr_points: np.ndarray
    corr_scores: np.ndarray
    num_inliers: int
    inlier_ratio: float
    fitness: float
    inlier_rmse: float
    inlier_threshold: float
    pipeline: str = ""
    timings: dict[str, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def num_correspondences(self) -> int:
        return int(self.ref_corr_points.shape[0])

    def summary(self) -> dict[str, Any]:
        """JSON-ready fields (no per-correspondence arrays)."""
        return {
            "transform": np.asarray(self.transform, dtype=np.float64).tolist(),
            "success": bool(self.success),
            "reason": self.reason,
            "num_correspondences": self.num_correspondences,
            "num_inliers": int(self.num_inliers),
            "inlier_ratio": float(self.inlier_ratio),
            "fitness": float(self.fitness),
            "inlier_rmse": float(self.inlier_rmse),
            "inlier_threshold": float(self.inlier_threshold),
            "pipeline": self.pipeline,
            "warnings": list(self.warnings),
            "timings_s": {k: round(float(v), 4) for k, v in self.timings.items()},
            "info": self.info,
        }

    def to_json(self) -> str:
        return json.dumps(self.summary(), indent=2)

    def arrays(self) -> dict[str, np.ndarray]:
        """Everything, as arrays (for ``.npz`` output)."""
        out = {k: np.asarray(v) for k, v in self.summary().items() if k not in ("timings_s", "info", "warnings")}
        out.update(
            transform=np.asarray(self.transform, dtype=np.float64),
            ref_corr_points=self.ref_corr_points,
            src_corr_points=self.src_corr_points,
            corr_scores=self.corr_scores,
            warnings=np.asarray(self.warnings, dtype=str),
        )
        return out
