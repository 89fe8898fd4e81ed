"""Official image preprocessing (SPEC 5.2; fixture coff_pixel_features_3dmatch README steps 3-4): bit-exact."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from coff.image_encoders.preprocess import preprocess_color, preprocess_depth, resize_depth

FIXTURE = ("fixtures", "coff_pixel_features_3dmatch")
FRAMES = ("data", "7scenes_redkitchen_3dmatch", "frames")
VIEW_FRAMES = {"ref": [0, 49, 24], "src": [300, 349, 324]}


@pytest.fixture(scope="module")
def intermediates(shared_path):
    with np.load(shared_path(*FIXTURE, "intermediates.npz")) as z:
        return {k: z[k] for k in ("ref_view0_image_240x320", "ref_depth_120x160", "src_depth_120x160")}


def test_color_matches_the_official_network_input_bit_for_bit(shared_path, intermediates):
    bgr = cv2.imread(str(shared_path(*FRAMES, "frame-000000.color.jpg")))
    image = preprocess_color(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    assert image.dtype == torch.float32 and image.shape == (3, 240, 320)
    assert np.array_equal(image.numpy(), intermediates["ref_view0_image_240x320"])


def test_color_is_antialiased_without_normalisation():
    # one bright column in four: the antialiased 2x downscale reads 4 source columns with weights
    # [1, 3, 3, 1] / 8, giving 1/8 and 3/8 alternately; a 2-tap mean (antialias=False) gives 0 and 1/2
    lines = np.zeros((8, 16, 3), np.uint8)
    lines[:, 1::4] = 255
    out = preprocess_color(lines, (8, 8)).numpy()
    assert np.allclose(out[:, :, 1:-1:2], 1 / 8, atol=1e-6) and np.allclose(out[:, :, 2:-1:2], 3 / 8, atol=1e-6)


@pytest.mark.parametrize("side", ["ref", "src"])
def test_depth_matches_official_bit_for_bit(shared_path, intermediates, side):
    for v, frame in enumerate(VIEW_FRAMES[side]):
        raw = cv2.imread(str(shared_path(*FRAMES, f"frame-{frame:06d}.depth.png")), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16 and raw.shape == (480, 640)
        depth = preprocess_depth(raw)
        assert np.array_equal(depth.numpy(), intermediates[f"{side}_depth_120x160"][v]), f"{side} view {v}"


def test_nearest_uses_pytorchs_floor_rule_not_pils_centre():
    src = np.arange(480 * 640, dtype=np.int64).reshape(480, 640) % 60000
    assert np.array_equal(resize_depth(src).numpy(), src[::4, ::4].astype(np.float32))
    # ScanNet++ depth 192x256 -> 120x160: floor(i * 192 / 120)
    src = np.arange(192 * 256).reshape(192, 256).astype(np.uint16)
    rows = (np.arange(120) * 192) // 120
    cols = (np.arange(160) * 256) // 160
    assert np.array_equal(resize_depth(src).numpy(), src[np.ix_(rows, cols)].astype(np.float32))


def test_depth_units_are_a_float32_division_and_zero_stays_invalid():
    raw = np.arange(0, 65536, dtype=np.uint16).reshape(256, 256)  # every 16-bit value, not resized
    depth = preprocess_depth(raw, size=(256, 256), depth_scale=1000.0).numpy()
    expected = raw.astype(np.float32) / np.float32(1000)
    assert np.array_equal(depth, expected)
    assert depth[0, 0] == 0.0
    assert not np.array_equal(expected, raw.astype(np.float32) * np.float32(0.001))  # the test can tell


def test_other_sizes_and_bad_input():
    assert preprocess_color(np.zeros((1440, 1920, 3), np.uint8)).shape == (3, 240, 320)  # ScanNet++ colour
    with pytest.raises(ValueError, match="uint8 RGB"):
        preprocess_color(np.zeros((48, 64), np.uint8))
    with pytest.raises(ValueError, match="uint8 RGB"):
        preprocess_color(np.zeros((48, 64, 3), np.float32))
    with pytest.raises(ValueError, match=r"\(H, W\) depth"):
        resize_depth(np.zeros((48, 64, 1), np.uint16))
