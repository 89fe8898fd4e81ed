"""Superpoint image patches (SPEC 6.1) against the official collate output of the coff_3dmatch fixture."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import PIL
import pytest
import torch
from omegaconf import OmegaConf
from PIL import Image
from scipy.spatial.transform import Rotation

from coff.containers import PointPyramid
from coff.containers import Augmentation
from coff.cross_modal.patches import LargestBoxPatchBuilder
from coff.data.cameras import Camera, FragmentViews
from coff.registry import build

CONF = Path(__file__).resolve().parents[2] / "coff" / "conf"
K_3DMATCH = np.array([[585.0, 0, 320], [0, 585, 240], [0, 0, 1]])


@dataclass
class FixturePair:
    pyramid: PointPyramid
    ref_views: FragmentViews
    src_views: FragmentViews
    ref_images: list[np.ndarray]
    src_images: list[np.ndarray]
    inputs: dict[str, np.ndarray]


def load_fixture_pair(folder: Path) -> FixturePair:
    """The coff_3dmatch fixture's pyramid, cameras (cameras.json, views in its frame order) and images."""
    cams = json.loads((folder / "cameras.json").read_text())
    fragments = {}
    for side in ("ref", "src"):
        frames = cams["fragments"][side]["frames"]
        cameras = [Camera(cams["intrinsics"], f["camera_to_world"], cams["width"], cams["height"],
                          folder / "images" / f"{side}_frame{k + 1}_{f['frame_id']:06d}.color.png", None, f["frame_id"])
                   for k, f in enumerate(frames)]
        fragments[side] = FragmentViews(cameras, frame_ids=[f["frame_id"] for f in frames])
    images = {side: [np.asarray(Image.open(c.color_path)) for c in fragments[side].cameras] for side in fragments}
    with np.load(folder / "pyramid.npz") as arrays:
        pyramid = PointPyramid.from_arrays(arrays)
    with np.load(folder / "inputs.npz") as arrays:
        inputs = {k: arrays[k] for k in ("img_patch_uint8", "img_patch_idx", "img_patch_length")}
    return FixturePair(pyramid, fragments["ref"], fragments["src"], images["ref"], images["src"], inputs)


@pytest.fixture(scope="module")
def pair(shared_path) -> FixturePair:
    return load_fixture_pair(shared_path("fixtures", "coff_3dmatch"))


@pytest.fixture(scope="module")
def patches(pair):
    return LargestBoxPatchBuilder()(pair.pyramid, pair.ref_views, pair.src_views, pair.ref_images, pair.src_images)


def rule_boxes(pair: FixturePair, min_size: int = 10):
    """SPEC 6.1 / README item 17, one superpoint at a time: (stacked index, view, box) of each patch."""
    support = pair.pyramid.points[2].numpy()
    neighbours = pair.pyramid.subsampling[2].numpy()
    num_ref = int(pair.pyramid.lengths[3][0])
    found = []
    for i, row in enumerate(neighbours):
        fragment = pair.ref_views if i < num_ref else pair.src_views
        x = support[row[row < len(support)]]
        sizes, boxes = [], []
        for view, camera in enumerate(fragment.cameras):
            k = camera.intrinsics
            if view == 0:  # the fragment frame: float32 arithmetic
                p, fx, fy, cx, cy = x, *(np.float32(k[a, b]) for a, b in ((0, 0), (1, 1), (0, 2), (1, 2)))
            else:  # world = R1 x + t1, camera = R_v^T (world - t_v), float64
                first, pose = fragment.cameras[0].camera_to_world, camera.camera_to_world
                world = x.astype(np.float64) @ first[:3, :3].T + first[:3, 3]
                p, fx, fy, cx, cy = (world - pose[:3, 3]) @ pose[:3, :3], k[0, 0], k[1, 1], k[0, 2], k[1, 2]
            u = np.round(p[:, 0] * fx / p[:, 2] + cx)
            v = np.round(p[:, 1] * fy / p[:, 2] + cy)
            w = np.array([np.clip(u.min(), 0, 640), np.clip(u.max(), 0, 640)], dtype=np.int32)
            h = np.array([np.clip(v.min(), 0, 480), np.clip(v.max(), 0, 480)], dtype=np.int32)
            sizes.append((w[1] - w[0], h[1] - h[0]))
            boxes.append((w[0], h[0], w[1], h[1]))
        s1, s2, s3 = (sum(s) for s in sizes)
        ok = [min(s) >= min_size for s in sizes]
        if ok[0] and s1 >= s2 and s1 >= s3:
            view = 0
        elif ok[1] and not s1 >= s2 and s2 >= s3:
            view = 1
        elif ok[2]:
            view = 2
        else:
            continue
        found.append((i, view, boxes[view]))
    return found


def test_patch_indices_and_lengths_match_the_official_collate(pair, patches):
    assert patches.lengths.tolist() == pair.inputs["img_patch_length"].tolist() == [405, 277]
    np.testing.assert_array_equal(patches.superpoint_index.numpy(), pair.inputs["img_patch_idx"])
    assert patches.images.shape == (682, 64, 64, 3) and patches.images.dtype == torch.float32


def test_boxes_and_views_follow_the_rule(pair, patches):
    expected = rule_boxes(pair)
    assert [i for i, _, _ in expected] == patches.superpoint_index.tolist()
    assert [v for _, v, _ in expected] == patches.views.tolist()
    np.testing.assert_array_equal(np.array([b for _, _, b in expected]), patches.boxes.numpy())
    assert set(patches.views.tolist()) == {0, 1, 2}  # every branch of the cascade is exercised


def test_patch_pixels_match_the_official_patches(pair, patches):
    expected = pair.inputs["img_patch_uint8"]
    images = patches.images.numpy()
    assert np.abs(images - expected.astype(np.float32) / np.float32(255)).max() <= 1 / 255 + 1e-7
    codes = np.round(images * 255).astype(np.uint8)
    np.testing.assert_array_equal(images, codes.astype(np.float32) / np.float32(255))  # exactly code / 255
    if PIL.__version__ == "13.0.0":  # the fixture's Pillow: every patch is bit-exact
        assert (codes == expected).all(axis=(1, 2, 3)).sum() == 682


def test_images_are_read_lazily_from_the_cameras(pair, patches):
    lazy = LargestBoxPatchBuilder()(pair.pyramid, pair.ref_views, pair.src_views)
    assert torch.equal(lazy.images, patches.images) and torch.equal(lazy.boxes, patches.boxes)


@pytest.mark.parametrize("cloud", ["ref", "src"])
def test_undoing_the_augmentation_rotation_gives_the_same_patches(pair, patches, cloud):
    rotation = Rotation.from_euler("zyx", [0.7, 2.1, 4.0]).as_matrix()
    pyramid = pair.pyramid
    points = pyramid.points[2].numpy().copy()
    part = slice(0, int(pyramid.lengths[2][0])) if cloud == "ref" else slice(int(pyramid.lengths[2][0]), None)
    points[part] = points[part] @ rotation.T.astype(np.float32)  # SPEC 3.2: X <- X R_a^T
    rotated = dataclasses.replace(pyramid, points=[*pyramid.points[:2], torch.from_numpy(points), pyramid.points[3]])
    builder = LargestBoxPatchBuilder()
    args = (rotated, pair.ref_views, pair.src_views, pair.ref_images, pair.src_images)
    undone = builder(*args, augmentation=Augmentation(rotation, cloud))
    for field in ("superpoint_index", "lengths", "views", "boxes", "images"):
        assert torch.equal(getattr(undone, field), getattr(patches, field)), field
    assert not torch.equal(builder(*args).boxes, patches.boxes)  # the rotation does matter


def test_official_augmentation_record():
    assert Augmentation.from_official(np.eye(3), 0.7).cloud == "ref"
    assert Augmentation.from_official(np.eye(3), 0.5).cloud == "src"
    with pytest.raises(ValueError, match="'ref' or 'src'"):
        Augmentation(np.eye(3), "both")


# ------------------------------------------------------------------------------ synthetic scenes
def grid(centre, half=0.2, n=3):
    offsets = np.linspace(-half, half, n)
    return np.array([[centre[0] + a, centre[1] + b, centre[2]] for a in offsets for b in offsets], dtype=np.float32)


def two_level_pyramid(ref_support, src_support, ref_rows, src_rows):
    """A 2-level pyramid whose last subsampling list holds the given (local) neighbourhoods."""
    n_ref, total = len(ref_support), len(ref_support) + len(src_support)
    width = max(len(r) for r in ref_rows + src_rows)
    rows = [list(r) for r in ref_rows] + [[j + n_ref for j in r] for r in src_rows]
    subsampling = torch.tensor([r + [total] * (width - len(r)) for r in rows], dtype=torch.long)
    support = torch.from_numpy(np.concatenate([ref_support, src_support]))
    nodes = torch.zeros((len(rows), 3))
    empty = torch.zeros((0, 1), dtype=torch.long)
    return PointPyramid([support, nodes], [torch.tensor([n_ref, len(src_support)]), torch.tensor([len(ref_rows), len(src_rows)])],
                        [empty, empty], [subsampling], [empty])


def views_at(*z_offsets, width=640, height=480, k=K_3DMATCH):
    """Cameras looking down +z, moved forward by each z offset (the first, the fragment frame, by 0)."""
    cameras = []
    for i, dz in enumerate(z_offsets):
        pose = np.eye(4)
        pose[2, 3] = dz
        cameras.append(Camera(k, pose, width, height, frame_id=i))
    return FragmentViews(cameras)


def random_images(count, width=640, height=480, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(count)]


def test_superpoints_projecting_nowhere_get_no_patch():
    ref_support = np.concatenate([grid((0, 0, 2)), grid((50, 0, 2))])  # the second grid is far right of the image
    src_support = grid((0, 0, 2))
    pyramid = two_level_pyramid(ref_support, src_support, [range(9), range(9, 18), []], [range(9)])
    out = LargestBoxPatchBuilder()(pyramid, views_at(0), views_at(0), random_images(1), random_images(1, seed=1))
    assert out.superpoint_index.tolist() == [0, 3] and out.lengths.tolist() == [1, 1]
    # u = 320 -+ 0.2 * 585 / 2 = 261.5, 378.5 and v = 181.5, 298.5: rounded half to even.
    assert out.boxes[0].tolist() == [262, 182, 378, 298]


def test_small_boxes_are_rejected():
    support = grid((0, 0, 2), half=0.01)  # 6 px wide at 2 m, 23 px at 0.5 m
    pyramid = two_level_pyramid(support, support, [range(9)], [range(9)])
    out = LargestBoxPatchBuilder()(pyramid, views_at(0), views_at(0, 1.5), random_images(1), random_images(2))
    assert out.superpoint_index.tolist() == [1] and out.views.tolist() == [1]
    assert out.images.shape == (1, 64, 64, 3)


@pytest.mark.parametrize(("z_offsets", "view"), [((0, 0, 0), 0), ((0, 0.5, 0.5), 1), ((0, 0, 0.5), 2), ((0, 0.3, 0.5), 2)])
def test_view_cascade(z_offsets, view):
    # Off the half-pixel boundaries, where view 0's float32 rounding can differ from the others' float64.
    support = grid((0.013, 0.007, 2))
    pyramid = two_level_pyramid(support, support, [range(9)], [range(9)])
    views = views_at(*z_offsets)
    out = LargestBoxPatchBuilder()(pyramid, views, views, random_images(3), random_images(3))
    assert out.views.tolist() == [view, view]


def test_colour_resized_to_color_size():
    support = grid((0.1, -0.05, 2))
    pyramid = two_level_pyramid(support, support, [range(9)], [range(9)])
    big = [cv2.resize(image, (1280, 960), interpolation=cv2.INTER_CUBIC) for image in random_images(1)]
    small = [cv2.resize(image, (640, 480), interpolation=cv2.INTER_AREA) for image in big]
    k_big = K_3DMATCH * [[2], [2], [1]]
    resized = LargestBoxPatchBuilder(color_size=(640, 480))(
        pyramid, views_at(0, width=1280, height=960, k=k_big), views_at(0, width=1280, height=960, k=k_big), big, big)
    direct = LargestBoxPatchBuilder()(pyramid, views_at(0), views_at(0), small, small)
    assert torch.equal(resized.boxes, direct.boxes) and torch.equal(resized.images, direct.images)


def test_bad_images_are_reported():
    support = grid((0, 0, 2))
    pyramid = two_level_pyramid(support, support, [range(9)], [range(9)])
    with pytest.raises(ValueError, match="colour image is 320x240"):
        LargestBoxPatchBuilder()(pyramid, views_at(0), views_at(0), random_images(1, 320, 240), random_images(1))
    with pytest.raises(ValueError, match="no colour image file"):
        LargestBoxPatchBuilder()(pyramid, views_at(0), views_at(0))


def test_config_builds_the_builder():
    builder = build("patch_builder", OmegaConf.load(CONF / "patch_builder" / "bbox_largest.yaml"))
    assert isinstance(builder, LargestBoxPatchBuilder)
    assert (builder.patch_size, builder.min_size, builder.color_size) == (64, 10, None)


def test_undoing_a_scaling_gives_the_same_boxes(pair, patches):
    pyramid = pair.pyramid
    scaled = dataclasses.replace(pyramid, points=[*pyramid.points[:2], pyramid.points[2] * 1.1, pyramid.points[3]])
    args = (scaled, pair.ref_views, pair.src_views, pair.ref_images, pair.src_images)
    undone = LargestBoxPatchBuilder()(*args, augmentation=Augmentation(np.eye(3), "ref", scale=1.1))
    # x * 1.1 / 1.1 is not always x in float32, so a box edge may move by a pixel
    assert torch.equal(undone.superpoint_index, patches.superpoint_index)
    assert (undone.boxes - patches.boxes).abs().max() <= 1
