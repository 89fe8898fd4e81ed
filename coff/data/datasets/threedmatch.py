"""3DMatch / 3DLoMatch (and their ``*_planar`` subsets) in OFF's layout (SPEC 2.1), and the
benchmark-layout base class that IndoorLRS and ScanNet++ share::

    <root>/metadata/<benchmark>.pkl                          # pairs (GeoTransformer or Predator format)
    <root>/metadata/benchmarks/<benchmark>/<scene>/gt.log     # (+ gt.info, gt_overlap.log)
    <root>/data/<pcd0 / pcd1 of the pkl, .pth -> .npz>        # xyz (+ img_feats, idx_img_feats_valid)
    <root>/data/<split>/<scene>/cloud_bin_<k>.info.txt        # "<scene> <seq> <first> <last>"
    <root>/image/<scene>/camera-intrinsics.txt
    <root>/image/<scene>/<seq>/frame-XXXXXX.{color.png|color.jpg,depth.png,pose.txt}

The benchmark name picks the metadata (``benchmark: 3DLoMatch_planar`` reads
``metadata/3DLoMatch_planar.pkl``); without a ``.pkl`` the pairs come from the benchmark folder's
``gt.log`` files.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from coff.containers import PairItem
from coff.cross_modal.pixel_features import official_frame_ids, read_info_file
from coff.data.cameras import Camera, CameraError, FragmentViews
from coff.data.datasets.metadata import MetadataError, load_pairs, pair_transform, pairs_from_gt_logs
from coff.data.datasets.transforms import AugmentationOptions, PairTransforms
from coff.data.io import PointCloudError, read_points
from coff.data.subset import EVERY_PAIR, PairKey, PairSubsetMixin
from coff.data.synthetic.version import warn_if_outdated
from coff.registry import register

SOURCES = ("auto", "pkl", "gt_log")
POINT_SUFFIXES = (".npz", ".pth", ".ply", ".npy")

# A median valid depth outside this range (metres, after dividing by depth_scale) is a unit mistake.
_DEPTH_RANGE_M = (0.1, 15.0)


def check_depth_unit(camera: Camera) -> None:
    """Read the camera's depth image and fail when its values cannot be metres x ``depth_scale``
    (e.g. depth in metres stored where millimetres are expected)."""
    depth = camera.read_depth()
    valid = depth[(depth > 0) & (depth * camera.depth_scale < 65534.5)]  # 0 and 65535: no measurement
    if valid.size == 0:
        raise CameraError(f"{camera.depth_path}: depth image has no valid pixel (all 0 or 65535)")
    median = float(np.median(valid))
    low, high = _DEPTH_RANGE_M
    if not low <= median <= high:
        hint = ("the values look like metres; store depth as 16-bit units of 1/depth_scale m "
                "(millimetres for depth_scale 1000)" if median < low else "the values look like a finer unit than "
                "1/depth_scale m; set depth_scale to the units per metre")
        raise CameraError(f"{camera.depth_path}: median valid depth is {median:.4g} m at depth_scale "
                          f"{camera.depth_scale:g} (raw median {median * camera.depth_scale:.4g}), outside "
                          f"[{low}, {high}] m: {hint}")


def check_views(views: FragmentViews, where: str, check_depth: bool) -> None:
    """Every view has its colour and depth file; with ``check_depth`` the depth unit is plausible."""
    for camera in views.cameras:
        for kind, path in (("colour", camera.color_path), ("depth", camera.depth_path)):
            if path is None or not Path(path).is_file():
                raise CameraError(f"{where}: {kind} image of frame {camera.frame_id} not found: {path}")
    if check_depth:
        for camera in views.cameras:
            check_depth_unit(camera)


def read_fragment(path: Path, pixel_features: bool) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """``xyz`` (N, 3) float32, ``img_feats`` (N, C) float32 when ``pixel_features`` and
    ``idx_img_feats_valid`` (M,) when stored, from an extractor ``.npz`` (or points only from
    .pth/.ply/.pcd/.npy)."""
    if path.suffix != ".npz":
        if pixel_features:
            raise PointCloudError(f"{path}: holds no pixel features (only the extractor's .npz files do); set "
                                  f"pixel_features: false or run coff extract-pixel-features")
        return read_points(path), None, None
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {k: archive[k] for k in archive.files if k in ("xyz", "img_feats", "idx_img_feats_valid")}
            keys = list(archive.files)
    except (OSError, ValueError) as exc:
        raise PointCloudError(f"{path}: cannot read it as an .npz archive ({exc})") from None
    if "xyz" not in arrays:
        raise PointCloudError(f"{path}: no 'xyz' array (keys: {keys})")
    xyz = np.asarray(arrays["xyz"])
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise PointCloudError(f"{path}: 'xyz' must be (N, 3), got {xyz.shape}")
    feats = None
    if pixel_features:
        if "img_feats" not in arrays:
            raise PointCloudError(f"{path}: no 'img_feats' array (keys: {keys}); set pixel_features: false or run "
                                  f"coff extract-pixel-features")
        feats = np.asarray(arrays["img_feats"], dtype=np.float32)
        if feats.ndim != 2 or feats.shape[0] != xyz.shape[0]:
            raise PointCloudError(f"{path}: 'img_feats' must be ({xyz.shape[0]}, C) for its {xyz.shape[0]} points, "
                                  f"got {feats.shape}")
    valid = arrays.get("idx_img_feats_valid")
    return xyz.astype(np.float32, copy=False), feats, None if valid is None else np.asarray(valid, dtype=np.int64)


def resolve_fragment(data_dir: Path, relative: str) -> Path:
    """The file of a metadata fragment path: the ``.npz`` of the same stem (OFF maps ``.pth``/``.ply``
    to ``.npz``), else the file as named, else another point file of that stem."""
    named = Path(data_dir) / relative
    candidates = [named.with_suffix(".npz"), named] + [named.with_suffix(s) for s in POINT_SUFFIXES]
    for path in dict.fromkeys(candidates):
        if path.is_file():
            return path
    raise PointCloudError(f"{named}: fragment not found (also tried {', '.join(POINT_SUFFIXES)} beside it)")


class BenchmarkPairDataset(PairSubsetMixin):
    """Pairs of a benchmark in OFF's ``<root>/{metadata,data,image}`` layout; subclasses say how a
    fragment's views are found. ``benchmark`` None: the dataset's main benchmark.

    ``source``: ``pkl`` (``metadata`` or ``<root>/metadata/<benchmark>.pkl``), ``gt_log`` (the pairs
    of ``<root>/metadata/benchmarks/<benchmark>/<scene>/gt.log``, fragments under
    ``<root>/data/<split>/<scene>/``) or ``auto`` (the pkl when it exists). ``pixel_features``: load
    each fragment's precomputed ``img_feats`` (required then); ``views``: attach each fragment's
    ``FragmentViews`` (checked: files present, depth unit plausible when ``check_depth``).
    ``point_limit`` / ``augment`` / ``aug_*`` / ``seed``: see ``transforms.py``; ``subset``: only some
    of the pairs (``coff.data.subset``).
    """

    DEFAULT_BENCHMARK = ""
    FRAGMENT_NAME = "cloud_bin_{}.pth"  # fragment file of the gt.log pairs
    GT_LOG_REF_FIRST = True  # a gt.log block "i j" maps j into i
    NUM_IMAGES = (1, 2, 3, 4, 5)  # the official view sets (SPEC 2.1)

    def __init__(self, root: str, benchmark: str | None = None, source: str = "auto", metadata: str | None = None,
                 split: str = "test", point_limit: int | None = None, pixel_features: bool = True, views: bool = True,
                 num_images: int = 3, check_depth: bool = True, augment: bool = False, aug_rotation: str = "euler_zyx",
                 aug_rotation_factor: float = 1.0, aug_noise: str = "uniform", aug_noise_scale: float = 0.005,
                 aug_scale: Sequence[float] | None = None, seed: int = 7351, subset: Mapping[str, Any] | None = EVERY_PAIR):
        self.root = Path(root)
        self.benchmark = str(benchmark or self.DEFAULT_BENCHMARK)
        self.data_dir = self.root / "data"
        self.image_dir = self.root / "image"
        self.pixel_features = bool(pixel_features)
        self.views = bool(views)
        if int(num_images) not in self.NUM_IMAGES:
            raise ValueError(f"num_images must be one of {self.NUM_IMAGES} for {type(self).__name__}, got {num_images}")
        self.num_images = int(num_images)
        self.check_depth = bool(check_depth)
        self.transforms = PairTransforms(point_limit, augment, AugmentationOptions.from_config(
            aug_rotation, aug_rotation_factor, aug_noise, aug_noise_scale, aug_scale), seed)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: dataset root not found")
        warn_if_outdated(self.root)  # a synthetic dataset of an older generator still loads, with a warning
        self.pairs = self._load_pairs(source, metadata, split)
        self.select_pairs(subset, f"benchmark {self.benchmark} ({self.root})")
        self._view_cache: dict[str, FragmentViews] = {}
        self._scene_cache: dict[str, dict] = {}  # per-scene camera files of subclasses

    @property
    def benchmark_dir(self) -> Path:
        """``<root>/metadata/benchmarks/<benchmark>`` (the scenes' gt.log / gt.info for evaluation)."""
        return self.root / "metadata" / "benchmarks" / self.benchmark

    def _load_pairs(self, source: str, metadata: str | None, split: str) -> list[dict]:
        if source not in SOURCES:
            raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
        pkl = Path(metadata) if metadata is not None else self.root / "metadata" / f"{self.benchmark}.pkl"
        if source == "auto":
            if not pkl.is_file() and not self.benchmark_dir.is_dir():
                raise MetadataError(f"{pkl}: metadata file not found, and no benchmark folder {self.benchmark_dir} "
                                    f"to read the pairs' gt.log from")
            source = "pkl" if pkl.is_file() else "gt_log"
        if source == "pkl":
            pairs, origin = load_pairs(pkl), pkl
        else:
            pairs = pairs_from_gt_logs(self.benchmark_dir, split, self.FRAGMENT_NAME, self.GT_LOG_REF_FIRST)
            origin = self.benchmark_dir
        if not pairs:
            raise MetadataError(f"{origin}: holds no pairs")
        return pairs

    def set_epoch(self, epoch: int) -> None:
        """Draw other crops/augmentations in each epoch (items stay reproducible per (seed, epoch))."""
        self.transforms.epoch = int(epoch)

    def entry_key(self, entry: dict) -> PairKey:
        return entry["scene_name"], entry["frag_id0"], entry["frag_id1"]

    def fragment_path(self, relative: str) -> Path:
        return resolve_fragment(self.data_dir, relative)

    def _crop(self, path: Path, xyz: np.ndarray, feats: np.ndarray | None, valid: np.ndarray | None,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | None]:
        return self.transforms.crop(xyz, feats, rng)

    def _fragment(self, relative: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | None, Path]:
        path = self.fragment_path(relative)
        xyz, feats, valid = read_fragment(path, self.pixel_features)
        xyz, feats = self._crop(path, xyz, feats, valid, rng)
        return xyz, feats, path

    def _build_views(self, entry: dict, which: str, path: Path) -> FragmentViews:
        raise NotImplementedError

    def fragment_views(self, entry: dict, which: str) -> FragmentViews:
        """The checked views of the ``ref`` or ``src`` fragment of a metadata entry (cached)."""
        relative = entry["pcd0" if which == "ref" else "pcd1"]
        if relative not in self._view_cache:
            path = self.fragment_path(relative)
            try:
                views = self._build_views(entry, which, path)
                check_views(views, str(path), self.check_depth)
            except CameraError as exc:
                raise CameraError(f"views of {path}: {exc}") from None
            self._view_cache[relative] = views
        return self._view_cache[relative]

    def __getitem__(self, index: int) -> PairItem:
        if not 0 <= index < len(self.pairs):
            raise IndexError(f"pair index {index} out of range for {len(self.pairs)} pairs")
        entry = self.pairs[index]
        rng = self.transforms.rng(self.positions[index])
        ref_points, ref_feats, ref_path = self._fragment(entry["pcd0"], rng)
        src_points, src_feats, src_path = self._fragment(entry["pcd1"], rng)
        ref_points, src_points, transform, augmentation = self.transforms.apply(
            ref_points, src_points, pair_transform(entry), rng)
        return PairItem(
            scene=entry["scene_name"], ref_id=entry["frag_id0"], src_id=entry["frag_id1"],
            ref_points=ref_points, src_points=src_points, transform=transform, overlap=entry["overlap"],
            ref_pixel_feats=ref_feats, src_pixel_feats=src_feats,
            ref_views=self.fragment_views(entry, "ref") if self.views else None,
            src_views=self.fragment_views(entry, "src") if self.views else None,
            augmentation=augmentation, benchmark=self.benchmark,
            metadata={**entry, "index": index, "ref_path": str(ref_path), "src_path": str(src_path)},
        )


@register("dataset", "threedmatch")
class ThreeDMatchDataset(BenchmarkPairDataset):
    """3DMatch, 3DLoMatch and ``*_planar`` (SPEC 2.1); views [first, last, middle] of the fragment's
    ``.info.txt`` frames (``num_images`` 1-5: the official view sets), fragment frame = first view."""

    DEFAULT_BENCHMARK = "3DMatch"

    def _build_views(self, entry: dict, which: str, path: Path) -> FragmentViews:
        info = path.with_suffix(".info.txt")
        if not info.is_file():
            raise CameraError(f"{info}: fragment info file not found (line 1: '<scene> <seq> <first> <last>')")
        _, seq, first, last = read_info_file(info)
        scene_dir = self.image_dir / entry["scene_name"]  # the metadata's scene name, as OFF (SPEC 2.1)
        frames_dir = scene_dir / seq
        if not frames_dir.is_dir():
            raise CameraError(f"{frames_dir}: frames folder of sequence {seq} (from {info}) not found")
        return FragmentViews.from_3dmatch_frames(frames_dir, official_frame_ids(first, last, self.num_images),
                                                 scene_dir / "camera-intrinsics.txt")
