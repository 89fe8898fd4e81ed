"""The RGB-D fragment builder (coff.data.fragments): 3DMatch's recipe on real 7-Scenes frames, the
threedmatch layout it writes, resumability, and the errors for bad input."""

from __future__ import annotations

import pickle
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from coff.data import fragments as frag
from coff.data.benchmark import read_gt_info, read_gt_log, read_overlap_log
from coff.data.fragments import build, fusion

SCENE = "7-scenes-redkitchen"
COARSE = frag.FragmentRecipe(frames_per_fragment=5, tsdf=frag.TSDFRecipe(voxel_size=0.02, truncation=0.1,
                                                                          dims=(150, 150, 150)))


def fake_frames(folder: Path, count: int = 10, depth_mm: int | float = 1500, skip: tuple[int, ...] = (),
                size: tuple[int, int] = (64, 48)) -> Path:
    """``count`` frames of a textured wall ``depth_mm`` in front of a camera sliding along x."""
    folder.mkdir(parents=True, exist_ok=True)
    w, h = size
    np.savetxt(folder / "camera-intrinsics.txt", [[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]])
    rng = np.random.default_rng(0)
    for i in range(count):
        if i in skip:
            continue
        stem = folder / f"frame-{i:06d}"
        cv2.imwrite(f"{stem}.depth.png", np.full((h, w), depth_mm, dtype=np.uint16))
        cv2.imwrite(f"{stem}.color.png", rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
        pose = np.eye(4)
        pose[0, 3] = 0.01 * i
        np.savetxt(f"{stem}.pose.txt", pose)
    return folder


def tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------------------------------ units
def test_round_half_away_from_zero_as_c_roundf():
    values = torch.tensor([-0.49, 0.0, 0.49999997, 0.5, 1.5, 2.5, 2.4999998, 639.5, 100.49])
    assert fusion._round_nonnegative(values).tolist() == [0, 0, 0, 1, 2, 3, 2, 640, 100]


def test_first_point_per_cell_keeps_file_order():
    points = np.array([[0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0], [0.001, 0.001, 0], [-0.001, 0, 0]])
    assert frag.first_point_per_cell(points, 0.025).tolist() == [0, 2, 4]


def test_npz_is_reproducible_and_readable(tmp_path):
    xyz = np.arange(12, dtype=np.float32).reshape(4, 3)
    frag.write_npz(tmp_path / "a.npz", xyz=xyz)
    time.sleep(2.1)  # zip timestamps have a 2 s resolution
    frag.write_npz(tmp_path / "b.npz", xyz=xyz)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    with np.load(tmp_path / "a.npz") as archive:
        assert np.array_equal(archive["xyz"], xyz)


def test_fused_wall_lies_at_its_depth():
    depth = np.full((48, 64), 1.5, dtype=np.float32)
    k = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    fused = frag.fuse_tsdf([depth, depth], k, [np.eye(4), np.eye(4)], COARSE.tsdf)
    assert len(fused.xyz) > 100
    assert np.abs(fused.xyz[:, 2] - 1.5).max() <= 0.02 + 1e-6  # the voxel layer(s) at the surface
    order = np.lexsort((fused.xyz[:, 0], fused.xyz[:, 1], fused.xyz[:, 2]))
    assert np.array_equal(order, np.arange(len(order)))  # x fastest, then y, then z


# ------------------------------------------------------------------------------ real 7-Scenes frames
def test_five_real_frames_give_a_3dmatch_lattice_fragment(shared_path, tmp_path):
    frames = shared_path("data", "7scenes_redkitchen_3dmatch", "frames")
    ref = np.load(shared_path("data", "geotransformer_demo", "ref.npy"))
    summary = frag.build_fragments(frames, tmp_path, scene=SCENE, recipe=frag.FragmentRecipe(frames_per_fragment=5),
                                   fragments=[0], progress=False)
    assert list(summary.written) == [0]
    folder = tmp_path / "data" / "test" / SCENE
    with np.load(folder / "cloud_bin_0.npz") as archive:
        assert sorted(archive.files) == ["rgb", "xyz"]
        xyz, rgb = archive["xyz"], archive["rgb"]
    assert xyz.dtype == np.float32 and rgb.shape == xyz.shape and 0 <= rgb.min() and rgb.max() <= 1
    lattice = (xyz.astype(np.float64) - (-1.5, -1.5, 0.5)) / 0.006
    assert np.abs(lattice - np.round(lattice)).max() < 1e-3  # 3DMatch's voxel positions
    distance, _ = cKDTree(ref).query(xyz)  # 5 of cloud_bin_0's 50 frames: a part of it
    assert np.median(distance) <= 0.006 + 1e-6 and (distance < 0.01).mean() > 0.6
    info = (folder / "cloud_bin_0.info.txt").read_text().splitlines()
    assert info[0].split() == [SCENE, "seq-01", "0", "4"]
    assert np.allclose(np.loadtxt(info[1:5]), np.loadtxt(frames / "frame-000000.pose.txt"), atol=1e-7)
    views = tmp_path / "image" / SCENE / "seq-01"
    assert sorted(p.name for p in views.iterdir()) == sorted(
        f"frame-{i:06d}.{s}" for i in (0, 2, 4) for s in ("color.jpg", "depth.png", "pose.txt"))
    assert (views / "frame-000002.depth.png").read_bytes() == (frames / "frame-000002.depth.png").read_bytes()
    assert np.allclose(np.loadtxt(tmp_path / "image" / SCENE / "camera-intrinsics.txt"),
                       np.loadtxt(frames.parent / "camera-intrinsics.txt"))
    assert (tmp_path / "metadata" / "split" / "test_3dmatch.txt").read_text() == f"{SCENE}\n"
    for name in ("3DMatch", "3DLoMatch"):
        assert (tmp_path / "metadata" / "benchmarks" / name / SCENE / "gt.log").is_file()
        with open(tmp_path / "metadata" / f"{name}.pkl", "rb") as f:
            assert pickle.load(f) == []  # one fragment: no pair


@pytest.fixture(scope="module")
def built_0_and_6(shared_path, tmp_path_factory):
    frames = shared_path("data", "7scenes_redkitchen_3dmatch", "frames")
    out = tmp_path_factory.mktemp("redkitchen")
    start = time.perf_counter()
    summary = frag.build_fragments(frames, out, scene=SCENE, progress=False)
    return out, summary, time.perf_counter() - start


@pytest.mark.slow
def test_fragments_0_and_6_reproduce_3dmatch(built_0_and_6, shared_path):
    """Acceptance: fragments 0 and 6 from the real frames match 3DMatch's (GeoTransformer's demo
    pair) and their GT equals the benchmark's gt.log."""
    out, summary, seconds = built_0_and_6
    assert sorted(summary.written) == [0, 6]
    demo = shared_path("data", "geotransformer_demo")
    folder = out / "data" / "test" / SCENE
    for k, name in ((0, "ref.npy"), (6, "src.npy")):
        with np.load(folder / f"cloud_bin_{k}.npz") as archive:
            ours = archive["xyz"]
        theirs = np.load(demo / name)
        for a, b in ((ours, theirs), (theirs, ours)):
            distance, _ = cKDTree(b).query(a)
            assert np.median(distance) <= 0.006 and (distance < 0.01).mean() >= 0.95
        distance, _ = cKDTree(ours).query(theirs)
        assert (distance == 0).mean() > 0.99  # the stretch goal: bit-identical points
    official = next(e for e in read_gt_log(shared_path("data", "7scenes_redkitchen_3dmatch", "benchmark_gt", "3DMatch",
                                                       "gt.log")) if (e.i, e.j) == (0, 6))
    views = out / "image" / SCENE / "seq-01"
    gt = np.linalg.inv(np.loadtxt(views / "frame-000000.pose.txt")) @ np.loadtxt(views / "frame-000300.pose.txt")
    assert np.abs(gt - official.matrix).max() < 1e-6
    assert np.abs(gt - np.load(demo / "gt.npy")).max() < 1e-6
    ours = read_gt_log(out / "metadata" / "benchmarks" / "3DMatch" / SCENE / "gt.log")
    assert [(e.i, e.j, e.n) for e in ours] == [(0, 6, 7)]
    assert np.abs(ours[0].matrix - official.matrix).max() < 1e-6
    info = read_gt_info(out / "metadata" / "benchmarks" / "3DMatch" / SCENE / "gt.info")
    assert info[0].matrix[0, 0] > 1000
    assert read_overlap_log(out / "metadata" / "benchmarks" / "3DMatch" / SCENE / "gt_overlap.log")[(0, 6)] == \
        pytest.approx(0.348, abs=0.01)  # gt_overlap.log says 0.348
    with open(out / "metadata" / "3DMatch.pkl", "rb") as f:
        (entry,) = pickle.load(f)
    assert entry["pcd0"] == f"test/{SCENE}/cloud_bin_0.pth" and entry["pcd1"] == f"test/{SCENE}/cloud_bin_6.pth"
    assert np.abs(entry["rotation"] - gt[:3, :3]).max() < 1e-12 and np.abs(entry["translation"] - gt[:3, 3]).max() < 1e-12
    print(f"built 2 fragments in {seconds:.0f} s")


# ------------------------------------------------------------------------------ resuming, atomicity
def test_resume_skips_complete_fragments_and_redoes_partial_ones(tmp_path, monkeypatch):
    frames = fake_frames(tmp_path / "frames")
    out = tmp_path / "out"
    first = frag.build_fragments(frames, out, scene="wall", recipe=COARSE, progress=False)
    assert sorted(first.written) == [0, 1] and len(first.pairs) == 1
    before = tree(out)
    again = frag.build_fragments(frames, out, scene="wall", recipe=COARSE, progress=False)
    assert again.written == {} and sorted(again.skipped) == [0, 1]
    assert tree(out) == before

    # an interrupted run: fragment 1's points are written, then the process dies before its info.txt
    info = out / "data" / "test" / "wall" / "cloud_bin_1.info.txt"
    info.unlink()
    real = build.atomic_write_text

    def die_on_info(path, text):
        if str(path).endswith("cloud_bin_1.info.txt"):
            raise KeyboardInterrupt
        real(path, text)

    monkeypatch.setattr(build, "atomic_write_text", die_on_info)
    with pytest.raises(KeyboardInterrupt):
        frag.build_fragments(frames, out, scene="wall", recipe=COARSE, progress=False)
    monkeypatch.undo()
    assert not info.exists() and not list(out.rglob("*.tmp*"))  # no partial file left under any name
    resumed = frag.build_fragments(frames, out, scene="wall", recipe=COARSE, progress=False)
    assert list(resumed.written) == [1] and list(resumed.skipped) == [0]
    assert tree(out) == before


def test_ply_output_and_train_split(tmp_path):
    frames = fake_frames(tmp_path / "frames")
    frag.build_fragments(frames, tmp_path / "out", scene="wall", split="train", recipe=COARSE, fmt="ply", progress=False)
    folder = tmp_path / "out" / "data" / "train" / "wall"
    assert sorted(p.name for p in folder.iterdir()) == ["cloud_bin_0.info.txt", "cloud_bin_0.ply",
                                                        "cloud_bin_1.info.txt", "cloud_bin_1.ply"]
    xyz, rgb = frag.read_fragment_points(folder / "cloud_bin_0.ply")
    assert len(xyz) > 100 and rgb is not None
    with open(tmp_path / "out" / "metadata" / "train.pkl", "rb") as f:
        (entry,) = pickle.load(f)
    assert entry["pcd0"] == "train/wall/cloud_bin_0.pth" and entry["frag_id1"] == 1
    assert not (tmp_path / "out" / "metadata" / "benchmarks").exists()
    assert (tmp_path / "out" / "metadata" / "split" / "train_3dmatch.txt").read_text() == "wall\n"


# ------------------------------------------------------------------------------------------ progress
def test_progress_lines_are_throttled():
    import io

    now = [0.0]
    stream = io.StringIO()
    lines = frag.ProgressLines(interval=1.0, stream=stream, clock=lambda: now[0])
    for frame in range(1, 21):  # 20 frames, 0.25 s apart
        lines(f"frame {frame}/20")
        now[0] += 0.25
    lines("done", force=True)
    assert stream.getvalue().splitlines() == ["frame 1/20", "frame 5/20", "frame 9/20", "frame 13/20",
                                              "frame 17/20", "done"]


def test_build_shows_per_frame_progress_unless_quiet(tmp_path, capsys, monkeypatch):
    frames = fake_frames(tmp_path / "frames")
    monkeypatch.setattr(build, "PROGRESS_INTERVAL", 0.0)  # every step printed, to see where they come from
    frag.build_fragments(frames, tmp_path / "out", scene="wall", recipe=COARSE)
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "scene wall: 2 fragment(s) to build, 0 complete (skipped)"
    for stage in ("reading frame", "finding voxels, frame", "fusing frame"):
        assert f"fragment 2/2 (cloud_bin_1): {stage} 5/5" in err
    assert any(line.startswith("fragment 1/2 (cloud_bin_0): done, ") for line in err)
    assert "scene wall: overlap of pair 1/1" in err
    frag.build_fragments(frames, tmp_path / "out", scene="wall", recipe=COARSE, overwrite=True, progress=False)
    assert capsys.readouterr().err == ""


def test_metadata_pkl_is_read_back_safely(tmp_path):
    frames = fake_frames(tmp_path / "frames")
    out = tmp_path / "out"
    frag.build_fragments(frames, out, scene="wall", recipe=COARSE, progress=False)
    pkl = out / "metadata" / "3DMatch.pkl"
    with open(pkl, "rb") as f:
        written = pickle.load(f)
    frag.write_scene_metadata(out, "wall", "test")  # merges with the pkl it wrote: read with safe_unpickle
    with open(pkl, "rb") as f:
        again = pickle.load(f)
    assert len(again) == len(written) == 1 and again[0].keys() == written[0].keys()
    assert np.array_equal(again[0]["rotation"], written[0]["rotation"])

    class Payload:  # a pickle that would run code when loaded
        def __reduce__(self):
            return (print, ("pwned",))

    pkl.write_bytes(pickle.dumps([Payload()]))
    from coff.data.datasets.metadata import MetadataError

    with pytest.raises(MetadataError, match="refusing to unpickle 'builtins.print'"):
        frag.write_scene_metadata(out, "wall", "test")


# ------------------------------------------------------------------------------------------ errors
def test_missing_frame_names_the_file(tmp_path):
    frames = fake_frames(tmp_path / "frames", skip=(7,))
    with pytest.raises(frag.FrameError, match=r"frame-000007\.depth\.png: missing frame"):
        frag.build_fragments(frames, tmp_path / "out", recipe=COARSE, progress=False)


def test_trailing_frames_that_do_not_fill_a_fragment_are_left_out(tmp_path):
    frames = fake_frames(tmp_path / "frames", count=8)
    with pytest.warns(UserWarning, match="frames 5..7 at the end"):
        summary = frag.build_fragments(frames, tmp_path / "out", recipe=COARSE, progress=False)
    assert list(summary.written) == [0]


def test_pose_with_the_wrong_shape_names_the_file(tmp_path):
    frames = fake_frames(tmp_path / "frames")
    np.savetxt(frames / "frame-000003.pose.txt", np.eye(3))
    with pytest.raises(frag.FrameError, match=r"frame-000003\.pose\.txt: a pose must be a 4x4"):
        frag.build_fragments(frames, tmp_path / "out", recipe=COARSE, progress=False)


@pytest.mark.parametrize("depth_mm", [2, 15000], ids=["metres", "tenth-millimetres"])
def test_depth_in_the_wrong_unit_names_the_file(tmp_path, depth_mm):
    frames = fake_frames(tmp_path / "frames", depth_mm=depth_mm)
    with pytest.raises(frag.FrameError, match=r"frame-000000\.depth\.png: median depth .* another unit"):
        frag.build_fragments(frames, tmp_path / "out", recipe=COARSE, progress=False)


def test_colour_image_as_depth_is_refused(tmp_path):
    frames = fake_frames(tmp_path / "frames")
    shutil.copy(frames / "frame-000001.color.png", frames / "frame-000001.depth.png")
    with pytest.raises(frag.FrameError, match=r"frame-000001\.depth\.png: expected a single-channel 16-bit"):
        frag.build_fragments(frames, tmp_path / "out", recipe=COARSE, progress=False)


def test_missing_intrinsics_is_explained(tmp_path):
    frames = fake_frames(tmp_path / "frames")
    (frames / "camera-intrinsics.txt").unlink()
    with pytest.raises(frag.FrameError, match="no camera-intrinsics.txt"):
        frag.build_fragments(frames, tmp_path / "out", recipe=COARSE, progress=False)


# ---------------------------------------------------------------------------------------- TUM RGB-D
def test_tum_folder(tmp_path):
    from scipy.spatial.transform import Rotation

    folder = tmp_path / "rgbd_dataset_freiburg1_xyz"
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    np.savetxt(folder / "camera-intrinsics.txt", [[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    rgb_lines, depth_lines, gt_lines = [], [], []
    quat = Rotation.from_euler("z", 10, degrees=True).as_quat()  # x y z w
    for i in range(6):
        t = 1000.0 + i / 30
        cv2.imwrite(str(folder / "rgb" / f"{t:.6f}.png"), np.full((48, 64, 3), 40 * i, dtype=np.uint8))
        cv2.imwrite(str(folder / "depth" / f"{t + 0.004:.6f}.png"), np.full((48, 64), 7500, dtype=np.uint16))  # 1.5 m
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
        gt_lines.append(f"{t + 0.001:.4f} {0.01 * i} 0 0 {' '.join(map(str, quat))}")
    (folder / "rgb.txt").write_text("# color images\n" + "\n".join(rgb_lines) + "\n")
    (folder / "depth.txt").write_text("# depth maps\n" + "\n".join(depth_lines) + "\n")
    (folder / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(gt_lines) + "\n")
    (seq,) = frag.read_sequences(folder)
    assert seq.depth_scale == 5000.0 and sorted(seq.frames) == list(range(6))
    pose = seq.frames[2].camera_to_world()
    assert np.allclose(pose[:3, :3], Rotation.from_quat(quat).as_matrix()) and np.allclose(pose[:3, 3], [0.02, 0, 0])
    with pytest.warns(UserWarning, match="do not fill a fragment"):  # frame 5
        summary = frag.build_fragments(folder, tmp_path / "out", recipe=COARSE, progress=False)
    assert list(summary.written) == [0]
    views = tmp_path / "out" / "image" / "rgbd_dataset_freiburg1_xyz" / "seq-01"
    depth = cv2.imread(str(views / "frame-000002.depth.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and int(depth[0, 0]) == 1500  # re-encoded in millimetres
    assert np.allclose(np.loadtxt(views / "frame-000002.pose.txt"), pose)
    with pytest.raises(frag.FrameError, match="median depth 7.5 m"), pytest.warns(UserWarning):
        frag.build_fragments(folder, tmp_path / "out2", depth_scale=1000.0, recipe=COARSE, progress=False)
