"""Pixel-wise image features per point (SPEC 5): projection, depth gate, view selection, fill rule and the
offline extractor, against the official fixture coff_pixel_features_3dmatch and on small synthetic scenes."""

from __future__ import annotations

import functools
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from coff.cross_modal.pixel_features import (
    extract_folder,
    extract_pixel_features,
    find_fragments,
    official_frame_ids,
    project_fragment,
)
from coff.cross_modal.projection import fma_float32, project_points
from coff.cross_modal.view_selectors import ComplementSelector, MeanSelector, RandomSelector, fill_missing
from coff.data.cameras import CameraError, FragmentViews, adjusted_intrinsics
from coff.registry import build
from coff.tools.pixel_fixture import SIDES, resolve_frames_dir
from coff.tools.run_fixture import run_fixture
from tests.fixture_utils import relative_error

FIXTURE = ("fixtures", "coff_pixel_features_3dmatch")


@functools.lru_cache(maxsize=1)
def fixture_results(folder: Path) -> dict[str, np.ndarray]:
    """The fixture runner (``coff.tools.run_fixture`` dispatches pixel-feature folders to
    ``run_pixel_fixture``), once per test session (~30 s: weight recipe and six Res50-UNet forwards)."""
    return run_fixture(folder)


@pytest.fixture(scope="module")
def fixture_dir(shared_path) -> Path:
    return shared_path(*FIXTURE)


@pytest.fixture(scope="module")
def ours(fixture_dir):
    return fixture_results(fixture_dir)


def _load(folder: Path, name: str) -> dict[str, np.ndarray]:
    with np.load(folder / name) as z:
        return {k: z[k] for k in z.files}


# ----------------------------------------------------------------------------------- fixture parity
def test_adjusted_intrinsics_golden_values(fixture_dir):
    k = np.array([[585.0, 0, 320], [0, 585, 240], [0, 0, 1]])
    adj = adjusted_intrinsics(k, (640, 480), (160, 120))
    assert adj[0, 0] == adj[1, 1] == 146.25
    # cy * ((H' - 1) / (H - 1)) as inputs.npz holds it; the README's 59.624217118997915 is the neighbouring
    # double (240 * 119 / 479), an ulp lower; both round to the same float32
    assert adj[0, 2] == 79.62441314553991
    assert adj[1, 2] == 59.62421711899792
    assert np.array_equal(adj, _load(fixture_dir, "inputs.npz")["camera_intrinsics_120x160"])
    as_used = json.loads((fixture_dir / "cameras.json").read_text())["camera_intrinsics_120x160_float32_as_used"]
    assert np.array_equal(adj.astype(np.float32), np.array(as_used, np.float32))


def test_intermediates_are_bit_exact(fixture_dir, ours):
    official = _load(fixture_dir, "intermediates.npz")
    for side in SIDES:
        for name in ("points_cam", "uv", "pixel_rc", "in_image", "depth_120x160"):
            key = f"{side}_{name}"
            assert ours[key].dtype == official[key].dtype, key
            assert np.array_equal(ours[key], official[key]), key


def test_every_official_array_is_produced_and_matches(fixture_dir, ours):
    official = _load(fixture_dir, "features.npz")
    failures = []
    for key, expected in official.items():
        actual = ours[key]
        if actual.shape != expected.shape or actual.dtype != expected.dtype:
            failures.append(f"{key}: {actual.shape} {actual.dtype} vs {expected.shape} {expected.dtype}")
        elif expected.dtype.kind in "biu":  # masks, valid indices, view choices: exact
            if not np.array_equal(actual, expected):
                failures.append(f"{key}: {np.count_nonzero(actual != expected)} entries differ")
        elif (err := relative_error(actual, expected)) > 1e-4:
            failures.append(f"{key}: relative error {err:.3g}")
    assert not failures, "\n".join(failures)


def test_full_width_features_and_their_invariants(fixture_dir, ours):
    official = _load(fixture_dir, "features.npz")
    for side in SIDES:
        n = ours[f"{side}_num_valid_views"]
        complement = ours[f"{side}_img_feats_complement"]
        assert complement.shape == (n.shape[0], 128)
        for name in ("complement", "average", "random"):
            assert ours[f"{side}_img_feats_{name}"].shape == complement.shape
            assert (ours[f"{side}_img_feats_{name}"][n == 0] == 1).all()  # unseen points carry ones
        assert np.array_equal(complement[:, ::2], ours[f"{side}_img_feats_complement_ch2"])
        # average with one valid view is the complement row, bit for bit
        assert np.array_equal(ours[f"{side}_img_feats_average"][n == 1], complement[n == 1])
        # the random quirk: single-view points are ones although listed as valid
        assert (ours[f"{side}_img_feats_random"][n == 1] == 1).all()
        assert np.isin(np.flatnonzero(n == 1), ours[f"{side}_idx_img_feats_valid"]).all()
        assert np.array_equal(ours[f"{side}_idx_img_feats_valid"], official[f"{side}_idx_img_feats_valid"])


def test_frames_dir_resolution(tmp_path, fixture_dir):
    assert resolve_frames_dir(fixture_dir, "shared/data/7scenes_redkitchen_3dmatch/frames/").is_dir()
    assert resolve_frames_dir(fixture_dir, "data/7scenes_redkitchen_3dmatch/frames").is_dir()
    with pytest.raises(FileNotFoundError, match="frames folder 'shared/nowhere' not found; tried"):
        resolve_frames_dir(fixture_dir, "shared/nowhere")


def test_view_order_by_camera_distance_on_the_fixture_views(fixture_dir):
    inputs = _load(fixture_dir, "inputs.npz")
    frames = resolve_frames_dir(fixture_dir, "shared/data/7scenes_redkitchen_3dmatch/frames/")
    views = FragmentViews.from_3dmatch_frames(frames, [0, 49, 24], frames.parent / "camera-intrinsics.txt")
    assert np.array_equal(views.cameras[1].camera_to_world, inputs["ref_camera_to_world"][1])
    distance = np.linalg.norm(views.camera_positions(), axis=1)
    assert distance[0] < 1e-6
    expected = [int(i) for i in np.argsort(distance, kind="stable")]
    assert ComplementSelector(view_order="by_camera_distance").order_views(views) == expected
    assert ComplementSelector().order_views(views) == [0, 1, 2]
    with pytest.raises(ValueError, match="view_order must be one of"):
        ComplementSelector(view_order="nearest")


# --------------------------------------------------------------------------------- float32 projection
def test_fma_is_correctly_rounded():
    rng = np.random.default_rng(0)
    a, b, c = (rng.standard_normal(200_000).astype(np.float32) for _ in range(3))
    ours = fma_float32(a, b, c)
    if np.finfo(np.longdouble).nmant >= 63:  # x87 extended: exact for these magnitudes
        assert np.array_equal(ours, (a.astype(np.longdouble) * b + c).astype(np.float32))
    # 1 + 2^-23 + 2^-24 - 2^-70: float64 rounds it to a float32 halfway point, which ties-to-even would
    # round up; the exact value lies below it
    a, b, c = np.float32(1 + 2**-23), np.float32((1 - 2**-23) * 2**-24), np.float32(1 + 2**-23)
    assert np.float32(np.float64(a) * np.float64(b) + np.float64(c)) == np.float32(1 + 2**-22)
    assert fma_float32(a, b, c) == np.float32(1 + 2**-23)
    assert fma_float32(np.float32(1), np.float32(2**-24), np.float32(1)) == np.float32(1)  # a true tie: to even


def test_projection_truncates_toward_zero_and_gates_strictly():
    k = np.array([[10.0, 0, 8], [0, 10, 6], [0, 0, 1]])
    z = np.float32(2.0)
    # u = 10 x / 2 + 8: x = -1.7 -> u = -0.5 (column 0 by truncation, dropped by floor); x = -1.61 -> u = -0.05
    points = np.array([[-1.7, 0, z], [-1.61, 0, z], [-1.8, 0, z], [0, -1.5, z], [1.4, 1.1, z]], np.float32)
    depth = np.full((12, 16), z, np.float32)
    p = project_points(points, k, depth, (12, 16))
    assert p.pixel_rc[:, 1].tolist()[:3] == [0, 0, -1]
    assert p.in_image.tolist() == [True, True, False, False, True]
    assert p.pixel_rc[4].tolist() == [int(np.trunc(10 * 1.1 / 2 + 6)), int(np.trunc(10 * 1.4 / 2 + 8))]
    # |z - D| == float32(0.1) exactly is not valid (strict), a hair less is
    d = np.float32(0.1)
    z_edge = np.float32(0.1) * 2  # z - D = float32(0.1) exactly in float32
    assert np.float32(z_edge - d) == np.float32(0.1)
    for zz, expected in ((z_edge, False), (np.nextafter(z_edge, np.float32(0)), True)):
        q = project_points(np.array([[0, 0, zz]], np.float32), k, np.full((12, 16), d, np.float32), (12, 16))
        assert q.in_image[0] and q.valid[0] == expected
    # invalid depth (0) fails for any z >= 0.1; z = 0 is out of the image instead of crashing
    q = project_points(np.array([[0, 0, 0.5], [0, 0, 0]], np.float32), k, np.zeros((12, 16), np.float32), (12, 16))
    assert not q.valid.any() and not q.in_image[1]


# ----------------------------------------------------------------------------------------- selectors
def _toy_views():
    """5 points x 3 views x 2 channels; n = 0, 1 (view 2), 2 (views 1, 2), 3, 1 (view 0)."""
    valid = torch.tensor([[0, 0, 0, 1, 1], [0, 0, 1, 1, 0], [0, 1, 1, 1, 0]], dtype=torch.bool)
    feats = torch.stack([torch.full((5, 2), float(v + 1)) for v in range(3)]) * valid[..., None]
    return feats, valid


def test_fill_rule():
    x = torch.tensor([[float("nan"), 2.0], [0.0, 0.0], [0.0, 3.0], [-1.0, 0.5]])
    assert fill_missing(x).tolist() == [[1.0, 2.0], [1.0, 1.0], [0.0, 3.0], [-1.0, 0.5]]


def test_complement_and_mean():
    feats, valid = _toy_views()
    c = ComplementSelector()(feats, valid)
    assert c.view.tolist() == [-1, 2, 1, 0, 0]
    assert c.feats[:, 0].tolist() == [1.0, 3.0, 2.0, 1.0, 1.0]
    m = MeanSelector()(feats, valid)
    assert m.view is None
    assert m.feats[:, 0].tolist() == [1.0, 3.0, 2.5, 2.0, 1.0]  # n = 0: 0/0 = NaN -> 1


def test_random_single_view_quirk_on_and_off():
    feats, valid = _toy_views()
    on = RandomSelector(seed=3)(feats, valid)
    assert on.view[[0, 1, 4]].tolist() == [-1, -1, -1]
    assert on.feats[[1, 4]].eq(1).all()  # single-view points become ones (SPEC 17.11)
    assert on.view[2].item() in (1, 2) and on.view[3].item() in (0, 1, 2)
    assert torch.equal(on.feats[[2, 3], 0], on.view[[2, 3]].float() + 1)
    off = RandomSelector(seed=3, official_single_view_quirk=False)(feats, valid)
    assert off.view.tolist()[:2] == [-1, 2] and off.view[4].item() == 0
    assert off.feats[:, 0].tolist()[:2] == [1.0, 3.0]
    assert torch.equal(off.view[[2, 3]], on.view[[2, 3]])  # same draws: n = 1 points never draw


def test_random_draw_order_is_the_documented_stream():
    feats, valid = _toy_views()
    valid = valid.repeat(1, 50)
    feats = feats.repeat(1, 50, 1)
    n = valid.sum(0).numpy()
    seeded = RandomSelector(seed=0)
    first, second = seeded(feats, valid).view, seeded(feats[:, :7], valid[:, :7]).view  # one stream, two fragments
    torch.manual_seed(0)
    unseeded = RandomSelector()
    assert torch.equal(unseeded(feats, valid).view, first)
    assert torch.equal(unseeded(feats[:, :7], valid[:, :7]).view, second)
    assert not torch.equal(second, first[:7])
    # torch CPU randint(n) = next raw 32-bit MT19937(0) output mod n (fixture README step 8)
    draws = np.flatnonzero(n >= 2)
    raw = np.random.RandomState(0).randint(0, 2**32, size=draws.size, dtype=np.uint64)
    ranks = np.argsort(~valid.numpy(), axis=0, kind="stable")
    k = (raw % n[draws].astype(np.uint64)).astype(np.int64)
    assert np.array_equal(first.numpy()[draws], ranks[k, draws])
    with pytest.raises(ValueError, match="a seed or a generator"):
        RandomSelector(seed=1, generator=torch.Generator())


def test_selectors_are_registered_with_their_configs():
    import coff.cross_modal.view_selectors  # noqa: F401  (registers them)
    from omegaconf import OmegaConf

    conf = Path(__file__).resolve().parents[2] / "coff" / "conf" / "view_selector"
    for name, cls in (("complement", ComplementSelector), ("mean", MeanSelector), ("random", RandomSelector)):
        selector = build("view_selector", OmegaConf.load(conf / f"{name}.yaml"))
        assert type(selector) is cls and selector.view_order == "fixed_official"
    assert build("view_selector", OmegaConf.load(conf / "random.yaml")).official_single_view_quirk is True


# ------------------------------------------------------------------------------- synthetic scenes
class PoolEncoder(nn.Module):
    """Stands in for an image encoder: the 2x2 mean colour, so a feature names the view's colour."""

    def forward(self, images):
        return F.avg_pool2d(images, 2)


K_TOY = np.array([[20.0, 0, 16], [0, 20, 12], [0, 0, 1]])  # 32x24 colour; feature grid 12x16
SIZES = {"feature_size": (12, 16), "image_size": (24, 32)}
COLOURS = [(255, 0, 0), (0, 255, 0), (0, 0, 255)]


def _pose(t=(0.0, 0.0, 0.0), flip=False):
    pose = np.eye(4)
    if flip:  # 180 degrees about y: looks the other way
        pose[:3, :3] = np.diag([-1.0, 1.0, -1.0])
    pose[:3, 3] = t
    return pose


def _write_frame(folder: Path, fid: int, colour, depth_mm, pose, size=(24, 32), depth_size=None):
    folder.mkdir(parents=True, exist_ok=True)
    rgb = np.empty((*size, 3), np.uint8)
    rgb[:] = colour
    cv2.imwrite(str(folder / f"frame-{fid:06d}.color.png"), rgb[..., ::-1])
    depth = np.broadcast_to(np.asarray(depth_mm, np.uint16), depth_size or size)
    cv2.imwrite(str(folder / f"frame-{fid:06d}.depth.png"), np.ascontiguousarray(depth))
    np.savetxt(folder / f"frame-{fid:06d}.pose.txt", pose)


def _scene(folder: Path, poses, depths=None):
    depths = depths or [2000] * len(poses)
    for fid, (pose, depth) in enumerate(zip(poses, depths)):
        _write_frame(folder, fid, COLOURS[fid % 3], depth, pose)
    np.savetxt(folder / "camera-intrinsics.txt", K_TOY)
    return FragmentViews.from_3dmatch_frames(folder, list(range(len(poses))), folder / "camera-intrinsics.txt",
                                             width=32, height=24)


def _plane(z=2.0):
    x, y = np.meshgrid(np.arange(-1.5, 1.51, 0.1), np.arange(-1.0, 1.01, 0.1))
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1).astype(np.float32)


def test_synthetic_scene_selection_and_view_order(tmp_path):
    # view 0 has depth only in its left half; views 1 (x + 1 m) and 2 (x + 0.5 m) see the right part,
    # so complement picks view 1 in the official order and view 2 (nearer) by camera distance
    left = np.zeros((24, 32), np.uint16)
    left[:, :16] = 2000
    views = _scene(tmp_path, [_pose(), _pose((1.0, 0, 0)), _pose((0.5, 0, 0))], [left, 2000, 2000])
    points = _plane()
    proj = project_fragment(points, views, PoolEncoder(), **SIZES)
    valid = proj.valid.numpy()
    both = ~valid[0] & valid[1] & valid[2]
    assert both.sum() > 10 and valid[0].sum() > 10
    fixed = extract_pixel_features(points, views, PoolEncoder(), ComplementSelector(), **SIZES)
    nearest = extract_pixel_features(points, views, PoolEncoder(), ComplementSelector(view_order="by_camera_distance"),
                                     **SIZES)
    assert torch.allclose(fixed.feats[valid[0]], torch.tensor([1.0, 0, 0]), atol=1e-6)
    assert torch.allclose(fixed.feats[both], torch.tensor([0, 1.0, 0]), atol=1e-6)
    assert torch.allclose(nearest.feats[both], torch.tensor([0, 0, 1.0]), atol=1e-6)
    assert torch.equal(fixed.valid_index, torch.from_numpy(np.flatnonzero(valid.any(0))))
    mean = extract_pixel_features(points, views, PoolEncoder(), MeanSelector(), **SIZES)
    assert torch.allclose(mean.feats[both], torch.tensor([0, 0.5, 0.5]), atol=1e-6)
    assert (fixed.feats[~valid.any(0)] == 1).all()


def test_a_view_that_sees_nothing_is_reported(tmp_path, caplog):
    views = _scene(tmp_path, [_pose(), _pose((1.0, 0, 0)), _pose((0, 0.5, 0), flip=True)])
    with caplog.at_level(logging.INFO, logger="coff.cross_modal.pixel_features"):
        proj = project_fragment(_plane(), views, PoolEncoder(), **SIZES)
        feats = extract_pixel_features(_plane(), views, PoolEncoder(), ComplementSelector(), **SIZES)
    assert proj.empty_views == [2] and proj.valid[2].sum() == 0
    assert "view 2 (frame 2) sees none" in caplog.text
    assert feats.valid_index.numel() > 0


def test_a_fragment_no_view_sees_runs_geometry_only(tmp_path):
    views = _scene(tmp_path, [_pose(), _pose((1.0, 0, 0)), _pose((0, 0.5, 0), flip=True)])
    points = _plane(z=10.0)  # depth says 2 m: the gate rejects every point in every view
    with pytest.warns(UserWarning, match="geometry-only"):
        feats = extract_pixel_features(points, views, PoolEncoder(), MeanSelector(), **SIZES)
    assert feats.feats.shape == (points.shape[0], 3) and (feats.feats == 1).all()
    assert feats.valid_index.numel() == 0 and feats.valid_index.dtype == torch.int64


def test_bad_inputs_are_clear_errors(tmp_path):
    views = _scene(tmp_path, [_pose(), _pose((1.0, 0, 0))])
    with pytest.raises(CameraError, match=r"has 2 views \(frames \[0, 1\]\) but num_images = 3"):
        extract_pixel_features(_plane(), views, PoolEncoder(), ComplementSelector(), num_images=3, **SIZES)
    _write_frame(tmp_path, 1, COLOURS[1], 2000, _pose(), size=(48, 64))
    with pytest.raises(CameraError, match=r"frame-000001\.color\.png: colour image is 64x48 but the camera expects 32x24"):
        extract_pixel_features(_plane(), views, PoolEncoder(), ComplementSelector(), **SIZES)
    _write_frame(tmp_path, 1, COLOURS[1], 2000, _pose(), depth_size=(12, 16))
    with pytest.raises(CameraError, match=r"frame-000001\.depth\.png: depth image is 16x12"):
        extract_pixel_features(_plane(), views, PoolEncoder(), ComplementSelector(), **SIZES)
    with pytest.raises(ValueError, match=r"gave a \(6, 8\) map"):
        extract_pixel_features(_plane(), views.reordered([0]), nn.Sequential(PoolEncoder(), PoolEncoder()),
                               ComplementSelector(), **SIZES)


# ---------------------------------------------------------------------------------- offline folders
def test_official_frame_ids():
    assert official_frame_ids(0, 49) == [0, 49, 24]
    assert official_frame_ids(300, 349) == [300, 349, 324]
    assert official_frame_ids(0, 49, 5) == [0, 49, 24, 12, 36]
    assert official_frame_ids(0, 49, 4) == [0, 49, 12, 36]
    assert official_frame_ids(0, 49, 1) == [0]
    with pytest.raises(ValueError, match="1..5"):
        official_frame_ids(0, 49, 6)


def _fragment_tree(root: Path, nested: bool):
    frags = root / "fragments" / "scene-a"
    frags.mkdir(parents=True)
    frames = root / "image"
    frame_folder = frames / "scene-a" / "seq-01" if nested else frames
    for fid, pose in zip((0, 2, 1), (_pose(), _pose((1.0, 0, 0)), _pose((0, 0.5, 0), flip=True))):
        _write_frame(frame_folder, fid, COLOURS[fid], 2000, pose)
    np.savetxt((frames / "scene-a" if nested else frames) / "camera-intrinsics.txt", K_TOY)
    np.save(frags / "cloud_bin_0.npy", _plane().astype(np.float64))
    (frags / "cloud_bin_0.info.txt").write_text("scene-a\tseq-01\t0\t2\t\n" + "1 0 0 0\n" * 4)
    np.save(frags / "cloud_bin_1.npy", _plane(z=10.0))
    (frags / "cloud_bin_1.info.txt").write_text("scene-a seq-01 0 2\n")
    np.save(frags / "cloud_bin_2.npy", _plane())  # no info.txt: not a fragment
    return root / "fragments", frames


@pytest.mark.parametrize("nested", [False, True], ids=["flat", "3dmatch"])
def test_extract_folder_writes_atomically_and_skips_existing(tmp_path, nested):
    fragments, frames = _fragment_tree(tmp_path, nested)
    out = tmp_path / "out"
    kwargs = dict(color_size=(24, 32), progress=False, **SIZES)
    with pytest.warns(UserWarning, match="geometry-only"):
        summary = extract_folder(fragments, frames, None, out, PoolEncoder(), ComplementSelector(), **kwargs)
    assert [s["status"] for s in summary] == ["written", "written"]
    assert sorted(p.name for p in (out / "scene-a").iterdir()) == [  # no temp files
        "cloud_bin_0.info.txt", "cloud_bin_0.npz", "cloud_bin_1.info.txt", "cloud_bin_1.npz"]
    assert (out / "scene-a" / "cloud_bin_1.info.txt").read_text() == "scene-a seq-01 0 2\n"  # so it reads as a fragment
    with np.load(out / "scene-a" / "cloud_bin_0.npz") as z:
        assert sorted(z.files) == ["idx_img_feats_valid", "img_feats", "xyz"]
        assert z["xyz"].dtype == np.float32 and np.array_equal(z["xyz"], _plane())
        assert z["img_feats"].dtype == np.float32 and z["img_feats"].shape == (_plane().shape[0], 3)
        assert z["idx_img_feats_valid"].dtype == np.int64 and z["idx_img_feats_valid"].size > 0
        assert np.allclose(z["img_feats"][z["idx_img_feats_valid"][0]], [1, 0, 0], atol=1e-6)  # view 0 = frame 0
    assert summary[0]["frames"] == [0, 2, 1] and summary[0]["frames_seeing_no_point"] == [1]
    stamp = (out / "scene-a" / "cloud_bin_0.npz").stat().st_mtime_ns
    again = extract_folder(fragments, frames, None, out, PoolEncoder(), ComplementSelector(), **kwargs)
    assert [s["status"] for s in again] == ["skipped (exists)"] * 2
    assert (out / "scene-a" / "cloud_bin_0.npz").stat().st_mtime_ns == stamp


def test_extract_folder_failures_leave_no_partial_output(tmp_path):
    fragments, frames = _fragment_tree(tmp_path, nested=False)

    class Broken(nn.Module):
        def forward(self, images):
            raise RuntimeError("encoder failed")

    with pytest.raises(RuntimeError, match="encoder failed"):
        extract_folder(fragments, frames, None, tmp_path / "out", Broken(), ComplementSelector(), progress=False,
                       color_size=(24, 32), **SIZES)
    assert not any(p.is_file() for p in (tmp_path / "out").rglob("*"))
    (fragments / "scene-a" / "cloud_bin_0.info.txt").write_text("scene-a seq-01\n")
    with pytest.raises(CameraError, match=r"cloud_bin_0\.info\.txt: line 1 must be"):
        extract_folder(fragments, frames, None, tmp_path / "out", PoolEncoder(), ComplementSelector(), progress=False,
                       color_size=(24, 32), **SIZES)
    with pytest.raises(FileNotFoundError, match="no cloud_bin_<k>"):
        extract_folder(tmp_path / "image", frames, None, tmp_path / "out", PoolEncoder(), ComplementSelector())
    (frames / "frame-000001.pose.txt").unlink()
    (fragments / "scene-a" / "cloud_bin_0.info.txt").write_text("scene-a seq-01 0 2\n")
    with pytest.raises(CameraError, match=r"fragment .*cloud_bin_0\.npy: .*frame-000001\.pose\.txt: pose file not found"):
        extract_folder(fragments, frames, None, tmp_path / "out", PoolEncoder(), ComplementSelector(), progress=False,
                       color_size=(24, 32), **SIZES)


def test_find_fragments_prefers_pth_and_sorts_like_official(tmp_path):
    for k in (10, 2):
        for ext in (".npz", ".pth"):
            (tmp_path / f"cloud_bin_{k}{ext}").write_bytes(b"")
        (tmp_path / f"cloud_bin_{k}.info.txt").write_text("s q 0 1\n")
    assert [p.name for p in find_fragments(tmp_path)] == ["cloud_bin_10.pth", "cloud_bin_2.pth"]


def test_cli_on_real_frames_with_the_small_unet(tmp_path, shared_path, capsys):
    import argparse

    from coff.cli.extract_pixel_features import add_parser

    data = shared_path("data", "redkitchen_fragments")
    frags = tmp_path / "fragments"
    frags.mkdir()
    for name in ("cloud_bin_0.npz", "cloud_bin_0.info.txt"):
        (frags / name).write_bytes((data / "fragments" / name).read_bytes())
    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["extract-pixel-features", "--fragments", str(frags), "--frames", str(data / "images"),
                              "--intrinsics", str(data / "camera-intrinsics.txt"), "--out", str(tmp_path / "out"),
                              "--encoder", "small_unet", "--selector", "random", "--seed", "0"])
    torch.manual_seed(0)
    assert args.func(args) == 0
    printed = capsys.readouterr()
    assert "1 fragments written" in printed.out and "random weights" in printed.err
    with np.load(tmp_path / "out" / "cloud_bin_0.npz") as z:
        assert z["img_feats"].shape == (z["xyz"].shape[0], 128)
        coverage = z["idx_img_feats_valid"].size / z["xyz"].shape[0]
    assert 0.7 < coverage < 0.95  # the data README: ~80 % of points are seen by one of the three views
