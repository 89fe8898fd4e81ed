"""Per-item point transforms of the datasets: ``point_limit`` cropping (SPEC 3.1) and training
augmentation (SPEC 3.2; the paper's variant of SPEC 17.6-17.8 as options).

Every function takes a ``numpy.random.Generator``; the datasets seed one per item, so an item is the
same whatever the worker or the order of loading.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from coff.containers import Augmentation

ROTATIONS = ("euler_zyx", "axis_angle")
NOISES = ("uniform", "gaussian")


def crop_indices(num_points: int, point_limit: int | None, rng: np.random.Generator) -> np.ndarray | None:
    """SPEC 3.1: above ``point_limit`` points, the first ``point_limit`` of a random permutation (not
    sorted: OFF keeps the permuted order); ``None`` when nothing is cropped."""
    if point_limit is None or num_points <= point_limit:
        return None
    return rng.permutation(num_points)[:point_limit]


def crop(points: np.ndarray, feats: np.ndarray | None, point_limit: int | None,
         rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | None]:
    """``points`` and ``feats`` (same rows) cropped to ``point_limit`` with the same indices."""
    index = crop_indices(points.shape[0], point_limit, rng)
    if index is None:
        return points, feats
    return points[index], None if feats is None else feats[index]


@dataclass(frozen=True)
class AugmentationOptions:
    """Training augmentation. Defaults = OFF (SPEC 3.2): ZYX Euler angles each in [0, 2pi) /
    ``rotation_factor``, uniform noise of total width ``noise_scale``, no scaling. The paper's variant
    (SPEC 17.6-17.8): ``rotation="axis_angle"`` (uniform axis, angle in [0, 2pi)), ``noise="gaussian"``
    (sigma = ``noise_scale``), ``scale_range=(0.9, 1.1)``."""

    rotation: str = "euler_zyx"
    rotation_factor: float = 1.0
    noise: str = "uniform"
    noise_scale: float = 0.005
    scale_range: tuple[float, float] | None = None

    def __post_init__(self):
        if self.rotation not in ROTATIONS:
            raise ValueError(f"augmentation rotation must be one of {ROTATIONS}, got {self.rotation!r}")
        if self.noise not in NOISES:
            raise ValueError(f"augmentation noise must be one of {NOISES}, got {self.noise!r}")
        if self.rotation_factor <= 0:
            raise ValueError(f"augmentation rotation_factor must be positive, got {self.rotation_factor}")
        if self.noise_scale < 0:
            raise ValueError(f"augmentation noise_scale must be >= 0, got {self.noise_scale}")
        if self.scale_range is not None:
            low, high = (float(v) for v in self.scale_range)
            if not 0 < low <= high:
                raise ValueError(f"augmentation scale_range must be (low, high) with 0 < low <= high, got {self.scale_range}")
            object.__setattr__(self, "scale_range", (low, high))

    @classmethod
    def from_config(cls, rotation: str = "euler_zyx", rotation_factor: float = 1.0, noise: str = "uniform",
                    noise_scale: float = 0.005, scale_range: Sequence[float] | None = None) -> AugmentationOptions:
        return cls(rotation, float(rotation_factor), noise, float(noise_scale),
                   None if scale_range is None else tuple(scale_range))


def sample_rotation(options: AugmentationOptions, rng: np.random.Generator) -> np.ndarray:
    max_angle = 2.0 * np.pi / options.rotation_factor
    if options.rotation == "euler_zyx":
        # lower-case 'zyx' = extrinsic: R = Rx(e2) Ry(e1) Rz(e0) (SPEC 3.2)
        return Rotation.from_euler("zyx", rng.random(3) * max_angle).as_matrix()
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    return Rotation.from_rotvec(axis * rng.random() * max_angle).as_matrix()


def augment(ref_points: np.ndarray, src_points: np.ndarray, transform: np.ndarray, options: AugmentationOptions,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, Augmentation]:
    """SPEC 3.2 on one pair: rotate ref (``a > 0.5``) or src by ``R_a`` (row vectors ``X R_a^T``), scale
    both by ``s`` (paper variant), add noise to both; returns float32 points, the float64 transform that
    still maps the new src onto the new ref (up to the noise) and the ``Augmentation`` record.

    GT update: ref rotated -> ``R <- R_a R``, ``t <- R_a t``; src rotated -> ``R <- R R_a^T``; scaled ->
    ``t <- s t``.
    """
    ref = np.asarray(ref_points, dtype=np.float64)
    src = np.asarray(src_points, dtype=np.float64)
    rotation, translation = transform[:3, :3].copy(), transform[:3, 3].copy()
    aug_rotation = sample_rotation(options, rng)
    aug_src = rng.random()  # OFF's name: ref is rotated iff aug_src > 0.5
    if aug_src > 0.5:
        ref = ref @ aug_rotation.T
        rotation = aug_rotation @ rotation
        translation = aug_rotation @ translation
    else:
        src = src @ aug_rotation.T
        rotation = rotation @ aug_rotation.T
    scale = 1.0
    if options.scale_range is not None:
        scale = float(rng.uniform(*options.scale_range))
        ref, src, translation = ref * scale, src * scale, translation * scale
    if options.noise == "uniform":
        ref = ref + (rng.random(ref.shape) - 0.5) * options.noise_scale
        src = src + (rng.random(src.shape) - 0.5) * options.noise_scale
    else:
        ref = ref + rng.normal(0.0, options.noise_scale, ref.shape)
        src = src + rng.normal(0.0, options.noise_scale, src.shape)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, translation
    record = Augmentation(aug_rotation, "ref" if aug_src > 0.5 else "src", scale)
    return ref.astype(np.float32), src.astype(np.float32), out, record


class PairTransforms:
    """A dataset's per-item randomness and transforms: ``point_limit`` cropping and, when ``augment``,
    the training augmentation, from one generator per item seeded by ``(seed, epoch, index)``."""

    def __init__(self, point_limit: int | None = None, augment: bool = False, options: AugmentationOptions | None = None,
                 seed: int = 7351):
        if point_limit is not None and int(point_limit) <= 0:
            raise ValueError(f"point_limit must be a positive number of points or None, got {point_limit}")
        self.point_limit = None if point_limit is None else int(point_limit)
        self.augment = bool(augment)
        self.options = options or AugmentationOptions()
        self.seed = int(seed)
        self.epoch = 0

    def rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch, int(index)])

    def crop(self, points: np.ndarray, feats: np.ndarray | None,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | None]:
        return crop(points, feats, self.point_limit, rng)

    def apply(self, ref_points: np.ndarray, src_points: np.ndarray, transform: np.ndarray | None,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, Augmentation | None]:
        """Augment the pair when enabled (it needs the GT ``transform``); else unchanged."""
        if not self.augment:
            return ref_points, src_points, transform, None
        if transform is None:
            raise ValueError("training augmentation needs the pair's ground-truth transform, and this pair has none")
        return augment(ref_points, src_points, transform, self.options, rng)
