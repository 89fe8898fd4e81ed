"""Cameras: loading 3DMatch frames and JSON, the fragment-to-camera transform, clear errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from coff.data.cameras import CameraError, FragmentViews, adjusted_intrinsics

K = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])


def test_adjusted_intrinsics_golden_values():
    k = adjusted_intrinsics(K, (640, 480), (160, 120))  # SPEC 18
    assert k[0, 0] == k[1, 1] == 146.25
    assert k[0, 2] == pytest.approx(320 * 159 / 639) and k[1, 2] == pytest.approx(240 * 119 / 479)


def test_real_frames_load_in_view_order(shared_path):
    root = shared_path("data", "7scenes_redkitchen_3dmatch")
    views = FragmentViews.from_3dmatch_frames(root / "frames", [0, 49, 24], root / "camera-intrinsics.txt")
    assert views.frame_ids == [0, 49, 24] and views.cameras[0].color_path.name == "frame-000000.color.jpg"
    color, depth = views.cameras[1].read_color(), views.cameras[1].read_depth()
    assert color.shape == (480, 640, 3) and color.dtype == np.uint8
    assert depth.dtype == np.float32 and 0.3 < np.median(depth[depth > 0]) < 6.0  # metres
    points = np.random.default_rng(0).random((10, 3)).astype(np.float32)
    assert views.to_camera(points, 0) is points  # the fragment frame is view 0's camera (SPEC 5.3)
    pose0, pose1 = views.cameras[0].camera_to_world, views.cameras[1].camera_to_world
    world = points.astype(np.float64) @ pose0[:3, :3].T + pose0[:3, 3]
    expected = (world - pose1[:3, 3]) @ pose1[:3, :3]  # R^T (p - t), as OFF (the stored R is not exactly orthonormal)
    assert np.allclose(views.to_camera(points, 1), expected, atol=1e-12)
    inverse = (np.linalg.inv(pose1) @ pose0 @ np.c_[points, np.ones(10)].T).T[:, :3]
    assert np.allclose(views.to_camera(points, 1), inverse, atol=1e-3)
    assert np.allclose(views.camera_positions()[0], 0.0, atol=1e-9)


def test_json_round_trip_and_errors(tmp_path):
    pose = np.eye(4)
    pose[:3, 3] = [0.5, 0, 0]
    (tmp_path / "cams.json").write_text(json.dumps({
        "intrinsics": K.tolist(), "width": 640, "height": 480,
        "views": [{"color": "a.png", "camera_to_world": np.eye(4).tolist()}, {"color": "b.png", "camera_to_world": pose.tolist()}],
    }))
    for name in ("a.png", "b.png"):
        Image.fromarray(np.zeros((480, 640, 3), np.uint8)).save(tmp_path / name)
    views = FragmentViews.from_json(tmp_path / "cams.json")
    assert len(views) == 2 and views.cameras[1].color_path == tmp_path / "b.png"
    assert np.allclose(views.to_camera(np.zeros((1, 3)), 1), [[-0.5, 0, 0]])

    def bad(payload, message):
        (tmp_path / "bad.json").write_text(json.dumps(payload) if not isinstance(payload, str) else payload)
        with pytest.raises(CameraError, match=message):
            FragmentViews.from_json(tmp_path / "bad.json")

    bad("{not json", "not valid JSON")
    bad({"views": []}, "non-empty list 'views'")
    bad({"width": 640, "height": 480, "views": [{"camera_to_world": np.eye(4).tolist()}]}, r"views\[0\]: missing 'intrinsics'")
    bad({"intrinsics": [[1, 0], [0, 1]], "width": 640, "height": 480, "views": [{"camera_to_world": np.eye(4).tolist()}]},
        r"intrinsics: expected a 3x3 matrix, got shape \(2, 2\)")
    bad({"intrinsics": K.tolist(), "width": 640, "height": 480, "views": [{"intrinsics": K.tolist()}]},
        "missing 'camera_to_world'")
    with pytest.raises(CameraError, match="camera file not found"):
        FragmentViews.from_json(tmp_path / "absent.json")
    eye = np.eye(4).tolist()
    bad({"intrinsics": np.zeros((3, 3)).tolist(), "width": 640, "height": 480, "views": [{"camera_to_world": eye}]},
        r"fx, fy > 0, got fx=0, fy=0")
    off_image = K.copy()
    off_image[0, 2] = 700
    bad({"intrinsics": off_image.tolist(), "width": 640, "height": 480, "views": [{"camera_to_world": eye}]},
        r"principal point \(700, 240\) is outside the 640x480 image")
    sheared = np.eye(4)
    sheared[0, 1] = 0.1
    bad({"intrinsics": K.tolist(), "width": 640, "height": 480, "views": [{"camera_to_world": sheared.tolist()}]},
        "camera_to_world: the rotation is not orthonormal")
    bad({"intrinsics": K.tolist(), "width": 320, "height": 240, "views": [{"color": "a.png", "camera_to_world": eye}]},
        r"colour image .*a.png is 640x480 but the JSON says 320x240")
    bad({"intrinsics": K.tolist(), "width": 640, "height": 480, "views": [{"color": "nope.png", "camera_to_world": eye}]},
        r"colour image .*nope.png not found")


def test_frames_without_poses_or_with_bad_intrinsics(tmp_path, shared_path):
    root = shared_path("data", "7scenes_redkitchen_3dmatch")
    frames = tmp_path / "frames"
    frames.mkdir()
    for suffix in (".color.jpg", ".depth.png"):
        (frames / f"frame-000000{suffix}").write_bytes((root / "frames" / f"frame-000000{suffix}").read_bytes())
    with pytest.raises(CameraError, match=r"frame-000000\.pose\.txt: pose file not found"):
        FragmentViews.from_3dmatch_frames(frames, [0], root / "camera-intrinsics.txt")
    (tmp_path / "k.txt").write_text("585 0 320\n0 585 240\n")
    with pytest.raises(CameraError, match=r"k\.txt: expected a 3x3 matrix, got shape \(2, 3\)"):
        FragmentViews.from_3dmatch_frames(frames, [0], tmp_path / "k.txt")
