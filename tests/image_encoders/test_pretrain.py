"""Pixel-encoder pre-training by multi-view correspondence (coff.image_encoders.pretrain)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from coff.cli.main import main
from coff.data.cameras import Camera
from coff.image_encoders.pretrain import info_nce, pixel_correspondences, pretrain_pixel_encoder, view_pairs
from coff.image_encoders.small_unet import SmallUNet

K = np.array([[100.0, 0, 15.5], [0, 100.0, 11.5], [0, 0, 1]])


def _camera(translation=(0.0, 0.0, 0.0)) -> Camera:
    pose = np.eye(4)
    pose[:3, 3] = translation
    return Camera(K, pose, 32, 24)


def test_a_fronto_parallel_wall_seen_from_a_shifted_camera_maps_pixels_by_the_disparity():
    wall = np.full((24, 32), 2.0, dtype=np.float32)
    # moving the camera 0.1 m to the right shifts a point at 2 m by f * 0.1 / 2 = 5 pixels to the left
    matches = pixel_correspondences(_camera(), _camera((0.1, 0, 0)), wall, wall, size=(24, 32))
    v1, u1 = np.divmod(matches[:, 0], 32)
    v2, u2 = np.divmod(matches[:, 1], 32)
    assert len(matches) == 24 * 27  # the 5 left-most columns leave the second image
    assert np.array_equal(v1, v2) and np.array_equal(u2, u1 - 5)


def test_occluded_or_missing_depth_gives_no_correspondence():
    wall = np.full((24, 32), 2.0, dtype=np.float32)
    nearer = wall.copy()
    nearer[:, :16] = 1.0  # something in front of the wall in the second view's left half
    matches = pixel_correspondences(_camera(), _camera(), wall, nearer, size=(24, 32))
    assert set(np.divmod(matches[:, 1], 32)[1]) == set(range(16, 32))
    holes = wall.copy()
    holes[:12] = 0
    assert len(pixel_correspondences(_camera(), _camera(), holes, wall, size=(24, 32))) == 12 * 32


def test_info_nce_is_low_for_matching_features_and_log_m_for_uninformative_ones():
    features = torch.eye(8, dtype=torch.float64) * 10  # normalised: 1 / 0.07 on the diagonal, 0 elsewhere
    assert float(info_nce(features, features, 0.07)) == pytest.approx(np.log1p(7 * np.exp(-1 / 0.07)), rel=1e-4)
    assert float(info_nce(torch.ones(8, 4), torch.ones(8, 4), 0.07)) == pytest.approx(np.log(8), rel=1e-5)


def test_pretraining_on_synthetic_views_lowers_the_loss(synthetic_tiny):
    root, _ = synthetic_tiny
    pairs = view_pairs(root, ["synth-000-room"])
    assert len(pairs) >= 5
    torch.manual_seed(0)
    encoder = SmallUNet(out_channels=16, widths=(8, 8, 16, 16))
    report = pretrain_pixel_encoder(encoder, pairs[:1], steps=12, lr=3e-3, samples=256, progress=False)
    assert report.skipped == 0 and len(report.losses) == 12
    assert np.mean(report.losses[-3:]) < report.losses[0] - 0.3  # overfitting one pair must work
    assert not any(p.requires_grad for p in encoder.parameters())  # handed back frozen, for the pixel stage


def test_cli_writes_a_checkpoint_small_unet_loads(synthetic_tiny, tmp_path, capsys):
    root, _ = synthetic_tiny
    out = tmp_path / "encoder.pth"
    assert main(["pretrain-pixel-encoder", str(root), "--out", str(out), "--steps", "2", "--widths", "8", "8", "16", "16",
                 "--out-channels", "16", "--samples", "64", "--no-progress"]) == 0
    saved = torch.load(out, weights_only=True)
    assert saved["config"] == {"name": "small_unet", "widths": [8, 8, 16, 16], "out_channels": 16}
    loaded = SmallUNet(out_channels=16, widths=(8, 8, 16, 16), checkpoint=str(out))
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in saved["model"].items())
    assert "match accuracy" in capsys.readouterr().out
    assert main(["pretrain-pixel-encoder", str(root), "--out", str(out), "--split", "nope"]) == 2
