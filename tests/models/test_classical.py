"""The classical pipeline (FPFH -> mutual nearest neighbours -> RANSAC) and its two plugins."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from coff.backbones.fpfh import FPFHDescriptor
from coff.data.io import PointCloudError, read_points, voxel_downsample
from coff.estimators import apply_transform
from coff.matchers.feature_nn import MutualNearestNeighbourMatcher
from coff.containers import PipelineOutput
from coff.models.classical import FeatureMatchingPipeline
from coff.registry import build


def rotation_error_deg(estimate: np.ndarray, truth: np.ndarray) -> float:
    cos = (np.trace(estimate[:3, :3].T @ truth[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def random_transform(seed: int) -> np.ndarray:
    transform = np.eye(4)
    transform[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    transform[:3, 3] = [0.5, -1.0, 2.0]
    return transform


def terrain(num: int = 40000, seed: int = 0) -> np.ndarray:
    """A bumpy 1.5 m x 1.5 m surface, voxelised at 2.5 cm (no shared data needed)."""
    xy = np.random.default_rng(seed).uniform(-0.75, 0.75, (num, 2))
    z = 0.08 * np.sin(6 * xy[:, 0]) * np.cos(5 * xy[:, 1]) + 0.05 * np.sin(11 * xy[:, 1] + 1) + 1.5
    return voxel_downsample(np.c_[xy, z].astype(np.float32), 0.025)


@pytest.fixture(scope="module")
def demo(shared_path):
    directory = shared_path("data", "geotransformer_demo")
    return read_points(directory / "ref.npy"), read_points(directory / "src.npy"), np.load(directory / "gt.npy")


def test_demo_pair_registers(demo):
    ref, src, gt = demo
    pipeline = build("model", {"name": "feature_matching"})
    assert isinstance(pipeline, FeatureMatchingPipeline)
    out = pipeline.register(ref, src)
    assert isinstance(out, PipelineOutput) and out.estimate.success, out.estimate.reason
    transform = out.estimate.transform.numpy()
    assert rotation_error_deg(transform, gt) < 5.0
    assert np.linalg.norm(transform[:3, 3] - gt[:3, 3]) < 0.10
    assert out.estimate.num_inliers >= 50


def test_rigid_copy_of_demo_cloud_registers_exactly(demo):
    ref = voxel_downsample(demo[0], 0.025)
    transform = random_transform(0)
    src = apply_transform(ref.astype(np.float64), np.linalg.inv(transform)).astype(np.float32)
    # normals facing the centroid: FPFH unchanged by any rigid motion, so the copy matches point for point
    rigid = FeatureMatchingPipeline(backbone={"name": "fpfh", "orient_normals_towards": "centroid"})
    corr, estimate, *_ = rigid.register_points(ref, src)
    assert estimate.success
    np.testing.assert_allclose(estimate.transform.numpy(), transform, atol=1e-4, rtol=0)  # float32 rounding
    assert estimate.num_inliers > 0.9 * len(corr)
    # Open3D's own normal signs (default) do not turn with the cloud: some descriptors differ, still exact to 1 mm
    corr, estimate, *_ = FeatureMatchingPipeline().register_points(ref, src)
    assert estimate.success
    np.testing.assert_allclose(estimate.transform.numpy(), transform, atol=1e-3, rtol=0)


def test_rigid_copy_of_synthetic_surface_registers():
    ref = terrain()
    transform = random_transform(1)
    src = apply_transform(ref.astype(np.float64), np.linalg.inv(transform)).astype(np.float32)
    corr, estimate, *_ = FeatureMatchingPipeline().register_points(ref, src)
    assert estimate.success
    # smooth surface: near-miss matches within the 5 cm inlier radius bias the refit slightly
    np.testing.assert_allclose(estimate.transform.numpy(), transform, atol=2e-3, rtol=0)


def test_pipeline_passes_its_voxel_size_to_the_backbone():
    pipeline = FeatureMatchingPipeline(backbone={"name": "fpfh", "feature_radius_factor": 4.0}, voxel_size=0.05)
    assert pipeline.backbone.voxel_size == 0.05 and pipeline.backbone.feature_radius == pytest.approx(0.2)
    explicit = FeatureMatchingPipeline(backbone={"name": "fpfh", "voxel_size": 0.03}, voxel_size=0.05)
    assert explicit.backbone.voxel_size == 0.03


def test_pipeline_rejects_too_small_clouds():
    with pytest.raises(PointCloudError, match="SRC: only 2 points; at least 3"):
        FeatureMatchingPipeline().register_points(terrain(), np.zeros((2, 3), dtype=np.float32))


def test_fpfh_shape_and_rigid_invariance():
    points = terrain(10000)
    descriptor = FPFHDescriptor(orient_normals_towards=None)
    feats = descriptor(points)
    assert feats.shape == (points.shape[0], 33) and feats.dtype == np.float32
    # three 11-bin histograms (angles alpha, phi, theta), each summing to 200 in Open3D
    assert np.allclose(feats.reshape(-1, 3, 11).sum(axis=2), 200.0, atol=1e-2)
    # a translation of the points (and of the sensor they face) gives the same descriptors (shifted in
    # float64, which keeps every float32 point difference exact, so the neighbourhoods stay the same)
    moved = points.astype(np.float64) + [1.0, 2.0, 3.0]
    for orientation, moved_orientation in ((None, None), ("centroid", "centroid"), ((0.0, 0.0, 0.0), (1.0, 2.0, 3.0))):
        np.testing.assert_allclose(FPFHDescriptor(orient_normals_towards=moved_orientation)(moved),
                                   FPFHDescriptor(orient_normals_towards=orientation)(points), atol=1e-2)


def test_mutual_matcher_keeps_only_mutual_pairs():
    ref_feats = np.array([[0.0], [1.0], [10.0]], dtype=np.float32)
    src_feats = np.array([[0.1], [0.2], [9.0], [20.0]], dtype=np.float32)
    ref_points = np.arange(9, dtype=np.float32).reshape(3, 3)
    src_points = -np.arange(12, dtype=np.float32).reshape(4, 3)
    corr = MutualNearestNeighbourMatcher()(ref_points, src_points, ref_feats, src_feats)
    # src 0 <-> ref 0 and src 2 <-> ref 2 are mutual; src 1 and 3 also pick ref 0 / ref 2 but lose
    torch.testing.assert_close(corr.src_points, torch.from_numpy(src_points[[0, 2]]))
    torch.testing.assert_close(corr.ref_points, torch.from_numpy(ref_points[[0, 2]]))
    distances = np.array([0.1, 1.0])
    torch.testing.assert_close(corr.scores, torch.from_numpy((1 / (1 + distances / distances.mean())).astype(np.float32)))

    one_sided = MutualNearestNeighbourMatcher(mutual=False)(ref_points, src_points, ref_feats, src_feats)
    assert len(one_sided) == 4
    torch.testing.assert_close(one_sided.ref_points, torch.from_numpy(ref_points[[0, 0, 2, 2]]))
    assert bool(((one_sided.scores > 0) & (one_sided.scores <= 1)).all())

    best = MutualNearestNeighbourMatcher(mutual=False, max_correspondences=2)(ref_points, src_points, ref_feats, src_feats)
    torch.testing.assert_close(best.src_points, torch.from_numpy(src_points[[0, 1]]))  # distances 0.1 and 0.2


def test_matcher_accepts_tensors_and_identical_features_score_one():
    feats = torch.rand(20, 8, generator=torch.Generator().manual_seed(0))
    points = torch.rand(20, 3, generator=torch.Generator().manual_seed(1))
    corr = MutualNearestNeighbourMatcher()(points, points * 2, feats, feats)
    assert len(corr) == 20 and corr.ref_points.dtype == torch.float32
    torch.testing.assert_close(corr.src_points, corr.ref_points * 2)
    torch.testing.assert_close(corr.scores, torch.ones(20))
