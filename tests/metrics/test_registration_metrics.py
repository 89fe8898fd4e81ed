"""SPEC 12 metrics: the 3DMatch recall on the real redkitchen gt.log / gt.info (e by hand from the
information matrix, consecutive pairs excluded, w >= 0), IR / FMR / PIR on synthetic cases, the
mean-distance recall of IndoorLRS / ScanNet++, and the per-scene-then-over-scenes averaging."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from coff.data.benchmark import LogEntry, read_gt_info, read_gt_log, write_gt_info, write_gt_log
from coff.metrics import (
    FeatureMatchingMetric,
    MeanDistanceRegistration,
    PairRecord,
    ThreeDMatchRegistration,
    TransformRMSERegistration,
    coarse_precision,
    mat2quat,
    markdown_table,
    summary_row,
    transform_error,
    write_summary,
)
from coff.metrics.registration import nearest_rigid
from coff.registry import build

SCENE = "7-scenes-redkitchen"


@pytest.fixture(scope="module")
def kitchen(shared_path, tmp_path_factory):
    """The official redkitchen 3DMatch gt.log / gt.info of fragments 0-19 (122 pairs), as a benchmark folder."""
    source = shared_path("data", "redkitchen_fragments", "benchmarks", "3DMatch")
    root = tmp_path_factory.mktemp("bench")
    shutil.copytree(source, root / SCENE)
    return root, read_gt_log(source / "gt.log"), read_gt_info(source / "gt.info")


def rz(degrees: float, translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("z", degrees, degrees=True).as_matrix()
    t[:3, 3] = translation
    return t


def record(ref, src, scene=SCENE, **data):
    return PairRecord(scene, ref, src, data)


def test_mat2quat_is_unit_with_w_nonnegative_and_matches_scipy():
    q = mat2quat(rz(-10)[:3, :3])  # also rz(350): the same matrix
    np.testing.assert_allclose(q, [math.cos(math.radians(5)), 0, 0, -math.sin(math.radians(5))], atol=1e-12)
    for r in Rotation.random(20, random_state=1):
        x, y, z, w = r.as_quat(canonical=True)
        np.testing.assert_allclose(mat2quat(r.as_matrix()), [w, x, y, z], atol=1e-10)
    np.testing.assert_allclose(mat2quat(rz(180)[:3, :3]), [0, 0, 0, 1], atol=1e-12)


def test_information_matrix_error_by_hand_on_the_real_pair_0_2(kitchen):
    _, logs, infos = kitchen
    gt, info = logs[1].matrix, infos[1].matrix  # pair 0 2: Sigma[0,0] = 5000, [0,5] = 1838.95142, [5,5] = 4754.91211
    assert (logs[1].i, logs[1].j, infos[1].i, infos[1].j) == (0, 2, 0, 2)
    assert transform_error(gt, info, gt) == pytest.approx(0.0, abs=1e-20)
    # dT = [Rz(10 deg) | (0.05, 0, 0)]: er = (0.05, 0, 0, 0, 0, sin 5deg), so
    # e = (0.05^2 * 5000 + 2 * 0.05 * sin5 * 1838.95142 + sin5^2 * 4754.91211) / 5000 = 0.0129293
    s = math.sin(math.radians(5))
    hand = (0.05**2 * 5000 + 2 * 0.05 * s * 1838.95142 + s**2 * 4754.91211) / 5000
    assert transform_error(gt, info, gt @ rz(10, (0.05, 0, 0))) == pytest.approx(hand, rel=1e-9)
    assert hand == pytest.approx(0.0129293, abs=1e-7)
    # -10 deg: w >= 0 makes z = -sin 5deg, so the cross term changes sign: e = 0.0065183
    minus = (0.05**2 * 5000 - 2 * 0.05 * s * 1838.95142 + s**2 * 4754.91211) / 5000
    assert transform_error(gt, info, gt @ rz(-10, (0.05, 0, 0))) == pytest.approx(minus, rel=1e-9)
    # a pure translation delta: e = |delta|^2 (Sigma's translation block is 5000 I)
    assert transform_error(gt, info, gt @ rz(0, (0.0, 0.1, 0.0))) == pytest.approx(0.01, rel=1e-9)


def test_threedmatch_recall_counts_non_consecutive_pairs_only(kitchen):
    root, logs, _ = kitchen
    metric = build("metric", {"name": "threedmatch_benchmark", "benchmark_dir": str(root)})
    assert isinstance(metric, ThreeDMatchRegistration)
    records = [record(e.i, e.j, estimated_transform=e.matrix) for e in logs]
    report = metric(records)
    assert report.summary["num_pairs"] == 103  # of 122: the 19 pairs with j = i + 1 do not count
    assert report.summary["registration_recall"] == 1.0 and report.summary["mean_rte"] < 1e-9
    assert all(p["src"] > p["ref"] + 1 for p in report.pairs)
    # the 7-Scenes gt.log rotations are not orthonormal: an exact rotation is ~1 degree off them (OFF as is)
    exact = [record(e.i, e.j, estimated_transform=nearest_rigid(e.matrix)) for e in logs]
    assert 0.3 < metric(exact).summary["mean_rre"] < 2.0
    orthonormal = ThreeDMatchRegistration(str(root), orthonormalize_gt=True)(exact)
    assert orthonormal.summary["mean_rre"] < 1e-4 and orthonormal.summary["registration_recall"] == 1.0

    bad = rz(90, (1, 0, 0))  # consecutive pairs with a wrong estimate change nothing
    for r in records:
        if r.src_id == r.ref_id + 1:
            r.data["estimated_transform"] = bad
    assert metric(records).summary["registration_recall"] == 1.0
    # pairs outside gt.log are not counted either
    missing = next((0, j) for j in range(2, 20) if (0, j) not in {(e.i, e.j) for e in logs})
    assert metric(records + [record(*missing, estimated_transform=bad)]).summary["num_pairs"] == 103


def test_threedmatch_recall_threshold_and_errors_over_registered_pairs(kitchen):
    root, logs, infos = kitchen
    eligible = [(e, info) for e, info in zip(logs, infos) if e.j > e.i + 1][:4]
    deltas = [rz(0, (0.1, 0, 0)), rz(0, (0.19, 0, 0)), rz(0, (0.21, 0, 0)), rz(30)]  # e = 0.01, 0.0361, 0.0441, large
    records = [record(e.i, e.j, estimated_transform=nearest_rigid(e.matrix) @ d) for (e, _), d in zip(eligible, deltas)]
    report = ThreeDMatchRegistration(str(root), orthonormalize_gt=True)(records)
    assert [p["registered"] for p in report.pairs] == [True, True, False, False]
    assert [p["error"] for p in report.pairs[:3]] == pytest.approx([0.01, 0.0361, 0.0441], rel=1e-6)
    assert report.pairs[0]["rmse"] == pytest.approx(0.1, rel=1e-6)
    assert report.summary["registration_recall"] == 0.5
    # RTE against the gt.log pose: |R_gt d| = |d|; mean / median over the two registered pairs only
    assert report.summary["mean_rte"] == pytest.approx((0.1 + 0.19) / 2, rel=1e-9)
    assert report.summary["median_rre"] < 1e-4 and report.pairs[3]["rre"] == pytest.approx(30, rel=1e-6)


def test_full_scene_gt_log_has_the_spec_pair_counts(shared_path, tmp_path):
    """The whole redkitchen 3DMatch gt.log (506 pairs, 449 with j > i + 1, SPEC 2.1), with a stand-in gt.info."""
    logs = read_gt_log(shared_path("data", "7scenes_redkitchen_3dmatch", "benchmark_gt", "3DMatch", "gt.log"))
    (tmp_path / SCENE).mkdir()
    write_gt_log(tmp_path / SCENE / "gt.log", logs)
    write_gt_info(tmp_path / SCENE / "gt.info", [LogEntry(e.i, e.j, e.n, np.eye(6)) for e in logs])
    records = [record(e.i, e.j, estimated_transform=e.matrix) for e in logs]
    report = ThreeDMatchRegistration(str(tmp_path))(records)
    assert len(logs) == 506 and report.summary["num_pairs"] == 449 and report.summary["registration_recall"] == 1.0


def corr_record(residuals, scores=None, scene="a", **extra):
    """Correspondences along x whose residuals under the identity GT are ``residuals``."""
    residuals = np.asarray(residuals, dtype=np.float64)
    ref = np.c_[np.arange(len(residuals), dtype=np.float64), np.zeros((len(residuals), 2))]
    src = ref + np.c_[residuals, np.zeros((len(residuals), 2))]
    scores = np.ones(len(residuals)) if scores is None else np.asarray(scores, dtype=np.float64)
    return record(0, 2, scene=scene, ref_corr_points=ref, src_corr_points=src, corr_scores=scores, transform=np.eye(4),
                  overlap=np.float64(0.5), **extra)


def test_inlier_ratio_and_fmr_on_the_top_correspondences():
    metric = FeatureMatchingMetric(num_correspondences=4)
    # scores pick the 4 correspondences 0.1, 0.01, 0.02, 0.3: IR = 2/4 (the first one's residual is exactly
    # 0.1, which is not < 0.1)
    pair = metric.pair(corr_record([0.1, 0.5, 0.01, 0.3, 0.02, 0.0], scores=[9, 1, 8, 7, 6, 0]))
    assert pair["inlier_ratio"] == 0.5 and pair["num_corr"] == 4 and pair["feature_match_recall"] == 1.0
    # IR exactly 0.05 counts for FMR (>=, SPEC 17.19): 1 inlier in 20
    pair = FeatureMatchingMetric(num_correspondences=None).pair(corr_record([0.0] + [1.0] * 19))
    assert pair["inlier_ratio"] == pytest.approx(0.05) and pair["feature_match_recall"] == 1.0
    assert FeatureMatchingMetric().pair(corr_record([0.0] + [1.0] * 20))["feature_match_recall"] == 0.0
    empty = FeatureMatchingMetric().pair(corr_record([]))
    assert empty["inlier_ratio"] == 0.0 and empty["feature_match_recall"] == 0.0  # OFF's script: NaN
    assert "pir" not in empty  # no superpoints (classical pipelines)


def test_coarse_precision_counts_distinct_predicted_pairs():
    gt = np.array([[0, 0], [1, 2], [2, 2]])
    assert coarse_precision(np.array([0, 0, 1, 2]), np.array([0, 0, 2, 1]), gt, 3, 3) == pytest.approx(2 / 3)
    assert coarse_precision(np.zeros(0, int), np.zeros(0, int), gt, 3, 3) == 0.0
    pair = FeatureMatchingMetric().pair(corr_record(
        [0.0], ref_node_corr_indices=np.array([0, 1]), src_node_corr_indices=np.array([0, 1]),
        gt_node_corr_indices=gt, ref_points_c=np.zeros((3, 3)), src_points_c=np.zeros((3, 3))))
    # 1 / (2 + 1e-12) as the scripts: just below 0.5, so PMR>=0.5 is 0 for exactly half
    assert pair["pir"] == pytest.approx(0.5) and pair["pmr>0"] == 1.0 and pair["pmr>=0.1"] == 1.0
    assert pair["pmr>=0.5"] == 0.0


def test_metrics_are_averaged_per_scene_then_over_scenes():
    records = [corr_record([0.0], scene="a")] + [corr_record([1.0], scene="b") for _ in range(3)]
    report = FeatureMatchingMetric()(records)
    assert report.scenes["a"]["inlier_ratio"] == 1.0 and report.scenes["b"]["inlier_ratio"] == 0.0
    assert report.summary["inlier_ratio"] == 0.5  # pair-weighted it would be 0.25
    assert report.summary["feature_match_recall"] == 0.5 and report.summary["num_pairs"] == 4


def fragment(tmp_path, name, points):
    path = tmp_path / f"{name}.npz"
    np.savez(path, xyz=np.asarray(points, dtype=np.float32))
    return str(path)


@pytest.mark.parametrize("ref_first", [True, False])
def test_mean_distance_recall_uses_the_first_ids_fragment(tmp_path, ref_first):
    """IndoorLRS (ref first in gt.log, first id = ref) and ScanNet++ (block 'src ref', first id = src)."""
    scene_dir = tmp_path / "bench" / "s"
    scene_dir.mkdir(parents=True)
    gt = rz(0, (1.0, 2.0, 0.0))
    # pair ref 3 / src 1; gt.log key (3, 1) for IndoorLRS, (1, 3) for ScanNet++
    write_gt_log(scene_dir / "gt.log", [LogEntry(3, 1, 5, gt) if ref_first else LogEntry(1, 3, 5, gt)])
    circle = np.c_[np.cos(np.linspace(0, 6, 50)), np.sin(np.linspace(0, 6, 50)), np.zeros(50)]
    ref_file, src_file = fragment(tmp_path, "ref", circle), fragment(tmp_path, "src", 2 * circle)  # radius 1 vs 2
    theta = 2 * math.degrees(math.asin(0.05))  # |Rz(theta) p - p| = 2 r sin(theta / 2) = 0.1 r
    rec = record(3, 1, scene="s", estimated_transform=gt @ rz(theta), ref_fragment=np.array(ref_file),
                 src_fragment=np.array(src_file))
    report = MeanDistanceRegistration(str(tmp_path / "bench"), ref_first=ref_first)([rec])
    assert report.pairs[0]["rmse"] == pytest.approx(0.1 if ref_first else 0.2, rel=1e-5)


def test_mean_distance_threshold_is_inclusive_and_online_rmse_strict(tmp_path):
    scene_dir = tmp_path / "s"
    scene_dir.mkdir()
    write_gt_log(scene_dir / "gt.log", [LogEntry(0, 1, 2, np.eye(4))])
    points = np.array([[0, 0, 0], [1, 2, 3], [2, 1, 0]], dtype=np.float64)  # exact in binary: distances exactly 0.25
    rec = record(0, 1, scene="s", estimated_transform=rz(0, (0.25, 0, 0)), transform=np.eye(4), ref_points=points,
                 src_points=points)
    assert MeanDistanceRegistration(str(tmp_path), rmse_threshold=0.25)([rec]).pairs[0]["registered"] is True
    assert TransformRMSERegistration(rmse_threshold=0.25)([rec]).pairs[0]["registered"] is False
    with pytest.raises(ValueError, match="no pair 1 0"):
        MeanDistanceRegistration(str(tmp_path))([record(1, 0, scene="s", estimated_transform=np.eye(4))])
    with pytest.raises(ValueError, match="ref_first must be true"):
        MeanDistanceRegistration(str(tmp_path), ref_first=None)


def test_summary_rows_and_table(tmp_path):
    fmr = FeatureMatchingMetric()([corr_record([0.0, 1.0])])
    rmse = TransformRMSERegistration()([corr_record([0.0], estimated_transform=np.eye(4), src_points=np.zeros((2, 3)))])
    row = summary_row("geo", "3DMatch", {"fmr_ir": fmr, "transform_rmse_rr": rmse}, uses_ground_truth=False)
    assert row["inlier_ratio"] == 0.5 and row["registration_recall"] == 1.0 and row["rr_protocol"] == "transform_rmse_rr"
    oracle = dict(row, method="coff[oracle_gt]", uses_ground_truth=True)
    write_summary(tmp_path, row)
    md, js = write_summary(tmp_path, oracle)
    write_summary(tmp_path, dict(row, inlier_ratio=0.25))  # same method/benchmark: replaced, not duplicated
    text = md.read_text()
    assert text.count("| geo | 3DMatch |") == 1 and "| 25.0 |" in text and "**yes**" in text and "uses GT" in text
    assert "| 100.0 |" in markdown_table([row])
