"""The synthetic ambiguous-geometry benchmark (coff.data.synthetic) on the tiny preset: layout,
determinism, ground truth, resuming, and the ambiguity check."""

from __future__ import annotations

import pickle
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from coff.data import fragments as frag
from coff.data.benchmark import read_gt_info, read_gt_log, read_overlap_log
from coff.data.synthetic import SyntheticConfig, generate
from coff.data.synthetic.ambiguity import check_ambiguity
from coff.data.synthetic.generate import METADATA_PKLS, _scene_setup, fuse_fragment, render_frames
from coff.data.synthetic.render import Renderer
from coff.data.synthetic.version import CONFIG_FILE, GENERATOR_VERSION, recorded_version

TINY = SyntheticConfig.preset("tiny", seed=0)
DEFAULT = SyntheticConfig.preset("default", seed=0)
PKL_KEYS = {"pcd0", "pcd1", "rotation", "translation", "overlap", "scene_name", "frag_id0", "frag_id1", "planar_score"}


def tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def tiny(synthetic_tiny):
    return synthetic_tiny


def load_pkl(root: Path, name: str) -> list[dict]:
    with open(root / "metadata" / f"{name}.pkl", "rb") as f:
        return pickle.load(f)


def test_threedmatch_layout(tiny):
    root, report = tiny
    names = [TINY.scene_name(i) for i in range(TINY.scenes)]
    assert [TINY.split_of(i) for i in range(TINY.scenes)] == ["train", "test"]
    for split, scene in (("train", names[0]), ("test", names[1])):
        folder = root / "data" / split / scene
        assert sorted(p.name for p in folder.iterdir()) == sorted(
            f"cloud_bin_{k}.{s}" for k in range(3) for s in ("npz", "info.txt"))
        for k in range(3):
            first, last = 5 * k, 5 * k + 4
            with np.load(folder / f"cloud_bin_{k}.npz") as archive:
                assert sorted(archive.files) == ["rgb", "xyz"]
                assert archive["xyz"].dtype == np.float32 and archive["rgb"].shape == archive["xyz"].shape
            assert frag.read_info(folder / f"cloud_bin_{k}.info.txt") == (scene, "seq-01", first, last)
            for fid in frag.view_frame_ids(first, last):
                stem = root / "image" / scene / "seq-01" / f"frame-{fid:06d}"
                color = cv2.imread(f"{stem}.color.png", cv2.IMREAD_UNCHANGED)
                depth = cv2.imread(f"{stem}.depth.png", cv2.IMREAD_UNCHANGED)
                assert color.shape == (480, 640, 3) and color.dtype == np.uint8
                assert depth.shape == (480, 640) and depth.dtype == np.uint16 and 300 < np.median(depth[depth > 0]) < 5000
                assert frag.read_pose(Path(f"{stem}.pose.txt")).shape == (4, 4)
        k = np.loadtxt(root / "image" / scene / "camera-intrinsics.txt")
        assert np.allclose(k, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    splits = {s: (root / "metadata" / "split" / f"{s}_3dmatch.txt").read_text().split() for s in ("train", "val", "test")}
    assert splits == {"train": [names[0]], "val": [], "test": [names[1]]}
    for name in METADATA_PKLS:
        for entry in load_pkl(root, name):
            assert set(entry) == PKL_KEYS
            assert entry["rotation"].shape == (3, 3) and entry["rotation"].dtype == np.float64
            assert entry["translation"].shape == (3,) and entry["frag_id0"] < entry["frag_id1"]
            assert (root / "data" / entry["pcd0"].replace(".pth", ".npz")).is_file()
            assert entry["overlap"] >= 0.1 and 0 <= entry["planar_score"] <= 1
    test_pairs = load_pkl(root, "3DMatch") + load_pkl(root, "3DLoMatch")
    assert test_pairs and all(e["scene_name"] == names[1] for e in test_pairs)
    assert all(e["overlap"] > 0.3 for e in load_pkl(root, "3DMatch"))
    assert all(0.1 <= e["overlap"] <= 0.3 for e in load_pkl(root, "3DLoMatch"))
    bench = root / "metadata" / "benchmarks"
    for name in ("3DMatch", "3DLoMatch"):
        entries = read_gt_log(bench / name / names[1] / "gt.log")
        assert [(e.i, e.j) for e in entries] == [(p["frag_id0"], p["frag_id1"]) for p in load_pkl(root, name)]
        assert all(e.n == 3 for e in entries) and len(read_gt_info(bench / name / names[1] / "gt.info")) == len(entries)
        assert sorted(read_overlap_log(bench / name / names[1] / "gt_overlap.log")) == [(0, 1), (0, 2), (1, 2)]
        planar = read_gt_log(bench / f"{name}_planar" / names[1] / "gt.log")
        assert [(e.i, e.j) for e in planar] == [(p["frag_id0"], p["frag_id1"]) for p in load_pkl(root, name)
                                                if p["planar_score"] >= 0.7]
        assert [e.n for e in planar] == list(range(1, len(planar) + 1))  # running counter, as the official subsets
    assert report.counts()["train"] == len(load_pkl(root, "train"))


def test_config_records_the_generator_version(tiny):
    root, _ = tiny
    assert (root / CONFIG_FILE).read_text().splitlines()[0] == f"generator_version: {GENERATOR_VERSION}"
    assert recorded_version(root) == str(GENERATOR_VERSION)


def test_corridor_walks_turn_round_gradually():
    """Every corridor walk of the default preset turns round at an end, its viewing direction
    turning by under 30 degrees from one frame to the next (generator version 1: 180 degrees at each
    end; the sideways sweep alone turns it by up to 19 degrees)."""
    for index in (i for i in range(DEFAULT.scenes) if DEFAULT.kind_of(i) == "corridor"):
        _, trajectory, _ = _scene_setup(DEFAULT, index)
        forward = trajectory[:, :3, 2]
        yaw_step = np.diff(np.unwrap(np.arctan2(forward[:, 1], forward[:, 0])))
        assert np.degrees(np.abs(yaw_step)).max() < 30, DEFAULT.scene_name(index)
        walking = np.sign(np.diff(trajectory[:, 0, 3]))  # along the corridor (x)
        assert (np.diff(walking) != 0).any(), f"{DEFAULT.scene_name(index)} never turns round"


def test_every_fragment_of_a_corridor_walk_has_points():
    """The walk of synth-016-corridor (default preset, seed 0), which generator version 1 reversed
    right after the first frame of fragments 18 and 39, leaving them empty; here in 80x60 frames and
    3 cm voxels, which the walk does not depend on."""
    config, index = replace(DEFAULT, width=80, height=60, voxel_size=0.03, texel=0.05), 16
    scene, trajectory, exposure = _scene_setup(config, index)
    renderer = Renderer(scene, config.texel)
    n = config.frames_per_fragment
    for k in range(config.fragments_per_scene):
        frames = range(k * n, (k + 1) * n)
        depths, colors = render_frames(config, index, renderer, trajectory, exposure, frames)
        assert min((d > 0).mean() for d in depths) > 0.5, f"fragment {k}: frames with little valid depth"
        xyz, _ = fuse_fragment(config, trajectory, frames, depths, colors)
        assert len(xyz) > 1000, f"fragment {k}: {len(xyz)} points"


def test_same_seed_gives_identical_files(tiny, tmp_path):
    root, _ = tiny
    generate(tmp_path, TINY, progress=False)
    assert tree(tmp_path) == tree(root)


def test_different_seeds_give_different_scenes(tiny, tmp_path):
    root, _ = tiny
    other = SyntheticConfig.preset("tiny", seed=1, scenes=1, test_scenes=0, fragments_per_scene=1)
    generate(tmp_path, other, progress=False)
    name = TINY.scene_name(0)
    assert other.scene_name(0) == name  # same name, other content
    ours, theirs = (np.load(r / "data" / "train" / name / "cloud_bin_0.npz")["xyz"] for r in (root, tmp_path))
    assert ours.shape != theirs.shape or not np.array_equal(ours, theirs)
    assert (root / "image" / name / "seq-01" / "frame-000000.color.png").read_bytes() != \
        (tmp_path / "image" / name / "seq-01" / "frame-000000.color.png").read_bytes()
    a, b = _scene_setup(TINY, 0)[0], _scene_setup(other, 0)[0]
    assert a.layout["size"] != b.layout["size"]


def _mesh_distance(scene, points_world: np.ndarray) -> np.ndarray:
    import open3d as o3d

    raycaster = o3d.t.geometry.RaycastingScene()
    raycaster.add_triangles(o3d.core.Tensor(scene.vertices), o3d.core.Tensor(scene.triangles))
    return raycaster.compute_distance(o3d.core.Tensor(points_world.astype(np.float32))).numpy()


def test_ground_truth_aligns_the_fragments(tiny):
    """Every fragment lies on the scene's surfaces under its pose, and every pkl transform puts the
    source onto them too, within the sensor noise and the voxel quantisation."""
    root, _ = tiny
    tolerance = 0.6 * TINY.voxel_size  # points are voxel positions within |sdf| < 0.2 truncation
    for index in range(TINY.scenes):
        scene, trajectory, _ = _scene_setup(TINY, index)
        name, split = TINY.scene_name(index), TINY.split_of(index)
        poses = {k: trajectory[k * TINY.frames_per_fragment] for k in range(TINY.fragments_per_scene)}
        clouds = {k: frag.read_fragment_points(root / "data" / split / name / f"cloud_bin_{k}.npz")[0] for k in poses}
        for k, xyz in clouds.items():
            world = xyz.astype(np.float64) @ poses[k][:3, :3].T + poses[k][:3, 3]
            assert _mesh_distance(scene, world).mean() < tolerance
            assert _mesh_distance(scene, world + (0.03, 0.03, 0.03)).mean() > 2 * tolerance  # the check can fail
        for pkl in ("train", "3DMatch", "3DLoMatch"):
            for e in (e for e in load_pkl(root, pkl) if e["scene_name"] == name):
                ref, src = clouds[e["frag_id0"]], clouds[e["frag_id1"]].astype(np.float64)
                aligned = src @ e["rotation"].T + e["translation"]
                world = aligned @ poses[e["frag_id0"]][:3, :3].T + poses[e["frag_id0"]][:3, 3]
                assert _mesh_distance(scene, world).mean() < tolerance
                distance, _ = cKDTree(ref).query(aligned)
                near = distance < 0.05
                assert near.mean() > 0.1 and distance[near].mean() < TINY.voxel_size  # 2.5 cm samples of both


def test_resume_rebuilds_only_what_is_missing(tiny, tmp_path):
    root, _ = tiny
    generate(tmp_path, TINY, progress=False)
    folder = tmp_path / "data" / "test" / TINY.scene_name(1)
    (folder / "cloud_bin_2.info.txt").unlink()  # interrupted before its last file
    (folder / "cloud_bin_1.npz").unlink()
    (folder / ".cloud_bin_0.npz.abc.tmp.npz").write_bytes(b"partial")  # a temporary file of a killed writer
    report = generate(tmp_path, TINY, progress=False)
    assert [s.fragments_written for s in report.scenes] == [0, 2]
    (folder / ".cloud_bin_0.npz.abc.tmp.npz").unlink()
    assert tree(tmp_path) == tree(root)


def test_ambiguity_check_on_tiny(tiny):
    """The check runs on every pair; colour ICP recovers the truth at least as often as geometry-only
    ICP (on the default preset: 65 % against 18 % on planar pairs, see the report)."""
    root, _ = tiny
    pkls = ("train", "3DMatch", "3DLoMatch")
    report = check_ambiguity(root, pkls=pkls, progress=False)
    assert len(report.pairs) == sum(len(load_pkl(root, name)) for name in pkls)
    assert any(p.planar for p in report.pairs)
    colour = sum(p.colored_icp_converged for p in report.pairs)
    assert colour >= max(1, sum(p.point_to_plane_converged for p in report.pairs))
    rates = report.rates(planar=True)
    assert 0 <= rates["fpfh_ransac_recall"] <= 1 and "FPFH+RANSAC" in report.summary()
