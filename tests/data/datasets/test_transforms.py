"""point_limit cropping (SPEC 3.1) and training augmentation (SPEC 3.2, paper variant 17.6-17.8)."""

from __future__ import annotations

import numpy as np
import pytest

from coff.data.datasets.transforms import AugmentationOptions, PairTransforms, augment, crop, sample_rotation


def rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def random_pair(seed=0, n=2000):
    """ref and src = exact correspondences: ref = src R^T + t."""
    rng = np.random.default_rng(seed)
    src = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    transform = np.eye(4)
    transform[:3, :3] = rz(0.3) @ rx(-0.2)
    transform[:3, 3] = [0.4, -0.1, 0.2]
    ref = (src.astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]).astype(np.float32)
    return ref, src, transform


def residual(ref, src, transform):
    return np.linalg.norm(src.astype(np.float64) @ transform[:3, :3].T + transform[:3, 3] - ref, axis=1)


def test_crop_uses_one_permutation_for_points_and_features():
    points = np.random.default_rng(0).random((100, 3)).astype(np.float32)
    feats = np.arange(100, dtype=np.float32)[:, None]
    cropped, cropped_feats = crop(points, feats, 30, np.random.default_rng(5))
    rows = cropped_feats[:, 0].astype(int)
    assert cropped.shape == (30, 3) and np.array_equal(points[rows], cropped) and len(set(rows)) == 30
    assert np.array_equal(rows, np.random.default_rng(5).permutation(100)[:30])  # first point_limit of a permutation
    same, same_feats = crop(points, feats, 100, np.random.default_rng(5))
    assert same is points and same_feats is feats
    assert crop(points, None, None, np.random.default_rng(0))[0] is points
    with pytest.raises(ValueError, match="point_limit must be a positive"):
        PairTransforms(point_limit=0)


def test_euler_rotation_is_extrinsic_zyx():
    angles = np.random.default_rng(11).random(3) * 2 * np.pi
    expected = rx(angles[2]) @ ry(angles[1]) @ rz(angles[0])
    assert np.allclose(sample_rotation(AugmentationOptions(), np.random.default_rng(11)), expected)
    half = sample_rotation(AugmentationOptions(rotation_factor=2.0), np.random.default_rng(11))
    assert np.allclose(half, rx(angles[2] / 2) @ ry(angles[1] / 2) @ rz(angles[0] / 2))


def test_official_augmentation_keeps_the_gt_up_to_the_noise():
    ref, src, transform = random_pair()
    clouds = set()
    for seed in range(40):
        new_ref, new_src, new_transform, record = augment(ref, src, transform, AugmentationOptions(),
                                                          np.random.default_rng(seed))
        clouds.add(record.cloud)
        assert new_ref.dtype == np.float32 and record.scale == 1.0
        # each coordinate moves by at most 0.0025 in each cloud; src noise is rotated by R
        assert residual(new_ref, new_src, new_transform).max() <= 2 * 0.0025 * np.sqrt(3)
        assert residual(new_ref, new_src, new_transform).max() > 1e-4  # noise was added
        rotated, other = (new_ref, ref) if record.cloud == "ref" else (new_src, src)
        assert np.abs(record.undo(rotated, record.cloud) - other).max() <= 0.0025 * np.sqrt(3) + 1e-6
        unrotated = new_src if record.cloud == "ref" else new_ref
        assert np.abs(unrotated - (src if record.cloud == "ref" else ref)).max() <= 0.0025 + 1e-6
    assert clouds == {"ref", "src"}


def test_rotated_cloud_is_chosen_with_probability_one_half():
    ref, src, transform = random_pair(n=10)
    chosen = [augment(ref, src, transform, AugmentationOptions(), np.random.default_rng(s))[3].cloud
              for s in range(400)]
    assert 0.42 < chosen.count("ref") / 400 < 0.58


def test_paper_variant_scales_and_adds_gaussian_noise():
    ref, src, transform = random_pair(n=20000)
    options = AugmentationOptions.from_config("axis_angle", 1.0, "gaussian", 0.005, [0.9, 1.1])
    new_ref, new_src, new_transform, record = augment(ref, src, transform, options, np.random.default_rng(2))
    assert 0.9 <= record.scale <= 1.1 and record.scale != 1.0
    assert np.isclose(np.linalg.det(record.rotation), 1.0)
    diff = new_src.astype(np.float64) @ new_transform[:3, :3].T + new_transform[:3, 3] - new_ref
    assert abs(diff.mean()) < 2e-4 and 0.0065 < diff.std() < 0.0077  # two independent sigma-0.005 noises: 0.0071
    rotated = new_ref if record.cloud == "ref" else new_src
    original = ref if record.cloud == "ref" else src
    assert np.abs(record.undo(rotated, record.cloud) - original).std() < 0.006
    with pytest.raises(ValueError, match="rotation must be one of"):
        AugmentationOptions(rotation="quaternion")
    with pytest.raises(ValueError, match="scale_range must be"):
        AugmentationOptions(scale_range=(1.1, 0.9))


def test_pair_transforms_are_seeded_per_item_and_epoch():
    ref, src, transform = random_pair(n=50)
    t = PairTransforms(augment=True, seed=1)
    first = t.apply(ref, src, transform, t.rng(3))
    assert np.array_equal(first[0], t.apply(ref, src, transform, t.rng(3))[0])
    assert not np.array_equal(first[0], t.apply(ref, src, transform, t.rng(4))[0])
    t.epoch = 1
    assert not np.array_equal(first[0], t.apply(ref, src, transform, t.rng(3))[0])
    with pytest.raises(ValueError, match="needs the pair's ground-truth transform"):
        t.apply(ref, src, None, t.rng(0))
    off = PairTransforms()
    assert off.apply(ref, src, transform, off.rng(0)) == (ref, src, transform, None)
