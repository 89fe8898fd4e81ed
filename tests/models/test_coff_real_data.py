"""CoFF end to end on real data: the GeoTransformer demo pair (3DMatch redkitchen cloud_bin_0 / 6)
with its real RGB-D frames, views chosen as the official scripts do, pixel features and patches
computed from the images, ``model=coff`` in ``all_valid`` mode with seeded weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import coff
from coff.api import build_pipeline, pipeline_config
from coff.cross_modal.pixel_features import official_frame_ids
from coff.data.cameras import FragmentViews

SMALL_COFF = ["model=coff", "backbone.init_dim=32", "backbone.group_norm=8", "matcher.input_dim=512",
              "image_encoder@pixel_encoder=small_unet"]


@pytest.fixture(scope="module")
def pair(shared_path):
    demo, raw = shared_path("data", "geotransformer_demo"), shared_path("data", "7scenes_redkitchen_3dmatch")
    # fragment k = frames 50k .. 50k+49; views [first, last, middle] (SPEC 2.1)
    views = [FragmentViews.from_3dmatch_frames(raw / "frames", official_frame_ids(first, first + 49),
                                               raw / "camera-intrinsics.txt") for first in (0, 300)]
    points = [np.load(demo / "ref.npy").astype(np.float32), np.load(demo / "src.npy").astype(np.float32)]
    return points, views


@pytest.fixture(scope="module")
def run(pair):
    points, views = pair
    torch.manual_seed(0)
    model = build_pipeline(pipeline_config(SMALL_COFF), torch.device("cpu"), require_weights=False)
    model.eval()
    with torch.no_grad():
        pyramid = model.build_pyramid(*points)
        out = model.register_points(*points, ref_views=views[0], src_views=views[1])
        patches = model.patch_builder(pyramid, *views)
    return model, pyramid, patches, out


def predicted_pixel_coverage(points, views):
    """Fraction of points some view sees at full resolution: in the image, in front, depth within 10 cm."""
    seen = np.zeros(len(points), dtype=bool)
    for v, camera in enumerate(views.cameras):
        cam = np.asarray(views.to_camera(points, v), dtype=np.float64)
        k, depth = camera.intrinsics, camera.read_depth()
        with np.errstate(divide="ignore", invalid="ignore"):
            u, w = cam[:, 0] * k[0, 0] / cam[:, 2] + k[0, 2], cam[:, 1] * k[1, 1] / cam[:, 2] + k[1, 2]
        inside = (cam[:, 2] > 0) & (u >= 0) & (u < camera.width) & (w >= 0) & (w < camera.height)
        d = np.zeros(len(points), dtype=np.float32)
        d[inside] = depth[w[inside].astype(int), u[inside].astype(int)]
        seen |= inside & (np.abs(cam[:, 2] - d) < 0.1)
    return seen.mean()


def test_pixel_coverage_is_what_projection_predicts(pair, run):
    points, views = pair
    info = run[3].info
    for side, i in (("ref", 0), ("src", 1)):
        expected = predicted_pixel_coverage(points[i], views[i])
        assert 0.6 < info[f"{side}_pixel_coverage"] <= 1.0
        assert abs(info[f"{side}_pixel_coverage"] - expected) < 0.05, (side, info, expected)


def test_superpoints_in_view_get_patches(run):
    _, pyramid, patches, out = run
    num_ref = int(pyramid.lengths[-1][0])
    has_patch = np.zeros(int(pyramid.lengths[-1].sum()), dtype=bool)
    has_patch[patches.superpoint_index.numpy()] = True
    assert out.info["ref_patch_coverage"] == pytest.approx(has_patch[:num_ref].mean())
    assert 0.6 < out.info["ref_patch_coverage"] <= 1.0 and 0.6 < out.info["src_patch_coverage"] <= 1.0


def test_patches_show_the_right_part_of_the_image(pair, run):
    """Project each superpoint into the view its patch came from; the patch's colour at that spot must
    be the image's colour there (and not merely any image colour)."""
    _, views = pair
    _, pyramid, patches, _ = run
    num_ref = int(pyramid.lengths[-1][0])
    nodes = pyramid.points[-1].numpy()
    errors, shuffled = [], []
    rng = np.random.default_rng(0)
    images = {}
    for p, (index, view, box) in enumerate(zip(patches.superpoint_index.tolist(), patches.views.tolist(),
                                              patches.boxes.numpy())):
        side = 0 if index < num_ref else 1
        camera = views[side].cameras[view]
        image = images.setdefault((side, view), camera.read_color().astype(np.float32) / 255)
        x, y, z = np.asarray(views[side].to_camera(nodes[index:index + 1], view), dtype=np.float64)[0]
        u, v = x * camera.intrinsics[0, 0] / z + camera.intrinsics[0, 2], y * camera.intrinsics[1, 1] / z + camera.intrinsics[1, 2]
        u0, v0, u1, v1 = box
        if not (u0 + 2 <= u < u1 - 2 and v0 + 2 <= v < v1 - 2):
            continue
        pu, pv = int((u - u0) / (u1 - u0) * 64), int((v - v0) / (v1 - v0) * 64)
        patch_colour = patches.images[p, pv, pu].numpy()
        errors.append(np.abs(patch_colour - image[int(v), int(u)]).mean())
        shuffled.append(np.abs(patch_colour - image[rng.integers(0, 480), rng.integers(0, 640)]).mean())
    assert len(errors) > 0.5 * len(patches.superpoint_index)
    assert np.median(errors) < 0.05 and np.median(errors) < 0.3 * np.median(shuffled)


def test_registration_runs_without_ground_truth(run):
    out = run[3]
    assert out.estimate.transform.shape == (4, 4) and len(out.correspondences) > 0
    rotation = out.estimate.transform[:3, :3].double()
    assert torch.allclose(rotation @ rotation.T, torch.eye(3, dtype=torch.float64), atol=1e-5)


def test_coff_register_from_camera_files(pair, tmp_path, shared_path):
    points, views = pair
    files = []
    for i, fragment in enumerate(views):
        payload = {"views": [{"color": str(c.color_path), "depth": str(c.depth_path), "intrinsics": c.intrinsics.tolist(),
                              "width": c.width, "height": c.height, "camera_to_world": c.camera_to_world.tolist()}
                             for c in fragment.cameras]}
        files.append(tmp_path / f"views{i}.json")
        files[-1].write_text(json.dumps(payload))
    np.save(tmp_path / "ref.npy", points[0])
    np.save(tmp_path / "src.npy", points[1])
    weights = tmp_path / "small_coff.pth"
    torch.manual_seed(0)
    torch.save({"model": build_pipeline(pipeline_config(SMALL_COFF), torch.device("cpu"), require_weights=False).state_dict()},
               weights)
    result = coff.register(tmp_path / "ref.npy", tmp_path / "src.npy", checkpoint=weights, overrides=SMALL_COFF,
                           ref_views=files[0], src_views=files[1])
    assert result.pipeline == "coff" and set(result.info) >= {"ref_pixel_coverage", "src_patch_coverage"}
    with pytest.raises(ValueError, match="needs the RGB-D views|no camera views given"):
        coff.register(tmp_path / "ref.npy", tmp_path / "src.npy", checkpoint=weights, overrides=SMALL_COFF)
