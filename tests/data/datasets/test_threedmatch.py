"""The ``threedmatch`` dataset on a tree in OFF's exact 3DMatch layout, built from the 20 real
redkitchen fragments, their real frames and the official benchmark files.

What is synthesised: the metadata ``.pkl`` (written in GeoTransformer's format from the official
``gt.log`` + ``gt_overlap.log``, as the released pkl is not available here) and the 4-d "pixel
features" in the ``.npz`` (column 0 = the point's index, column 1 = the fragment id, so that tests can
check which point a feature row belongs to).
"""

from __future__ import annotations

import inspect
import os
import pickle
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf
from PIL import Image

from coff.config import config_dir
from coff.data.benchmark import overlap_ratio, read_gt_log, read_overlap_log
from coff.data.cameras import CameraError
from coff.data.datasets import ThreeDMatchDataset
from coff.data.datasets.metadata import MetadataError, load_pairs
from coff.data.io import PointCloudError
from coff.data.synthetic.version import CONFIG_FILE, GENERATOR_VERSION, OutdatedSyntheticDatasetWarning
from coff.registry import build, registry

SCENE = "7-scenes-redkitchen"
CONF = config_dir() / "dataset"


def geotransformer_pairs(benchmark_dir: Path) -> list[dict]:
    """GeoTransformer-format metadata for a benchmark folder holding gt.log and gt_overlap.log."""
    overlaps = read_overlap_log(benchmark_dir / "gt_overlap.log")
    return [{"pcd0": f"test/{SCENE}/cloud_bin_{e.i}.pth", "pcd1": f"test/{SCENE}/cloud_bin_{e.j}.pth",
             "rotation": e.matrix[:3, :3].copy(), "translation": e.matrix[:3, 3].copy(),
             "overlap": overlaps[(e.i, e.j)], "scene_name": SCENE, "frag_id0": e.i, "frag_id1": e.j}
            for e in read_gt_log(benchmark_dir / "gt.log")]


def build_3dmatch_tree(root: Path, redkitchen: Path) -> Path:
    """``root`` in OFF's 3DMatch layout (module docstring); frames are linked, not copied."""
    data = root / "data" / "test" / SCENE
    data.mkdir(parents=True)
    for info in sorted((redkitchen / "fragments").glob("cloud_bin_*.info.txt")):
        k = int(info.name.split("_")[2].split(".")[0])
        xyz = np.load(redkitchen / "fragments" / f"cloud_bin_{k}.npz")["xyz"]
        feats = np.ones((len(xyz), 4), np.float32)
        feats[:, 0], feats[:, 1] = np.arange(len(xyz)), k
        np.savez(data / f"cloud_bin_{k}.npz", xyz=xyz, img_feats=feats,
                 idx_img_feats_valid=np.arange(0, len(xyz), 2, dtype=np.int64))
        shutil.copy(info, data / info.name)
    image = root / "image" / SCENE
    image.mkdir(parents=True)
    shutil.copy(redkitchen / "camera-intrinsics.txt", image / "camera-intrinsics.txt")
    os.symlink(redkitchen / "images", image / "seq-01")
    for benchmark in ("3DMatch", "3DLoMatch"):
        bench = root / "metadata" / "benchmarks" / benchmark / SCENE
        bench.mkdir(parents=True)
        for name in ("gt.log", "gt.info", "gt_overlap.log"):
            shutil.copy(redkitchen / "benchmarks" / benchmark / name, bench / name)
        with open(root / "metadata" / f"{benchmark}.pkl", "wb") as f:
            pickle.dump(geotransformer_pairs(bench), f)
    return root


@pytest.fixture(scope="module")
def redkitchen(shared_path):
    return shared_path("data", "redkitchen_fragments")


@pytest.fixture(scope="module")
def tree(redkitchen, tmp_path_factory):
    return build_3dmatch_tree(tmp_path_factory.mktemp("3DMatch"), redkitchen)


def copy_frames(tree: Path, tmp_path: Path, frames: list[int]) -> Path:
    """A copy of ``tree`` whose seq-01 holds real copies of ``frames`` only (to edit them)."""
    root = tmp_path / "3DMatch"
    root.mkdir()
    for name in ("data", "metadata"):
        os.symlink(tree / name, root / name)
    seq = root / "image" / SCENE / "seq-01"
    seq.mkdir(parents=True)
    shutil.copy(tree / "image" / SCENE / "camera-intrinsics.txt", seq.parent)
    for fid in frames:
        for path in (tree / "image" / SCENE / "seq-01").glob(f"frame-{fid:06d}.*"):
            shutil.copy(path, seq / path.name)
    return root


def overlap(item, transform=None) -> float:
    """Fraction of ref points within 3.75 cm of the aligned src: what gt_overlap.log holds (within
    0.023 on these fragments, see the data README)."""
    return overlap_ratio(item.ref_points, item.src_points, item.transform if transform is None else transform)


def test_views_are_first_last_middle_of_the_info_file(tree):
    item = ThreeDMatchDataset(tree, "3DMatch")[0]
    assert (item.scene, item.ref_id, item.src_id, item.benchmark) == (SCENE, 0, 1, "3DMatch")
    assert item.ref_views.frame_ids == [0, 49, 24] and item.src_views.frame_ids == [50, 99, 74]
    assert item.ref_views.first_view_is_fragment_frame
    seq = tree / "image" / SCENE / "seq-01"
    for camera, fid in zip(item.src_views.cameras, [50, 99, 74]):
        assert camera.color_path == seq / f"frame-{fid:06d}.color.jpg"  # no .png here: the .jpg fallback
        assert camera.depth_path == seq / f"frame-{fid:06d}.depth.png"
        assert np.array_equal(camera.camera_to_world, np.loadtxt(seq / f"frame-{fid:06d}.pose.txt"))
        assert camera.intrinsics[0, 0] == 585 and camera.size == (640, 480)
    assert ThreeDMatchDataset(tree, "3DMatch", num_images=2)[0].ref_views.frame_ids == [0, 49]
    with pytest.raises(CameraError, match=r"frame-000012\.pose\.txt: pose file not found"):  # 5 views: 12, 36 not staged
        ThreeDMatchDataset(tree, "3DMatch", num_images=5)[0]


def test_png_or_jpg_is_decided_from_the_first_view(tree, tmp_path):
    root = copy_frames(tree, tmp_path, [0, 24, 49, 50, 74, 99])
    seq = root / "image" / SCENE / "seq-01"
    Image.open(seq / "frame-000000.color.jpg").save(seq / "frame-000000.color.png")
    with pytest.raises(CameraError, match=r"colour image of frame 49 not found: .*frame-000049\.color\.png"):
        ThreeDMatchDataset(root, "3DMatch")[0]
    for fid in (24, 49):
        Image.open(seq / f"frame-{fid:06d}.color.jpg").save(seq / f"frame-{fid:06d}.color.png")
    item = ThreeDMatchDataset(root, "3DMatch")[0]
    assert [c.color_path.suffix for c in item.ref_views.cameras] == [".png"] * 3
    assert [c.color_path.name for c in item.src_views.cameras][0] == "frame-000050.color.jpg"


def test_gt_of_the_pkl_maps_src_into_ref(tree):
    dataset = ThreeDMatchDataset(tree, "3DMatch", views=False)
    assert len(dataset) == 122
    for index in (0, 5, 60, 121):
        item = dataset[index]
        assert item.transform.dtype == np.float64 and item.overlap == dataset.pairs[index]["overlap"]
        perturbed = item.transform.copy()
        perturbed[:3, 3] += 0.05
        assert abs(overlap(item) - item.overlap) < 0.03 and overlap(item, perturbed) < item.overlap - 0.1


def test_benchmark_name_picks_the_metadata(tree, tmp_path):
    lo = ThreeDMatchDataset(tree, "3DLoMatch", views=False)
    assert len(lo) == 42 and lo.benchmark_dir == tree / "metadata" / "benchmarks" / "3DLoMatch"
    assert lo[0].benchmark == "3DLoMatch" and (lo[0].ref_id, lo[0].src_id) == (0, 7)
    root = tmp_path / "3DMatch"
    shutil.copytree(tree / "metadata", root / "metadata")
    os.symlink(tree / "data", root / "data")
    planar = load_pairs(root / "metadata" / "3DLoMatch.pkl")[3:5]
    with open(root / "metadata" / "3DLoMatch_planar.pkl", "wb") as f:
        pickle.dump(planar, f)
    dataset = build("dataset", {"name": "threedmatch", "root": str(root), "benchmark": "3DLoMatch_planar",
                                "views": False})
    assert len(dataset) == 2 and dataset[1].benchmark == "3DLoMatch_planar"
    assert (dataset[1].ref_id, dataset[1].src_id) == (planar[1]["frag_id0"], planar[1]["frag_id1"])


def test_pairs_straight_from_gt_log(tree):
    from_pkl = ThreeDMatchDataset(tree, "3DLoMatch", views=False)
    from_log = ThreeDMatchDataset(tree, "3DLoMatch", source="gt_log", views=False)
    assert [(p["frag_id0"], p["frag_id1"]) for p in from_log.pairs] == [(p["frag_id0"], p["frag_id1"]) for p in from_pkl.pairs]
    a, b = from_pkl[7], from_log[7]
    assert np.allclose(a.transform, b.transform) and a.overlap == b.overlap
    assert np.array_equal(a.src_points, b.src_points) and b.metadata["ref_path"].endswith("cloud_bin_1.npz")


def test_predator_metadata_is_converted(tree, tmp_path):
    pairs = load_pairs(tree / "metadata" / "3DLoMatch.pkl")
    predator = {"src": [p["pcd1"] for p in pairs], "tgt": [p["pcd0"] for p in pairs],
                "rot": np.stack([p["rotation"] for p in pairs]), "trans": np.stack([p["translation"][:, None] for p in pairs]),
                "overlap": np.array([p["overlap"] for p in pairs])}
    path = tmp_path / "3DLoMatch_predator.pkl"
    with open(path, "wb") as f:
        pickle.dump(predator, f)
    dataset = ThreeDMatchDataset(tree, "3DLoMatch", metadata=str(path), views=False)
    assert len(dataset) == 42
    for converted, original in zip(dataset.pairs, pairs):
        assert converted["pcd0"] == original["pcd0"] and converted["frag_id1"] == original["frag_id1"]
        assert converted["scene_name"] == SCENE and np.allclose(converted["translation"], original["translation"])


def test_pixel_features_follow_the_cropped_points(tree):
    dataset = ThreeDMatchDataset(tree, "3DMatch", point_limit=5000, views=False, seed=3)
    item = dataset[0]
    full = np.load(tree / "data" / "test" / SCENE / "cloud_bin_0.npz")["xyz"]
    assert item.ref_points.shape == (5000, 3) and item.ref_pixel_feats.shape == (5000, 4)
    rows = item.ref_pixel_feats[:, 0].astype(int)
    assert np.array_equal(full[rows], item.ref_points) and not np.all(np.diff(rows) > 0)  # permuted, not sorted
    again = ThreeDMatchDataset(tree, "3DMatch", point_limit=5000, views=False, seed=3)[0]
    other = ThreeDMatchDataset(tree, "3DMatch", point_limit=5000, views=False, seed=4)[0]
    assert np.array_equal(again.src_points, item.src_points) and not np.array_equal(other.src_points, item.src_points)
    uncropped = ThreeDMatchDataset(tree, "3DMatch", views=False)[0]
    assert np.array_equal(uncropped.ref_points, full) and uncropped.ref_pixel_feats[:, 1].max() == 0


def test_augmented_items_keep_a_consistent_gt(tree):
    plain = ThreeDMatchDataset(tree, "3DMatch", views=False)[0]
    dataset = ThreeDMatchDataset(tree, "3DMatch", views=False, augment=True)
    item = dataset[0]
    assert item.augmentation is not None and not np.allclose(item.transform, plain.transform)
    assert abs(overlap(item) - overlap(plain)) < 0.02
    dataset.set_epoch(1)
    assert not np.allclose(dataset[0].augmentation.rotation, item.augmentation.rotation)


def test_unknown_or_unsafe_metadata_is_refused(tree, tmp_path):
    unknown = tmp_path / "unknown.pkl"
    with open(unknown, "wb") as f:
        pickle.dump({"pairs": [1, 2, 3]}, f)
    with pytest.raises(MetadataError, match=r"unknown\.pkl: unknown metadata format: found a dict with keys \['pairs'\]"):
        ThreeDMatchDataset(tree, metadata=str(unknown))
    unsafe = tmp_path / "unsafe.pkl"
    with open(unsafe, "wb") as f:
        pickle.dump([{"pcd0": Path("x")}], f)
    with pytest.raises(MetadataError, match=r"unsafe\.pkl: refusing to unpickle 'pathlib"):
        ThreeDMatchDataset(tree, metadata=str(unsafe))
    broken = tmp_path / "broken.pkl"
    broken.write_text("pcd0,pcd1\n")
    with pytest.raises(MetadataError, match=r"broken\.pkl: not a readable pickle"):
        ThreeDMatchDataset(tree, metadata=str(broken))
    incomplete = tmp_path / "incomplete.pkl"
    with open(incomplete, "wb") as f:
        pickle.dump([{"pcd0": "test/a/cloud_bin_0.pth", "pcd1": "test/a/cloud_bin_1.pth"}], f)
    with pytest.raises(MetadataError, match=r"incomplete\.pkl: pair 0: missing keys \['rotation', 'translation'\]"):
        ThreeDMatchDataset(tree, metadata=str(incomplete))
    with pytest.raises(MetadataError, match=r"nothing\.pkl: metadata file not found, and no benchmark folder"):
        ThreeDMatchDataset(tree, "nothing")


def test_missing_fragment_or_features_name_the_file(tree, tmp_path):
    pairs = load_pairs(tree / "metadata" / "3DMatch.pkl")[:1]
    pairs[0]["pcd1"] = f"test/{SCENE}/cloud_bin_99.pth"
    path = tmp_path / "missing.pkl"
    with open(path, "wb") as f:
        pickle.dump(pairs, f)
    with pytest.raises(PointCloudError, match=r"cloud_bin_99\.pth: fragment not found"):
        ThreeDMatchDataset(tree, metadata=str(path), views=False)[0]
    root = tmp_path / "nofeats"
    (root / "data" / "test" / SCENE).mkdir(parents=True)
    os.symlink(tree / "metadata", root / "metadata")
    for k in (0, 1):
        np.savez(root / "data" / "test" / SCENE / f"cloud_bin_{k}.npz", xyz=np.zeros((10, 3), np.float32))
    with pytest.raises(PointCloudError, match=r"cloud_bin_0\.npz: no 'img_feats' array"):
        ThreeDMatchDataset(root, views=False)[0]
    assert ThreeDMatchDataset(root, views=False, pixel_features=False)[0].ref_pixel_feats is None


def test_bad_frames_are_clear_errors(tree, tmp_path):
    root = copy_frames(tree, tmp_path, [0, 24, 49, 50, 74, 99])
    seq = root / "image" / SCENE / "seq-01"
    (seq / "frame-000074.depth.png").unlink()
    with pytest.raises(CameraError, match=r"cloud_bin_1\.npz: .*depth image of frame 74 not found: .*frame-000074\.depth\.png"):
        ThreeDMatchDataset(root)[0]
    shutil.copy(tree / "image" / SCENE / "seq-01" / "frame-000074.depth.png", seq)
    good_pose = (seq / "frame-000049.pose.txt").read_text()
    (seq / "frame-000049.pose.txt").write_text("\n".join(good_pose.splitlines()[:3]) + "\n")
    with pytest.raises(CameraError, match=r"frame-000049\.pose\.txt: expected a 4x4 matrix, got shape \(3, 4\)"):
        ThreeDMatchDataset(root)[0]
    (seq / "frame-000049.pose.txt").write_text(good_pose)
    depth = np.asarray(Image.open(seq / "frame-000024.depth.png"))
    metres = np.where(depth < 65535, np.round(depth / 1000.0), 0).astype(np.uint16)  # metres where mm are expected
    Image.fromarray(metres).save(seq / "frame-000024.depth.png")
    with pytest.raises(CameraError, match=r"frame-000024\.depth\.png: median valid depth is .* the values look like metres"):
        ThreeDMatchDataset(root)[0]
    assert ThreeDMatchDataset(root, check_depth=False)[0].ref_views.frame_ids == [0, 49, 24]
    (root / "data").unlink()
    shutil.copytree(tree / "data", root / "data")
    (root / "data" / "test" / SCENE / "cloud_bin_0.info.txt").unlink()
    with pytest.raises(CameraError, match=r"cloud_bin_0\.info\.txt: fragment info file not found"):
        ThreeDMatchDataset(root)[0]


def test_configs_match_the_constructors():
    for name in ("threedmatch", "indoorlrs", "scannetpp", "folder"):
        config = OmegaConf.to_container(OmegaConf.load(CONF / f"{name}.yaml"))
        assert config.pop("name") == name
        parameters = inspect.signature(registry("dataset").get(name)).parameters
        assert set(config) == set(parameters), name
        for key, value in config.items():
            default = parameters[key].default
            if key not in ("root", "benchmark"):
                assert value == (list(default) if isinstance(default, tuple) else default), (name, key)


def test_predator_pth_fragments_without_features(shared_path, tmp_path):
    demo = shared_path("data", "predator_demo")
    data = tmp_path / "data" / "test" / SCENE
    data.mkdir(parents=True)
    for k in (21, 34):
        shutil.copy(demo / f"cloud_bin_{k}.pth", data)
    gt = np.loadtxt(demo / "gt_34_to_21.txt")
    (tmp_path / "metadata").mkdir()
    with open(tmp_path / "metadata" / "3DLoMatch.pkl", "wb") as f:
        pickle.dump([{"pcd0": f"test/{SCENE}/cloud_bin_21.pth", "pcd1": f"test/{SCENE}/cloud_bin_34.pth",
                      "rotation": gt[:3, :3], "translation": gt[:3, 3], "overlap": 0.1064, "scene_name": SCENE,
                      "frag_id0": 21, "frag_id1": 34}], f)
    with pytest.raises(PointCloudError, match=r"cloud_bin_21\.pth: holds no pixel features"):
        ThreeDMatchDataset(tmp_path, "3DLoMatch", views=False)[0]
    item = ThreeDMatchDataset(tmp_path, "3DLoMatch", views=False, pixel_features=False)[0]
    assert item.ref_points.shape == (25337, 3) and item.src_points.shape == (14602, 3)
    assert 0.08 < overlap(item) < 0.14


def test_a_synthetic_dataset_of_an_older_generator_warns(synthetic_tiny, tmp_path):
    """It still loads, with one warning naming the folder, the found and the current version and
    what changed; a dataset of the current generator loads silently."""
    current = synthetic_tiny[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error", OutdatedSyntheticDatasetWarning)
        ThreeDMatchDataset(current, views=False, pixel_features=False)
    old = tmp_path / "SYN"
    shutil.copytree(current / "metadata", old / "metadata")
    for name in ("data", "image"):
        os.symlink(current / name, old / name)
    options = (old / CONFIG_FILE).read_text().splitlines(keepends=True)[1:]
    for version_line, found in (("", "version 1 (no generator_version line)"), ("generator_version: 1\n", "version 1 in")):
        (old / CONFIG_FILE).write_text(version_line + "".join(options))
        with pytest.warns(OutdatedSyntheticDatasetWarning) as record:
            dataset = ThreeDMatchDataset(old, views=False, pixel_features=False)
        assert len(dataset) == len(ThreeDMatchDataset(current, views=False, pixel_features=False))
        messages = [str(w.message) for w in record if w.category is OutdatedSyntheticDatasetWarning]
        assert len(messages) == 1
        for part in (str(old), found, f"current version is {GENERATOR_VERSION}", "corridor", "empty"):
            assert part in messages[0]
