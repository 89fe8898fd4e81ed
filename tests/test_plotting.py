"""Every figure of ``coff.plotting`` is a non-empty PNG of the requested size, made from a real
(toy-benchmark) evaluation run of two methods, and says what it shows: the registration picture counts
the result's own inliers, an ECDF without a registered pair says so, best and worst pairs are both drawn."""

from __future__ import annotations

import matplotlib.image
import numpy as np
import pytest
import torch
from matplotlib.collections import LineCollection

from coff import plotting
from coff.api import make_result
from coff.containers import Correspondences, TransformEstimate
from coff.evaluation import evaluate, pair_path
from tests.evaluation.toy import SCENE, classical_pipeline, make_toy_benchmark, toy_dataset


@pytest.fixture(scope="module")
def runs(shared_path, tmp_path_factory):
    toy = make_toy_benchmark(tmp_path_factory.mktemp("toy"), shared_path)
    out = tmp_path_factory.mktemp("run")
    evaluate(classical_pipeline(), toy_dataset(toy), out, method="fpfh", progress=False)
    evaluate(classical_pipeline(), toy_dataset(toy), out, benchmark="copy", method="fpfh", progress=False)
    return out, plotting.load_runs([out])


def png_size(path):
    assert path.is_file() and path.stat().st_size > 0
    height, width = matplotlib.image.imread(path).shape[:2]
    return width, height


def test_curves_are_pngs_of_the_requested_size(runs, tmp_path):
    _, found = runs
    assert sorted((r.method, r.benchmark) for r in found) == [("fpfh", "3DMatch"), ("fpfh", "copy")]
    assert png_size(plotting.plot_error_ecdf(found, tmp_path / "ecdf.png", size=(8, 3))) == (800, 300)
    assert png_size(plotting.plot_fmr_curves(found, tmp_path / "fmr.png", size=(9, 4))) == (900, 400)
    assert png_size(plotting.plot_rr_curve(found, tmp_path / "rr.png", size=(5, 4))) == (500, 400)


def test_pair_pictures(runs, tmp_path):
    out, found = runs
    path = plotting.plot_registration(pair_path(out, "3DMatch", SCENE, 0, 2), tmp_path / "pair.png", size=(12, 4))
    assert png_size(path) == (1200, 400)
    written = plotting.plot_best_worst(found[0], tmp_path / "pairs", count=1)
    assert [p.name for p in written] == ["fpfh_3DMatch_best_1.png", "fpfh_3DMatch_worst_1.png"]
    assert all(png_size(p) == (1500, 500) for p in written)


def test_best_and_worst_are_distinct_and_labelled(runs):
    _, found = runs
    run = found[0]
    pairs = [{"scene": "s", "ref": 0, "src": k, "rmse": rmse, "rre": 1.0, "rte": 0.1, "registered": rmse < 0.2}
             for k, rmse in enumerate([0.5, 0.01, 0.3, 0.02, 0.9])]
    run = plotting.Run(run.method, run.benchmark, run.results_dir, {"transform_rmse_rr": {"pairs": pairs}}, None)
    chosen = [(kind, rank, p["src"]) for kind, rank, p in plotting.best_worst_pairs(run, 2)]
    assert chosen == [("best", 1, 1), ("best", 2, 3), ("worst", 1, 4), ("worst", 2, 0)]
    chosen = [(kind, rank, p["src"]) for kind, rank, p in plotting.best_worst_pairs(run, 3)]  # 5 pairs for 6
    assert chosen == [("best", 1, 1), ("best", 2, 3), ("best", 3, 2), ("worst", 1, 4), ("worst", 2, 0)]
    one = plotting.Run(run.method, run.benchmark, run.results_dir, {"transform_rmse_rr": {"pairs": pairs[:1]}}, None)
    assert [(k, r) for k, r, _ in plotting.best_worst_pairs(one, 2)] == [("best", 1)]


def test_the_correspondence_panel_counts_the_results_own_inliers():
    rng = np.random.default_rng(1)
    ref = rng.uniform(0, 2, (500, 3))
    src = ref - [0.1, 0.2, 0.0]  # transform: + (0.1, 0.2, 0)
    transform = np.eye(4)
    transform[:3, 3] = [0.1, 0.2, 0.0]
    pick = rng.choice(500, 240, replace=False)
    noise = rng.normal(size=(240, 3))
    noise *= rng.uniform(0, 0.3, (240, 1)) / np.linalg.norm(noise, axis=1, keepdims=True)  # residuals 0-0.3 m
    corr = Correspondences(torch.from_numpy(ref[pick] + noise).float(), torch.from_numpy(src[pick]).float(),
                           torch.ones(240))
    result = make_result(corr, TransformEstimate(torch.from_numpy(transform)), ref, src, 0.16, "test", {})
    assert 0 < result.num_inliers < 240
    fig = plotting.result_figure(result, ref, src, title="a -> b", max_correspondences=50, max_outliers=20)
    assert fig.axes[2].get_title() == f"{result.num_inliers} of 240 inliers (< 0.16 m)"  # not the metric's 0.1 m
    drawn = {c.get_label(): len(c.get_segments()) for c in fig.axes[2].collections if isinstance(c, LineCollection)}
    assert drawn == {f"inliers (50 of {result.num_inliers} drawn)": 50,
                     f"outliers (20 of {240 - result.num_inliers} drawn)": 20}
    zorder = {c.get_label().split()[0]: c.get_zorder() for c in fig.axes[2].collections if isinstance(c, LineCollection)}
    assert zorder["inliers"] > zorder["outliers"]  # inliers on top
    assert fig._suptitle.get_text() == "a -> b: registration succeeded"
    failed = make_result(corr, TransformEstimate(torch.from_numpy(transform), success=False, reason="too few inliers"),
                         ref, src, 0.16, "test", {})
    assert plotting.result_figure(failed, ref, src)._suptitle.get_text() == "registration FAILED (too few inliers)"


def test_points_are_drawn_in_their_colours(tmp_path):
    import open3d as o3d

    rng = np.random.default_rng(0)
    points, colors = rng.uniform(0, 1, (200, 3)), rng.uniform(0, 1, (200, 3))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.colors = o3d.utility.Vector3dVector(colors)
    o3d.io.write_point_cloud(str(tmp_path / "c.ply"), cloud)
    read = plotting.read_point_colors(tmp_path / "c.ply", 200)
    np.testing.assert_allclose(read, colors, atol=1 / 255)
    assert plotting.read_point_colors(tmp_path / "c.ply", 199) is None  # not these points' colours
    o3d.io.write_point_cloud(str(tmp_path / "plain.ply"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    assert plotting.read_point_colors(tmp_path / "plain.ply") is None
    fig = plotting.pair_figure(points, points, np.eye(4), points[:10], points[:10], ref_colors=read, src_colors=read)
    drawn = fig.axes[0].collections[0].get_facecolors()[:, :3]
    np.testing.assert_allclose(drawn, 0.75 * read + 0.25 * plotting.REF_TINT, atol=1e-6)
    with pytest.raises(ValueError, match=r"ref: expected \(200, 3\) colours"):
        plotting.pair_figure(points, points, np.eye(4), points[:10], points[:10], ref_colors=read[:5])


def test_ecdf_without_a_registered_pair_says_so(runs, tmp_path):
    _, found = runs
    failed = [{"scene": "s", "ref": 0, "src": 1, "rmse": 2.0, "rre": 120.0, "rte": 1.5, "registered": False}]
    run = plotting.Run("fpfh", "3DMatch", found[0].results_dir, {"transform_rmse_rr": {"pairs": failed}},
                       "transform_rmse_rr")
    fig = plotting.ecdf_figure([run])
    assert [t.get_text() for ax in fig.axes for t in ax.texts] == [plotting.NO_PAIR_REGISTERED] * 2
    assert plotting.NO_PAIR_REGISTERED == "no pair registered (RR 0 %)"
    assert fig.axes[0].get_legend().get_texts()[0].get_text() == "fpfh (3DMatch): no pair registered (RR 0 %)"
    assert png_size(plotting.plot_error_ecdf([run], tmp_path / "ecdf.png", size=(8, 3))) == (800, 300)
    good = plotting.ecdf_figure(found)  # the toy runs register their pairs: no such text
    assert not [t for ax in good.axes for t in ax.texts]


def test_pair_picture_without_correspondences(tmp_path):
    points = np.random.default_rng(0).uniform(0, 1, (100, 3))
    np.savez(tmp_path / "pair.npz", ref_points=points, src_points=points + 0.1, estimated_transform=np.eye(4),
             transform=np.eye(4), ref_corr_points=np.zeros((0, 3)), src_corr_points=np.zeros((0, 3)))
    assert png_size(plotting.plot_registration(tmp_path / "pair.npz", tmp_path / "pair.png", size=(6, 2))) == (600, 200)


def test_plot_all_and_errors(runs, tmp_path):
    out, _ = runs
    written = plotting.plot_all([out], tmp_path, benchmark="copy", count=1)
    assert {p.name for p in written} >= {"ecdf_copy.png", "fmr_copy.png", "rr_copy.png"}
    with pytest.raises(FileNotFoundError, match="not a folder written by coff eval"):
        plotting.load_runs([tmp_path / "nothing"])
    with pytest.raises(ValueError, match="no run of benchmark"):
        plotting.load_runs([out], benchmark="3DLoMatch")
