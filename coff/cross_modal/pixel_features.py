"""Pixel-wise image features per point (CoFF stage 1, SPEC 5): encode every view, project the points,
gate them by depth, gather, select one view per point.

``extract_pixel_features`` does one fragment (on the fly at inference); ``extract_folder`` is the
offline extractor that writes OFF's ``cloud_bin_<k>.npz`` files (``xyz``, ``img_feats``,
``idx_img_feats_valid``; SPEC 2.1, 5.6).
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from coff.containers import PixelFeatures
from coff.cross_modal.projection import Projection, project_points
from coff.cross_modal.view_selectors import ViewSelector
from coff.data.cameras import CameraError, FragmentViews
from coff.image_encoders.preprocess import FEATURE_SIZE, IMAGE_SIZE, preprocess_color, resize_depth

log = logging.getLogger(__name__)

POINT_SUFFIXES = (".pth", ".ply", ".npy", ".npz")  # preference order when a fragment has several files


@dataclass
class FragmentProjection:
    """Per-view data of one fragment, views in the order used (``order`` indexes the given views).

    ``view_feats`` (V, N, C) float32: the pixel feature of each point in each view (zero where not
    valid); ``valid`` (V, N) bool; ``projections`` per view; ``depths`` per view (the resized depth,
    metres); ``empty_views``: positions (in the used order) of views that see no point;
    ``feature_maps`` (V, C, H, W) only when asked for.
    """

    view_feats: torch.Tensor
    valid: torch.Tensor
    order: list[int]
    frame_ids: list
    projections: list[Projection]
    depths: list[np.ndarray]
    empty_views: list[int] = field(default_factory=list)
    feature_maps: torch.Tensor | None = None

    @property
    def num_valid_views(self) -> torch.Tensor:
        return self.valid.sum(dim=0)

    @property
    def valid_index(self) -> torch.Tensor:
        """Ascending indices of the points seen by at least one view (int64)."""
        return torch.nonzero(self.num_valid_views > 0).squeeze(1)


def _encoder_device(encoder: nn.Module) -> torch.device:
    param = next(iter(encoder.parameters()), None)
    return param.device if param is not None else torch.device("cpu")


def project_fragment(points: np.ndarray, views: FragmentViews, encoder: nn.Module, *, order: list[int] | None = None,
                     depth_threshold: float = 0.1, feature_size: tuple[int, int] = FEATURE_SIZE,
                     image_size: tuple[int, int] = IMAGE_SIZE, num_images: int | None = None,
                     keep_feature_maps: bool = False) -> FragmentProjection:
    """Encode each view (one image per forward: SPEC 5.1's batch statistics), project ``points`` (N, 3)
    of the fragment into it, gate by depth and gather the features.

    ``order`` (default: as given) reorders the views first; then the first ``num_images`` of them
    are used (all when None; fewer available is a ``CameraError``).
    """
    order = list(range(len(views))) if order is None else [int(i) for i in order]
    if num_images is not None:
        if len(order) < num_images:
            raise CameraError(f"the fragment has {len(order)} views (frames {views.frame_ids or '?'}) but "
                              f"num_images = {num_images} are required")
        order = order[:num_images]
    if order != list(range(len(views))):
        views = views.reordered(order)
    # the official extractor casts the points to float32 before anything else (fixture README)
    points = np.ascontiguousarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"expected fragment points of shape (N, 3), got {points.shape}")
    rows, cols = feature_size
    device = _encoder_device(encoder)
    feats, valids, projections, depths, maps, empty = None, [], [], [], [], []
    for v, camera in enumerate(views.cameras):
        image = preprocess_color(camera.read_color(), image_size)
        # read_depth divides by the depth scale per pixel; that commutes with nearest sampling
        depth = resize_depth(camera.read_depth(), feature_size).numpy()
        with torch.no_grad():
            fmap = encoder(image[None].to(device))[0]
        if fmap.shape[-2:] != (rows, cols):
            raise ValueError(f"the image encoder gave a {tuple(fmap.shape[-2:])} map for a {tuple(image_size)} image; "
                             f"the feature grid is {tuple(feature_size)}")
        if feats is None:
            feats = torch.zeros((len(views), points.shape[0], fmap.shape[0]), dtype=torch.float32)
        cam_points = np.asarray(views.to_camera(points, v)).astype(np.float32)
        proj = project_points(cam_points, camera.intrinsics_at(cols, rows), depth, feature_size, depth_threshold)
        idx = np.flatnonzero(proj.valid)
        if idx.size:
            rc = torch.from_numpy(proj.pixel_rc[idx]).to(device)
            feats[v, torch.from_numpy(idx)] = fmap[:, rc[:, 0], rc[:, 1]].T.float().cpu()
        else:
            empty.append(v)
            log.info("view %d (frame %s) sees none of the %d points", v, camera.frame_id, points.shape[0])
        valids.append(proj.valid)
        projections.append(proj)
        depths.append(depth)
        if keep_feature_maps:
            maps.append(fmap.float().cpu())
    valid = torch.from_numpy(np.stack(valids))
    return FragmentProjection(feats, valid, order, [c.frame_id for c in views.cameras], projections, depths, empty,
                              torch.stack(maps) if keep_feature_maps else None)


def select_features(projection: FragmentProjection, selector: ViewSelector, name: str = "fragment") -> PixelFeatures:
    """Apply ``selector`` to a fragment's per-view features; warns when no point got a feature."""
    selection = selector(projection.view_feats, projection.valid)
    valid_index = projection.valid_index
    n = projection.valid.shape[1]
    if valid_index.numel() == 0:
        warnings.warn(f"{name}: none of its {n} points is seen by any of its {projection.valid.shape[0]} views "
                      f"(frames {projection.frame_ids}); all pixel features are ones and the fragment runs "
                      f"geometry-only", stacklevel=2)
    log.info("%s: %d of %d points have a pixel feature (missing ratio %.3f)", name, valid_index.numel(), n,
             1.0 - valid_index.numel() / max(n, 1))
    return PixelFeatures(selection.feats, valid_index)


def extract_pixel_features(points: np.ndarray, views: FragmentViews, encoder: nn.Module, selector: ViewSelector, *,
                           depth_threshold: float = 0.1, feature_size: tuple[int, int] = FEATURE_SIZE,
                           image_size: tuple[int, int] = IMAGE_SIZE, num_images: int | None = None) -> PixelFeatures:
    """Pixel features of one fragment: ``points`` (N, 3) in the fragment frame, its ``views`` (in the
    official order; the selector's ``view_order`` may reorder them), a frozen ``encoder`` and a
    view ``selector``. Views that see no point are logged; a fragment no view sees gets all ones, an
    empty ``valid_index`` and a warning."""
    projection = project_fragment(points, views, encoder, order=selector.order_views(views),
                                  depth_threshold=depth_threshold, feature_size=feature_size,
                                  image_size=image_size, num_images=num_images)
    return select_features(projection, selector)


# ------------------------------------------------------------------------------------ offline folders
def official_frame_ids(first: int, last: int, num_images: int = 3) -> list[int]:
    """The frames of a fragment's views in OFF's order (SPEC 2.1): [first, last, middle] for 3, with
    middle = int((first + last) / 2); 5 adds first + (last-first)//4 and first + 3(last-first)//4;
    4 = those 5 without the middle; 2 = [first, last]; 1 = [first]."""
    middle = int((first + last) / 2)
    five = [first, last, middle, first + (last - first) // 4, first + 3 * (last - first) // 4]
    table = {1: five[:1], 2: five[:2], 3: five[:3], 4: five[:2] + five[3:], 5: five}
    if num_images not in table:
        raise ValueError(f"num_images must be 1..5 (the official view sets), got {num_images}")
    return table[num_images]


def read_info_file(path: Path) -> tuple[str, str, int, int]:
    """``<scene> <seq> <first> <last>`` from line 1 of a ``cloud_bin_<k>.info.txt``."""
    try:
        tokens = path.read_text().split("\n", 1)[0].split()
    except OSError as exc:
        raise CameraError(f"{path}: cannot read it ({exc})") from None
    try:
        return tokens[0], tokens[1], int(tokens[2]), int(tokens[3])
    except (IndexError, ValueError):
        raise CameraError(f"{path}: line 1 must be '<scene> <seq> <first frame> <last frame>', got {tokens}") from None


def find_fragments(fragments_dir: str | Path) -> list[Path]:
    """Every ``cloud_bin_<k>.{pth,ply,npy,npz}`` under ``fragments_dir`` with its ``.info.txt`` beside
    it, one file per fragment (preferring .pth > .ply > .npy > .npz), in sorted path order (OFF's)."""
    fragments_dir = Path(fragments_dir)
    if not fragments_dir.is_dir():
        raise FileNotFoundError(f"{fragments_dir}: fragments folder not found")
    chosen: dict[Path, Path] = {}
    for path in fragments_dir.rglob("cloud_bin_*"):
        if path.suffix not in POINT_SUFFIXES or not path.with_suffix(".info.txt").is_file():
            continue
        stem = path.with_suffix("")
        best = chosen.get(stem)
        if best is None or POINT_SUFFIXES.index(path.suffix) < POINT_SUFFIXES.index(best.suffix):
            chosen[stem] = path
    return sorted(chosen.values(), key=str)


def _frames_folder(frames_dir: Path, scene: str, seq: str) -> Path:
    nested = frames_dir / scene / seq  # 3DMatch: image/<scene>/<seq>/
    return nested if nested.is_dir() else frames_dir


def _intrinsics_for(frames_dir: Path, scene: str, intrinsics_file: Path | None) -> Path:
    if intrinsics_file is not None:
        return intrinsics_file
    for candidate in (frames_dir / scene / "camera-intrinsics.txt", frames_dir / "camera-intrinsics.txt"):
        if candidate.is_file():
            return candidate
    raise CameraError(f"no camera-intrinsics.txt in {frames_dir / scene} or {frames_dir}; pass the intrinsics file")


def extract_folder(fragments_dir: str | Path, frames_dir: str | Path, intrinsics_file: str | Path | None,
                   out_dir: str | Path, encoder: nn.Module, selector: ViewSelector, *, num_images: int = 3,
                   depth_threshold: float = 0.1, feature_size: tuple[int, int] = FEATURE_SIZE,
                   image_size: tuple[int, int] = IMAGE_SIZE, color_size: tuple[int, int] = (480, 640),
                   voxel_size: float | None = None, overwrite: bool = False, progress: bool = True) -> list[dict]:
    """The offline extractor: one ``<out_dir>/<relative path>/cloud_bin_<k>.npz`` per fragment of
    ``fragments_dir`` (see ``find_fragments``), holding ``xyz`` (N, 3) float32, ``img_feats`` (N, C)
    float32 and ``idx_img_feats_valid`` (M,) int64, written atomically.

    Frames come from ``frames_dir/<scene>/<seq>/`` (3DMatch's ``image/`` layout) or, when that folder
    does not exist, from ``frames_dir`` itself (flat). ``intrinsics_file`` None: the scene's
    ``camera-intrinsics.txt`` in ``frames_dir``. ``color_size`` = (rows, cols) of the colour images.
    ``voxel_size``: grid-subsample each fragment first (barycentres), e.g. to a coarser model voxel.
    The fragment's ``.info.txt`` is copied beside its output, as the official extractor does.
    Fragments whose output exists are skipped unless ``overwrite`` (a random selector's stream then
    starts at the first fragment processed). Returns one summary dict per fragment.
    """
    from tqdm import tqdm

    from coff.data.io import read_points
    from coff.data.pyramid import grid_subsample
    from coff.utils.atomic import atomic_savez, atomic_write_text

    fragments_dir, frames_dir, out_dir = Path(fragments_dir), Path(frames_dir), Path(out_dir)
    intrinsics_file = Path(intrinsics_file) if intrinsics_file is not None else None
    fragments = find_fragments(fragments_dir)
    if not fragments:
        raise FileNotFoundError(f"{fragments_dir}: no cloud_bin_<k>.{{pth,ply,npy,npz}} with a cloud_bin_<k>.info.txt "
                                f"beside it")
    if not frames_dir.is_dir():
        raise FileNotFoundError(f"{frames_dir}: frames folder not found")
    summaries = []
    for path in tqdm(fragments, desc="pixel features", unit="fragment", disable=not progress):
        out = out_dir / path.relative_to(fragments_dir).with_suffix(".npz")
        if out.resolve() == path.resolve():
            raise ValueError(f"{path}: the output would overwrite the input fragment; choose another --out folder")
        if out.exists() and not overwrite:
            summaries.append({"fragment": str(path), "out": str(out), "status": "skipped (exists)"})
            continue
        scene, seq, first, last = read_info_file(path.with_suffix(".info.txt"))
        frame_ids = official_frame_ids(first, last, num_images)
        try:
            views = FragmentViews.from_3dmatch_frames(_frames_folder(frames_dir, scene, seq), frame_ids,
                                                      _intrinsics_for(frames_dir, scene, intrinsics_file),
                                                      width=color_size[1], height=color_size[0])
            points = read_points(path)
            if voxel_size:
                points = grid_subsample(points, voxel_size)
            projection = project_fragment(points, views, encoder, order=selector.order_views(views),
                                          depth_threshold=depth_threshold, feature_size=feature_size,
                                          image_size=image_size, num_images=num_images)
        except CameraError as exc:
            raise CameraError(f"fragment {path}: {exc}") from None
        feats = select_features(projection, selector, name=str(path))
        atomic_savez(out, xyz=points.astype(np.float32), img_feats=feats.feats.numpy().astype(np.float32),
                     idx_img_feats_valid=feats.valid_index.numpy().astype(np.int64))
        info = path.with_suffix(".info.txt")
        if info.is_file():
            atomic_write_text(out.with_suffix(".info.txt"), info.read_text())
        empty = [projection.frame_ids[v] for v in projection.empty_views]
        summaries.append({"fragment": str(path), "out": str(out), "status": "written",
                          "num_points": int(points.shape[0]), "coverage": feats.coverage,
                          "frames": projection.frame_ids, "frames_seeing_no_point": empty})
    return summaries
