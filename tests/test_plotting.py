"""Every figure of ``coff.plotting`` is a non-empty PNG of the requested size, made from a real
(toy-benchmark) evaluation run of two methods."""

from __future__ import annotations

import matplotlib.image
import numpy as np
import pytest

from coff import plotting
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
    assert [p.name for p in written] == ["fpfh_3DMatch_best_0.png"]  # one RR pair: no distinct worst one
    assert png_size(written[0]) == (1500, 500)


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
