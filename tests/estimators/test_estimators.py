"""Weighted Procrustes and the svd / ransac estimators on synthetic correspondences."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import yaml
from scipy.spatial.transform import Rotation

from coff.containers import Correspondences
from coff.estimators import apply_transform, weighted_procrustes
from coff.estimators.ransac import RANSACEstimator
from coff.estimators.svd import SVDEstimator
from coff.registry import build
from tests.conftest import REPO_ROOT


def rigid_transform(seed: int, dtype=torch.float64) -> torch.Tensor:
    transform = torch.eye(4, dtype=torch.float64)
    transform[:3, :3] = torch.from_numpy(Rotation.random(random_state=seed).as_matrix())
    transform[:3, 3] = torch.from_numpy(np.random.default_rng(seed).uniform(-2.0, 2.0, 3))
    return transform.to(dtype)


def exact_correspondences(num: int, seed: int = 0) -> tuple[Correspondences, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    src = torch.rand(num, 3, generator=generator, dtype=torch.float64) * 2.0 - 1.0
    transform = rigid_transform(seed)
    return Correspondences(apply_transform(src, transform), src, torch.ones(num, dtype=torch.float64)), transform


def with_outliers(corr: Correspondences, seed: int = 1) -> Correspondences:
    """Every second ref point replaced by a random point in the ref cloud's bounding box."""
    generator = torch.Generator().manual_seed(seed)
    ref = corr.ref_points.clone()
    low, high = ref.min(0).values, ref.max(0).values
    ref[::2] = low + (high - low) * torch.rand(ref[::2].shape, generator=generator, dtype=ref.dtype)
    return Correspondences(ref, corr.src_points, corr.scores)


def test_registry_builds_both_estimators():
    assert isinstance(build("estimator", "svd"), SVDEstimator)
    ransac = build("estimator", {"name": "ransac", "distance_threshold": 0.02})
    assert isinstance(ransac, RANSACEstimator) and ransac.inlier_threshold == 0.02


def test_svd_recovers_exact_transform():
    corr, transform = exact_correspondences(100)
    estimate = SVDEstimator()(corr)
    assert estimate.success and estimate.reason == ""
    assert estimate.num_inliers == 100
    assert estimate.transform.dtype == torch.float64
    torch.testing.assert_close(estimate.transform, transform, atol=1e-6, rtol=0)


@pytest.mark.parametrize("options", [{}, {"edge_length_threshold": None, "refine_iterations": 0}],
                         ids=["defaults", "plain_open3d"])
def test_ransac_recovers_transform_with_half_outliers(options):
    corr, transform = exact_correspondences(200)
    corr = with_outliers(corr)
    assert SVDEstimator()(corr).transform.sub(transform).abs().max() > 0.01  # the outliers do spoil a plain fit
    estimate = RANSACEstimator(**options)(corr)
    assert estimate.success, estimate.reason
    assert estimate.transform.dtype == torch.float64
    torch.testing.assert_close(estimate.transform, transform, atol=1e-6, rtol=0)
    assert estimate.num_inliers == 100


def test_ransac_is_reproducible_with_a_seed():
    generator = torch.Generator().manual_seed(3)
    corr, _ = exact_correspondences(300)
    noisy = corr.ref_points + 0.01 * torch.randn(corr.ref_points.shape, generator=generator, dtype=torch.float64)
    corr = with_outliers(Correspondences(noisy, corr.src_points, corr.scores))
    estimator = RANSACEstimator(refine_iterations=0)
    first = estimator(corr).transform
    for _ in range(5):
        assert torch.equal(estimator(corr).transform, first)


def test_ransac_float32_input_gives_float64_transform():
    corr, transform = exact_correspondences(50)
    corr32 = Correspondences(corr.ref_points.float(), corr.src_points.float(), corr.scores.float())
    estimate = RANSACEstimator()(corr32)
    assert estimate.success and estimate.transform.dtype == torch.float64
    torch.testing.assert_close(estimate.transform, transform, atol=1e-5, rtol=0)


def test_ransac_without_consensus_fails():
    generator = torch.Generator().manual_seed(5)
    ref, src = torch.rand(200, 3, generator=generator), torch.rand(200, 3, generator=generator)
    estimate = RANSACEstimator(distance_threshold=0.01)(Correspondences(ref * 10, src * 10, torch.ones(200)))
    assert not estimate.success
    assert "agree with the RANSAC estimate" in estimate.reason


def test_weighted_procrustes_batched_equals_unbatched():
    generator = torch.Generator().manual_seed(0)
    src = torch.rand(4, 30, 3, generator=generator, dtype=torch.float64)
    ref = torch.rand(4, 30, 3, generator=generator, dtype=torch.float64)
    weights = torch.rand(4, 30, generator=generator, dtype=torch.float64)
    batched = weighted_procrustes(src, ref, weights)
    assert batched.shape == (4, 4, 4)
    for b in range(4):
        torch.testing.assert_close(batched[b], weighted_procrustes(src[b], ref[b], weights[b]), atol=1e-12, rtol=0)


def test_weighted_procrustes_keeps_dtype():
    corr, transform = exact_correspondences(40)
    estimate = weighted_procrustes(corr.src_points.float(), corr.ref_points.float())
    assert estimate.dtype == torch.float32 and estimate.shape == (4, 4)
    torch.testing.assert_close(estimate.double(), transform, atol=1e-5, rtol=0)


def test_zero_and_negative_weights_are_ignored():
    corr, transform = exact_correspondences(60)
    corr = with_outliers(corr)
    weights = torch.ones(60, dtype=torch.float64)
    weights[::2] = 0.0  # exactly the outliers
    weights[0] = -3.0  # below the threshold 0: zeroed too
    torch.testing.assert_close(weighted_procrustes(corr.src_points, corr.ref_points, weights), transform,
                               atol=1e-6, rtol=0)
    estimate = SVDEstimator()(Correspondences(corr.ref_points, corr.src_points, weights))
    assert estimate.success
    torch.testing.assert_close(estimate.transform, transform, atol=1e-6, rtol=0)
    assert not SVDEstimator(use_scores=False)(Correspondences(corr.ref_points, corr.src_points, weights)) \
        .transform.allclose(transform, atol=1e-3)


def test_weight_threshold_zeroes_low_weights():
    corr, transform = exact_correspondences(40)
    corr = with_outliers(corr)
    weights = torch.full((40,), 0.9, dtype=torch.float64)
    weights[::2] = 0.2  # the outliers
    # atol: w / (sum w + 1e-5) shrinks the centroids by 1e-5 / 18 (the official formula)
    torch.testing.assert_close(weighted_procrustes(corr.src_points, corr.ref_points, weights, weight_threshold=0.5),
                               transform, atol=3e-6, rtol=0)
    assert not weighted_procrustes(corr.src_points, corr.ref_points, weights).allclose(transform, atol=1e-3)


def test_reflection_is_not_returned():
    """Mirror images: the unconstrained optimum is a reflection (det -1); the result must be the best
    proper rotation, as scipy's Kabsch (align_vectors) finds it."""
    generator = torch.Generator().manual_seed(2)
    src = torch.rand(50, 3, generator=generator, dtype=torch.float64) * torch.tensor([3.0, 2.0, 1.0], dtype=torch.float64)
    ref = src * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    transform = weighted_procrustes(src, ref)
    rotation = transform[:3, :3]
    assert torch.det(rotation).item() == pytest.approx(1.0, abs=1e-9)
    torch.testing.assert_close(rotation @ rotation.T, torch.eye(3, dtype=torch.float64), atol=1e-9, rtol=0)
    expected, _ = Rotation.align_vectors((ref - ref.mean(0)).numpy(), (src - src.mean(0)).numpy())
    torch.testing.assert_close(rotation, torch.from_numpy(expected.as_matrix()), atol=1e-6, rtol=0)


def test_apply_transform_torch_numpy_and_batched():
    corr, transform = exact_correspondences(10)
    torch.testing.assert_close(apply_transform(corr.src_points, transform), corr.ref_points)
    np.testing.assert_allclose(apply_transform(corr.src_points.numpy(), transform.numpy()), corr.ref_points.numpy())
    second = rigid_transform(9)
    batched = apply_transform(corr.src_points.expand(2, -1, -1), torch.stack([transform, second]))
    torch.testing.assert_close(batched[1], apply_transform(corr.src_points, second))


def _line(num: int) -> torch.Tensor:
    return 50.0 + torch.linspace(0.0, 1.0, num, dtype=torch.float32).unsqueeze(1) * torch.tensor([1.0, -2.0, 0.5])


DEGENERATE = {
    "empty": (Correspondences(torch.zeros(0, 3), torch.zeros(0, 3), torch.zeros(0)), "correspondences"),
    "two": (Correspondences(torch.rand(2, 3), torch.rand(2, 3), torch.ones(2)), "correspondences"),
    "collinear": (Correspondences(torch.rand(20, 3), _line(20), torch.ones(20)), "collinear"),
    "coincident": (Correspondences(torch.rand(20, 3), torch.ones(20, 3), torch.ones(20)), "coincide"),
    "nan": (Correspondences(torch.full((5, 3), float("nan")), torch.rand(5, 3), torch.ones(5)), "NaN"),
}


@pytest.mark.parametrize("case", sorted(DEGENERATE))
@pytest.mark.parametrize("estimator", [SVDEstimator, RANSACEstimator])
def test_degenerate_input_fails_without_exception(estimator, case):
    corr, keyword = DEGENERATE[case]
    estimate = estimator()(corr)
    assert not estimate.success
    assert keyword in estimate.reason
    assert torch.equal(estimate.transform, torch.eye(4, dtype=estimate.transform.dtype))


def test_svd_all_zero_weights_fail():
    corr, _ = exact_correspondences(20)
    estimate = SVDEstimator()(Correspondences(corr.ref_points, corr.src_points, torch.zeros(20, dtype=torch.float64)))
    assert not estimate.success and "positive weight" in estimate.reason


def test_planar_points_are_not_degenerate():
    corr, transform = exact_correspondences(30)
    flat_src = corr.src_points * torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64)
    estimate = SVDEstimator()(Correspondences(apply_transform(flat_src, transform), flat_src, corr.scores))
    assert estimate.success
    torch.testing.assert_close(estimate.transform, transform, atol=1e-6, rtol=0)


def test_ransac_on_predators_samples_lands_on_the_official_estimate(shared_path):
    """Predator's evaluation RANSAC (conf/estimator/ransac_predator.yaml) on the fixture's sampled points
    and correspondences: scored against all sampled ref points, it reproduces the official transform."""
    folder = shared_path("fixtures", "predator_3dmatch")
    with np.load(folder / "pyramid.npz") as arrays:
        points, n_src = arrays["points_0"], int(arrays["stack_lengths_0"][0])
    with np.load(folder / "outputs.npz") as outputs:
        src_index, ref_index = outputs["ransac_src_sample_idx"], outputs["ransac_tgt_sample_idx"]
        nearest, official = outputs["ransac_corr_tgt_of_each_src_sample"], outputs["ransac_transform"]
    ref_cloud, src_cloud = torch.from_numpy(points[n_src:][ref_index]), torch.from_numpy(points[:n_src][src_index])
    corr = Correspondences(ref_cloud[nearest], src_cloud, torch.ones(len(src_index)), ref_cloud=ref_cloud,
                           src_cloud=src_cloud, cloud_index=torch.from_numpy(np.stack([nearest, np.arange(len(nearest))], 1)))
    config = yaml.safe_load((REPO_ROOT / "coff" / "conf" / "estimator" / "ransac_predator.yaml").read_text())
    estimate = build("estimator", config)(corr)
    transform = estimate.transform.numpy()
    cos = (np.trace(transform[:3, :3].T @ official[:3, :3]) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 2.0
    assert np.linalg.norm(transform[:3, 3] - official[:3, 3]) < 0.05
    # random weights: a handful of the 5000 correspondences agree, so the registration is marked failed
    assert not estimate.success and "agree with the RANSAC estimate" in estimate.reason


def test_ransac_min_inlier_ratio_marks_a_weak_consensus_failed():
    generator = torch.Generator().manual_seed(0)
    src = torch.rand(200, 3, generator=generator, dtype=torch.float64)
    ref = src.clone()
    ref[40:] = torch.rand(160, 3, generator=generator, dtype=torch.float64) * 5  # 20 % inliers
    corr = Correspondences(ref, src, torch.ones(200, dtype=torch.float64))
    assert RANSACEstimator(seed=1)(corr).success
    weak = RANSACEstimator(seed=1, min_inlier_ratio=0.5)(corr)
    assert not weak.success and "of 200 correspondences" in weak.reason
