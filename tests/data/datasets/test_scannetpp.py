"""The ``scannetpp`` dataset on a tree in OFF's ScanNet++ layout (SPEC 2.3), synthesised from real data.

Synthesised: scene "8b5caf3398" = redkitchen fragments 0-2 (real ScanNet++ fragments span 20 frames;
these span 50, so ``sid, eid = 50k, 50k+49``). Colour = the real 640x480 frames upscaled to 1920x1440,
depth = the real depth resampled (nearest) to 256x192, ``pose_intrinsic_imu.json`` = the real poses
(identity for frames not staged) and K scaled to 1920x1440. Pairs follow ScanNet++'s convention:
``pcd0 = cloud_bin_j`` (ref, the larger id), ``pcd1 = cloud_bin_i``, ``T = inv(P_j) P_i``; gt.log
blocks ``i j 50``. Pixel features are markers (column 0 = point index); every third point is "valid".
"""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from coff.data.benchmark import LogEntry, overlap_ratio, write_gt_log
from coff.data.cameras import CameraError
from coff.data.datasets import ScanNetppDataset

SCENE = "8b5caf3398"
FRAGMENTS = range(3)


def build_scannetpp_tree(root: Path, redkitchen: Path) -> Path:
    data = root / "data" / "test" / SCENE
    data.mkdir(parents=True)
    scene_dir = root / "image" / SCENE
    (scene_dir / "rgb").mkdir(parents=True)
    (scene_dir / "depth").mkdir()
    frames = redkitchen / "images"
    k_rgb = np.loadtxt(redkitchen / "camera-intrinsics.txt") * np.array([[3], [3], [1]])
    poses = {}
    for k in FRAGMENTS:
        xyz = np.load(redkitchen / "fragments" / f"cloud_bin_{k}.npz")["xyz"]
        feats = np.ones((len(xyz), 4), np.float32)
        feats[:, 0] = np.arange(len(xyz))
        np.savez(data / f"cloud_bin_{k}.npz", xyz=xyz, rgb=np.zeros_like(xyz), img_feats=feats,
                 idx_img_feats_valid=np.arange(0, len(xyz), 3, dtype=np.int64))
        pose = np.loadtxt(frames / f"frame-{50 * k:06d}.pose.txt")
        body = "\n".join(" ".join(f"{v:.9f}" for v in row) for row in pose)
        (data / f"cloud_bin_{k}.pose.txt").write_text(f"{SCENE} {SCENE} {50 * k} {50 * k + 49}\n{body}\n")
        for fid in (50 * k, 50 * k + 24, 50 * k + 49):
            Image.open(frames / f"frame-{fid:06d}.color.jpg").resize((1920, 1440)).save(scene_dir / "rgb" / f"frame_{fid:06d}.jpg")
            depth = Image.open(frames / f"frame-{fid:06d}.depth.png").resize((256, 192), Image.NEAREST)
            depth.save(scene_dir / "depth" / f"frame_{fid:06d}.png")
            poses[fid] = np.loadtxt(frames / f"frame-{fid:06d}.pose.txt")
    cameras = {f"frame_{fid:06d}": {"pose": poses.get(fid, np.eye(4)).tolist(), "intrinsic": k_rgb.tolist(),
                                    "timestamp": fid / 60} for fid in range(150)}
    (scene_dir / "pose_intrinsic_imu.json").write_text(json.dumps(cameras))
    pairs, log = [], []
    for i in FRAGMENTS:
        for j in FRAGMENTS:
            if i < j:
                t = np.linalg.inv(poses[50 * j]) @ poses[50 * i]  # maps i into j
                pairs.append({"pcd0": f"test/{SCENE}/cloud_bin_{j}.npz", "pcd1": f"test/{SCENE}/cloud_bin_{i}.npz",
                              "rotation": t[:3, :3], "translation": t[:3, 3], "overlap": 0.4,
                              "scene_name": SCENE, "frag_id0": j, "frag_id1": i})
                log.append(LogEntry(i, j, 50, t))
    (root / "metadata").mkdir()
    with open(root / "metadata" / "ScanNetpp_test.pkl", "wb") as f:
        pickle.dump(pairs, f)
    write_gt_log(root / "metadata" / "benchmarks" / "ScanNetpp_test" / SCENE / "gt.log", log)
    return root


@pytest.fixture(scope="module")
def tree(shared_path, tmp_path_factory):
    return build_scannetpp_tree(tmp_path_factory.mktemp("ScanNetpp"), shared_path("data", "redkitchen_fragments"))


def test_views_and_camera_sizes(tree):
    item = ScanNetppDataset(tree, point_limit=None)[0]
    assert (item.ref_id, item.src_id) == (1, 0) and item.benchmark == "ScanNetpp_test"
    assert item.ref_views.frame_ids == [50, 99, 74] and item.src_views.frame_ids == [0, 49, 24]
    camera = item.ref_views.cameras[1]
    assert camera.color_path.name == "frame_000099.jpg" and camera.depth_path.name == "frame_000099.png"
    assert camera.size == (1920, 1440) and camera.depth_size == (256, 192) and camera.intrinsics[0, 0] == 3 * 585
    assert camera.read_color().shape == (1440, 1920, 3) and camera.read_depth().shape == (192, 256)
    assert item.ref_views.first_view_is_fragment_frame
    cameras = json.loads((tree / "image" / SCENE / "pose_intrinsic_imu.json").read_text())
    assert np.allclose(camera.camera_to_world, cameras["frame_000099"]["pose"])


def test_gt_maps_src_into_the_larger_id_ref(tree):
    dataset = ScanNetppDataset(tree, point_limit=None, views=False)
    for item in (dataset[0], dataset[2]):
        good = overlap_ratio(item.ref_points, item.src_points, item.transform)
        perturbed = item.transform.copy()
        perturbed[:3, 3] += 0.05
        assert good > 0.5 and overlap_ratio(item.ref_points, item.src_points, perturbed) < good - 0.2
    from_log = ScanNetppDataset(tree, source="gt_log", point_limit=None, views=False)
    assert [(p["frag_id0"], p["frag_id1"]) for p in from_log.pairs] == [(1, 0), (2, 0), (2, 1)]
    assert np.allclose(from_log[2].transform, dataset[2].transform, atol=1e-8)


def test_crop_keeps_valid_points_and_crop_bug_misaligns_features(tree):
    limit = 3000
    fixed = ScanNetppDataset(tree, point_limit=limit, views=False)
    buggy = ScanNetppDataset(tree, point_limit=limit, views=False, crop_bug=True)
    full = np.load(tree / "data" / "test" / SCENE / "cloud_bin_1.npz")
    xyz, valid = full["xyz"], full["idx_img_feats_valid"]
    a, b = fixed[0], buggy[0]
    assert a.ref_points.shape == (limit, 3) and np.array_equal(a.ref_points, b.ref_points)
    expected = xyz[valid][fixed.transforms.rng(0).permutation(valid.size)[:limit]]
    assert np.array_equal(a.ref_points, expected)
    rows = a.ref_pixel_feats[:, 0].astype(int)
    assert np.array_equal(xyz[rows], a.ref_points) and np.all(rows % 3 == 0)  # features follow their points
    bug_rows = b.ref_pixel_feats[:, 0].astype(int)
    assert np.array_equal(bug_rows, fixed.transforms.rng(0).permutation(valid.size)[:limit])  # OFF: img_feats[perm]
    assert np.mean(bug_rows == rows) < 0.01


def test_bad_camera_json_and_depth_size_name_the_file(tree, tmp_path):
    root = tmp_path / "ScanNetpp"
    shutil.copytree(tree, root)
    cameras_file = root / "image" / SCENE / "pose_intrinsic_imu.json"
    cameras = json.loads(cameras_file.read_text())
    broken = json.loads(cameras_file.read_text())
    broken["frame_000050"]["pose"] = broken["frame_000050"]["pose"][:3]
    cameras_file.write_text(json.dumps(broken))
    with pytest.raises(CameraError, match=r"pose_intrinsic_imu\.json: frame 'frame_000050': .*expected a 4x4 matrix, got shape \(3, 4\)"):
        ScanNetppDataset(root)[0]
    cameras_file.write_text(json.dumps({k: v for k, v in cameras.items() if k < "frame_000060"}))
    with pytest.raises(CameraError, match=r"pose_intrinsic_imu\.json: holds 60 frames; frame 99"):
        ScanNetppDataset(root)[0]
    shutil.copy(tree / "image" / SCENE / "pose_intrinsic_imu.json", cameras_file)
    depth = root / "image" / SCENE / "depth" / "frame_000074.png"
    Image.open(depth).resize((640, 480), Image.NEAREST).save(depth)
    with pytest.raises(CameraError, match=r"frame_000074\.png: depth image is 640x480 but the camera expects 256x192"):
        ScanNetppDataset(root)[0]
    (root / "data" / "test" / SCENE / "cloud_bin_1.pose.txt").unlink()
    with pytest.raises(CameraError, match=r"cloud_bin_1\.pose\.txt: fragment pose file not found"):
        ScanNetppDataset(root)[0]


def test_pixel_stage_projects_into_the_256x192_depth(tree):
    from coff.cross_modal.pixel_features import extract_pixel_features
    from coff.registry import build

    item = ScanNetppDataset(tree, point_limit=None, pixel_features=False)[0]
    encoder = build("image_encoder", {"name": "small_unet"}).eval()
    feats = extract_pixel_features(item.ref_points, item.ref_views, encoder, build("view_selector", {"name": "mean"}))
    assert feats.feats.shape == (len(item.ref_points), 128) and feats.coverage > 0.7  # about 80 % on 3DMatch
