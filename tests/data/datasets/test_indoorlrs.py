"""The ``indoorlrs`` dataset on a tree in OFF's IndoorLRS layout (SPEC 2.2), synthesised from real data.

Synthesised: scene "apartment" = redkitchen fragments 0-3 moved into an IndoorLRS-like fragment
frame. Fragment k's frame sits at ``F_k = P_50k @ D_k`` in the world (``pose_slac``), with ``D_k`` a
made-up rigid offset, so the fragment is NOT in its first camera's frame; its points are the real
fragment's mapped by ``D_k^-1``. The views are the real frames 50k, 50k+24, 50k+49 (first, middle,
last), named by frame number in rgb/ and depth/, with their real poses in ``pose_apartment.log``. GT
``T_ij = F_i^-1 F_j`` from the real poses; the metadata pkl (GeoTransformer format, ``.ply`` paths as
OFF's) and gt.log are written from it. Pixel features are 4-d markers as in test_threedmatch.
"""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from coff.data.benchmark import LogEntry, overlap_ratio, write_gt_log
from coff.data.cameras import CameraError
from coff.data.datasets import IndoorLRSDataset
from coff.data.datasets.indoorlrs import read_pose_blocks

SCENE = "apartment"
FRAGMENTS = range(4)


def offset(k: int) -> np.ndarray:
    d = np.eye(4)
    d[:3, :3] = Rotation.from_rotvec([0.2, -0.4 + 0.1 * k, 0.3]).as_matrix()
    d[:3, 3] = [0.3, -0.2, 0.5 + 0.1 * k]
    return d


def write_blocks(path: Path, matrices: list[np.ndarray]) -> None:
    lines = []
    for i, m in enumerate(matrices):
        lines.append(f"{i} {i} {len(matrices)}")
        lines += [" ".join(f"{v:.12f}" for v in row) for row in m]
    path.write_text("\n".join(lines) + "\n")


def build_indoorlrs_tree(root: Path, redkitchen: Path) -> Path:
    data = root / "data" / "test" / SCENE
    data.mkdir(parents=True)
    image = root / "image"
    (image / SCENE / "rgb").mkdir(parents=True)
    (image / SCENE / "depth").mkdir(parents=True)
    shutil.copy(redkitchen / "camera-intrinsics.txt", image / "camera-intrinsics.txt")
    frames = redkitchen / "images"
    fragment_poses, view_poses = [], []
    for k in FRAGMENTS:
        first_pose = np.loadtxt(frames / f"frame-{50 * k:06d}.pose.txt")
        fragment_poses.append(first_pose @ offset(k))
        xyz = np.load(redkitchen / "fragments" / f"cloud_bin_{k}.npz")["xyz"].astype(np.float64)
        d_inv = np.linalg.inv(offset(k))
        points = (xyz @ d_inv[:3, :3].T + d_inv[:3, 3]).astype(np.float32)
        feats = np.ones((len(points), 4), np.float32)
        feats[:, 0], feats[:, 1] = np.arange(len(points)), k
        np.savez(data / f"mesh_{k}.npz", xyz=points, rgb=np.zeros_like(points), img_feats=feats,
                 idx_img_feats_valid=np.arange(len(points)))
        for fid in (50 * k, 50 * k + 24, 50 * k + 49):  # [first, middle, last]
            shutil.copy(frames / f"frame-{fid:06d}.color.jpg", image / SCENE / "rgb" / f"{fid:06d}.jpg")
            shutil.copy(frames / f"frame-{fid:06d}.depth.png", image / SCENE / "depth" / f"{fid:06d}.png")
            view_poses.append(np.loadtxt(frames / f"frame-{fid:06d}.pose.txt"))
    write_blocks(image / f"pose_{SCENE}.log", view_poses)
    write_blocks(image / f"pose_slac_{SCENE}.log", fragment_poses)
    pairs, log = [], []
    for i in FRAGMENTS:
        for j in FRAGMENTS:
            if i < j:
                t = np.linalg.inv(fragment_poses[i]) @ fragment_poses[j]
                pairs.append({"pcd0": f"test/{SCENE}/mesh_{i}.ply", "pcd1": f"test/{SCENE}/mesh_{j}.ply",
                              "rotation": t[:3, :3], "translation": t[:3, 3], "overlap": 0.5,
                              "scene_name": SCENE, "frag_id0": i, "frag_id1": j})
                log.append(LogEntry(i, j, len(log) + 1, t))
    (root / "metadata").mkdir()
    with open(root / "metadata" / "IndoorLRS.pkl", "wb") as f:
        pickle.dump(pairs, f)
    write_gt_log(root / "metadata" / "benchmarks" / "IndoorLRS" / SCENE / "gt.log", log)
    return root


@pytest.fixture(scope="module")
def redkitchen(shared_path):
    return shared_path("data", "redkitchen_fragments")


@pytest.fixture(scope="module")
def tree(redkitchen, tmp_path_factory):
    return build_indoorlrs_tree(tmp_path_factory.mktemp("IndoorLRS"), redkitchen)


def depth_agreement(points, views, view, assume_first_camera=False) -> float:
    """Fraction of the points projected into ``view`` whose depth agrees with its depth image (3 cm)."""
    camera = views.cameras[view]
    cam = points.astype(np.float64) if assume_first_camera and view == 0 else views.to_camera(points, view)
    depth = camera.read_depth()
    u = np.round(cam[:, 0] * camera.intrinsics[0, 0] / cam[:, 2] + camera.intrinsics[0, 2]).astype(int)
    v = np.round(cam[:, 1] * camera.intrinsics[1, 1] / cam[:, 2] + camera.intrinsics[1, 2]).astype(int)
    inside = (cam[:, 2] > 0) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    measured = depth[v[inside], u[inside]]
    return float(np.mean((measured > 0) & (np.abs(measured - cam[inside, 2]) < 0.03))) if inside.any() else 0.0


def test_views_are_first_middle_last_in_the_slac_fragment_frame(tree):
    dataset = IndoorLRSDataset(tree)
    item = dataset[dataset.pairs.index(next(p for p in dataset.pairs if (p["frag_id0"], p["frag_id1"]) == (1, 3)))]
    assert item.ref_views.frame_ids == [50, 74, 99] and item.src_views.frame_ids == [150, 174, 199]
    assert [c.color_path.name for c in item.ref_views.cameras] == ["000050.jpg", "000074.jpg", "000099.jpg"]
    assert not item.ref_views.first_view_is_fragment_frame
    # the fragment pose is block k of pose_slac, the view poses blocks 3k..3k+2 of pose_<scene>.log
    assert np.allclose(item.ref_views.fragment_to_world, read_pose_blocks(tree / "image" / f"pose_slac_{SCENE}.log")[1])
    views = read_pose_blocks(tree / "image" / f"pose_{SCENE}.log")
    assert all(np.allclose(c.camera_to_world, views[3 + v]) for v, c in enumerate(item.ref_views.cameras))
    for view in range(3):
        assert depth_agreement(item.ref_points, item.ref_views, view) > 0.35
    assert depth_agreement(item.ref_points, item.ref_views, 0, assume_first_camera=True) < 0.05


def test_gt_maps_src_into_ref(tree):
    dataset = IndoorLRSDataset(tree, views=False)
    assert len(dataset) == 6 and dataset[0].metadata["ref_path"].endswith("mesh_0.npz")  # .ply -> .npz as OFF
    item = dataset[0]
    perturbed = item.transform.copy()
    perturbed[:3, 3] += 0.05
    good = overlap_ratio(item.ref_points, item.src_points, item.transform)
    assert good > 0.7 and overlap_ratio(item.ref_points, item.src_points, perturbed) < good - 0.3
    from_log = IndoorLRSDataset(tree, source="gt_log", views=False)
    assert [(p["frag_id0"], p["frag_id1"]) for p in from_log.pairs] == [(p["frag_id0"], p["frag_id1"]) for p in dataset.pairs]
    assert np.allclose(from_log[0].transform, item.transform, atol=1e-9)


def test_bad_pose_files_and_missing_images_name_the_file(tree, tmp_path):
    root = tmp_path / "IndoorLRS"
    shutil.copytree(tree, root)
    log = root / "image" / f"pose_slac_{SCENE}.log"
    lines = log.read_text().splitlines()
    lines[2] = " ".join(lines[2].split()[:3])
    log.write_text("\n".join(lines) + "\n")
    with pytest.raises(CameraError, match=r"pose_slac_apartment\.log:2: block 0 needs a 4x4 pose"):
        IndoorLRSDataset(root)[0]
    shutil.copy(tree / "image" / f"pose_slac_{SCENE}.log", log)
    for name in sorted((root / "image" / SCENE / "rgb").iterdir())[-2:]:
        name.unlink()
    with pytest.raises(CameraError, match=r"apartment/rgb: holds 10 images; fragment 3 needs images 9..11"):
        IndoorLRSDataset(root)[2]  # pair (0, 3)
    with pytest.raises(ValueError, match=r"num_images must be one of \(3,\)"):
        IndoorLRSDataset(root, num_images=5)
    depth = root / "image" / SCENE / "depth" / "000000.png"
    metres = (np.asarray(Image.open(depth)) // 1000).astype(np.uint16)
    Image.fromarray(metres).save(depth)
    with pytest.raises(CameraError, match=r"depth/000000\.png: median valid depth .* look like metres"):
        IndoorLRSDataset(root)[0]


def test_pixel_stage_uses_the_fragment_pose(tree):
    from coff.cross_modal.pixel_features import extract_pixel_features
    from coff.registry import build

    item = IndoorLRSDataset(tree, pixel_features=False)[0]
    encoder = build("image_encoder", {"name": "small_unet"}).eval()
    feats = extract_pixel_features(item.ref_points, item.ref_views, encoder, build("view_selector", {"name": "complement"}))
    assert feats.coverage > 0.7  # as on the 3DMatch layout: about 80 % of points are seen by a view
