"""A user's own scans: a folder of fragments, a pairs file and, optionally, each fragment's RGB-D
views (layout and a complete example: docs/datasets.md)::

    <root>/pairs.csv                  # header: ref,src[,overlap][,t00,t01,...,t33]; one row per pair
    <root>/fragments/<name>.{ply,pcd,npy,npz,pth}
    <root>/cameras/<name>.json        # optional: FragmentViews.from_json format (paths relative to it)

``ref`` / ``src`` name fragment files relative to ``fragments/`` (the extension may be left out);
``t00``..``t33`` are the row-major 4x4 ground truth mapping src into ref (all 16 or none; empty cells:
no ground truth for that pair).
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from coff.containers import PairItem
from coff.data.cameras import CameraError, FragmentViews
from coff.data.datasets.threedmatch import check_views, read_fragment
from coff.data.datasets.transforms import AugmentationOptions, PairTransforms
from coff.data.io import SUPPORTED_EXTENSIONS, PointCloudError, read_points, validate_points, voxel_downsample
from coff.data.subset import EVERY_PAIR, PairKey, PairSubsetMixin
from coff.registry import register

TRANSFORM_COLUMNS = tuple(f"t{r}{c}" for r in range(4) for c in range(4))


class PairsFileError(ValueError):
    """A pairs file that cannot be used; the message names the file, the line and the problem."""


def read_pairs_file(path: Path) -> list[dict]:
    """Rows of a pairs CSV as dicts ``ref``, ``src``, ``overlap`` (float or None), ``transform`` (4x4 or
    None), ``line``; lines starting with ``#`` are comments."""
    if not path.is_file():
        raise PairsFileError(f"{path}: pairs file not found")
    with open(path, newline="") as f:
        rows = [(no, row) for no, row in enumerate(csv.reader(f), 1)
                if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")]
    if not rows:
        raise PairsFileError(f"{path}: no header and no pairs")
    header_line, header = rows[0]
    header = [c.strip() for c in header]
    if "ref" not in header or "src" not in header:
        raise PairsFileError(f"{path}:{header_line}: the first row must be a header naming the columns 'ref' and "
                             f"'src' (optional: 'overlap', and all of {TRANSFORM_COLUMNS[0]}..{TRANSFORM_COLUMNS[-1]}), "
                             f"got {header}")
    unknown = [c for c in header if c not in ("ref", "src", "overlap", *TRANSFORM_COLUMNS)]
    has_transform = [c in header for c in TRANSFORM_COLUMNS]
    if unknown or (any(has_transform) and not all(has_transform)):
        raise PairsFileError(f"{path}:{header_line}: unknown columns {unknown} or an incomplete transform "
                             f"(needs all 16 of t00..t33, has {[c for c in header if c in TRANSFORM_COLUMNS]})")
    pairs = []
    for no, row in rows[1:]:
        if len(row) != len(header):
            raise PairsFileError(f"{path}:{no}: {len(row)} fields for the {len(header)} header columns")
        cells = {name: value.strip() for name, value in zip(header, row)}
        if not cells["ref"] or not cells["src"]:
            raise PairsFileError(f"{path}:{no}: empty 'ref' or 'src'")
        transform = None
        if all(has_transform):
            values = [cells[c] for c in TRANSFORM_COLUMNS]
            if any(values) and not all(values):
                raise PairsFileError(f"{path}:{no}: a transform needs all 16 values t00..t33 (or none)")
            if all(values):
                try:
                    transform = np.array([float(v) for v in values]).reshape(4, 4)
                except ValueError:
                    raise PairsFileError(f"{path}:{no}: transform values are not numeric") from None
                if not np.isfinite(transform).all() or not np.allclose(transform[3], [0, 0, 0, 1]):
                    raise PairsFileError(f"{path}:{no}: the transform must be finite with last row 0 0 0 1, got "
                                         f"{transform[3].tolist()}")
        overlap = None
        if cells.get("overlap"):
            try:
                overlap = float(cells["overlap"])
            except ValueError:
                raise PairsFileError(f"{path}:{no}: overlap {cells['overlap']!r} is not a number") from None
        pairs.append({"ref": cells["ref"], "src": cells["src"], "overlap": overlap, "transform": transform, "line": no})
    if not pairs:
        raise PairsFileError(f"{path}: a header but no pairs")
    return pairs


@register("dataset", "folder")
class FolderDataset(PairSubsetMixin):
    """Pairs of a user's fragments (module docstring). ``voxel_size``: voxel-downsample each fragment
    first (Open3D mean per voxel; not with ``pixel_features``); fragments are checked for millimetre
    coordinates at it (or at 2.5 cm). ``pixel_features``: use the ``img_feats`` of ``.npz`` fragments
    (required then); ``views``: attach ``cameras/<name>.json`` of every fragment (required then).
    ``point_limit`` / ``augment`` / ``aug_*`` / ``seed``: see ``transforms.py``; ``subset``: only some
    of the pairs (``coff.data.subset``; a pair's scene is the folder's name).
    """

    def __init__(self, root: str, pairs: str = "pairs.csv", fragments: str = "fragments", cameras: str = "cameras",
                 point_limit: int | None = None, voxel_size: float | None = None, pixel_features: bool = False,
                 views: bool = False, check_depth: bool = True, augment: bool = False, aug_rotation: str = "euler_zyx",
                 aug_rotation_factor: float = 1.0, aug_noise: str = "uniform", aug_noise_scale: float = 0.005,
                 aug_scale: Sequence[float] | None = None, seed: int = 7351, subset: Mapping[str, Any] | None = EVERY_PAIR):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: dataset folder not found")
        self.pairs_file = self.root / pairs
        self.fragments_dir = self.root / fragments
        self.cameras_dir = self.root / cameras
        if voxel_size is not None and pixel_features:
            raise ValueError("voxel_size and pixel_features exclude each other: downsampling would detach the "
                             "precomputed per-point features from their points")
        self.voxel_size = None if voxel_size is None else float(voxel_size)
        self.pixel_features = bool(pixel_features)
        self.views = bool(views)
        self.check_depth = bool(check_depth)
        self.transforms = PairTransforms(point_limit, augment, AugmentationOptions.from_config(
            aug_rotation, aug_rotation_factor, aug_noise, aug_noise_scale, aug_scale), seed)
        if not self.fragments_dir.is_dir():
            raise FileNotFoundError(f"{self.fragments_dir}: fragments folder not found")
        self.pairs = read_pairs_file(self.pairs_file)
        self.select_pairs(subset, str(self.pairs_file))
        for pair in self.pairs:
            where = f"{self.pairs_file}:{pair['line']}"
            pair["ref_path"] = self._resolve(pair["ref"], where)
            pair["src_path"] = self._resolve(pair["src"], where)
            if augment and pair["transform"] is None:
                raise PairsFileError(f"{where}: training augmentation needs every pair's ground truth (t00..t33)")
        self._view_cache: dict[Path, FragmentViews] = {}

    def _resolve(self, name: str, where: str) -> Path:
        named = self.fragments_dir / name
        if named.is_file():
            return named
        found = [named.with_name(named.name + ext) for ext in SUPPORTED_EXTENSIONS]
        found = [p for p in found if p.is_file()]
        if len(found) == 1:
            return found[0]
        if found:
            raise PointCloudError(f"{where}: fragment {name!r} is ambiguous: {[p.name for p in found]}; name the file "
                                  f"with its extension")
        raise PointCloudError(f"{where}: fragment {name!r} not found in {self.fragments_dir} (looked for {named} and "
                              f"{name}{{{','.join(SUPPORTED_EXTENSIONS)}}})")

    def set_epoch(self, epoch: int) -> None:
        self.transforms.epoch = int(epoch)

    def entry_key(self, entry: dict) -> PairKey:
        return self.root.name, entry["ref"], entry["src"]

    def _fragment(self, path: Path, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | None]:
        if self.pixel_features:
            points, feats, _ = read_fragment(path, True)
        else:
            points, feats = read_points(path), None
        points = validate_points(points, str(path), voxel_size=self.voxel_size or 0.025)
        if self.voxel_size is not None:
            points = voxel_downsample(points, self.voxel_size)
        return self.transforms.crop(points, feats, rng)

    def fragment_views(self, path: Path) -> FragmentViews:
        if path not in self._view_cache:
            camera_file = self.cameras_dir / f"{path.stem}.json"
            if not camera_file.is_file():
                raise CameraError(f"{camera_file}: cameras of fragment {path.name} not found (views: true needs one "
                                  f"JSON per fragment)")
            views = FragmentViews.from_json(camera_file)
            check_views(views, str(camera_file), self.check_depth)
            self._view_cache[path] = views
        return self._view_cache[path]

    def __getitem__(self, index: int) -> PairItem:
        if not 0 <= index < len(self.pairs):
            raise IndexError(f"pair index {index} out of range for {len(self.pairs)} pairs")
        pair = self.pairs[index]
        rng = self.transforms.rng(self.positions[index])
        ref_points, ref_feats = self._fragment(pair["ref_path"], rng)
        src_points, src_feats = self._fragment(pair["src_path"], rng)
        ref_points, src_points, transform, augmentation = self.transforms.apply(
            ref_points, src_points, pair["transform"], rng)
        return PairItem(
            scene=self.root.name, ref_id=pair["ref"], src_id=pair["src"], ref_points=ref_points,
            src_points=src_points, transform=transform, overlap=pair["overlap"],
            ref_pixel_feats=ref_feats, src_pixel_feats=src_feats,
            ref_views=self.fragment_views(pair["ref_path"]) if self.views else None,
            src_views=self.fragment_views(pair["src_path"]) if self.views else None,
            augmentation=augmentation, benchmark=self.root.name,
            metadata={"index": index, "line": pair["line"], "ref_path": str(pair["ref_path"]),
                      "src_path": str(pair["src_path"])},
        )
