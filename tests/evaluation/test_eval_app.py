"""``coff eval`` as the ``eval`` config's job: a ``-m`` sweep writes one folder per job whose summary is
what a single run of that job writes; subsets of the pairs (``dataset.subset.*``) scored from a full
run's per-pair results (``reuse=RUN_DIR``) equal a run of the subset itself; bad keys and values fail
in one line before any pair runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from coff.cli.main import main
from tests.conftest import REPO_ROOT
from tests.evaluation.toy import SCENE, VOXEL, make_toy_benchmark

TOY = ["--dataset", "threedmatch", "dataset.source=gt_log", f"backbone.voxel_size={VOXEL}", "--quiet"]


@pytest.fixture(scope="module")
def toy(shared_path, tmp_path_factory):
    return make_toy_benchmark(tmp_path_factory.mktemp("toy"), shared_path)


def coff_eval(*argv) -> int:
    return main(["eval", *map(str, argv)])


def summary_rows(out: Path) -> dict[str, dict]:
    """benchmark -> the summary row of ``out``."""
    return {row["benchmark"]: row for row in json.loads((out / "summary.json").read_text())["rows"]}


def test_a_sweep_over_two_estimators_runs_one_job_per_folder_like_single_runs(toy, tmp_path, capsys):
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-m", "coff", "eval", "-m", *TOY, f"dataset.root={toy}",
                           "--out", str(tmp_path / "sweep"), "estimator=svd,ransac"],
                          env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    jobs = sorted(p for p in (tmp_path / "sweep").iterdir() if p.is_dir())
    assert [p.name.split("_", 1)[0] for p in jobs] == ["0", "1"]
    for job, estimator in zip(jobs, ("svd", "ransac")):
        assert f"estimator={estimator}" in job.name
        config = yaml.safe_load((job / "config" / "3DMatch.yaml").read_text())  # resolved
        assert config["model"]["estimator"]["name"] == estimator and config["out"] == str(job)
        assert len(list((job / "features" / "3DMatch" / SCENE).glob("*.npz"))) == 2
        assert (job / "registration" / "3DMatch" / SCENE / "est.log").is_file()
        row = summary_rows(job)["3DMatch"]
        assert json.loads((job / "metrics" / "3DMatch.json").read_text())["summary"] == row
        assert row["num_pairs"] == 2 and row["registration_recall"] == 1.0
        # the same job run on its own (the options' path, in this process) gives the same row
        single = tmp_path / f"single_{estimator}"
        assert coff_eval(*TOY, f"dataset.root={toy}", "--out", single, f"estimator={estimator}") == 0
        assert summary_rows(single)["3DMatch"] == row
    assert summary_rows(jobs[0])["3DMatch"]["rre"] > summary_rows(jobs[1])["3DMatch"]["rre"]  # RANSAC refines
    capsys.readouterr()
    assert coff_eval(*TOY, f"dataset.root={toy}", "--out", jobs[0], "estimator=svd") == 0  # a job folder resumes
    assert "2 pairs (0 run now, 2 already done)" in capsys.readouterr().out


def test_a_sweep_over_checkpoints_keeps_each_checkpoints_model_config_under_model_overrides(toy, tmp_path):
    import torch

    from coff.checkpoints import save_checkpoint
    from coff.models.coff import CoFFModel
    from tests.evaluation.test_evaluate import TINY

    config = {**TINY, "select": "all_valid", "pixel_features": False, "fusion": "none"}
    for seed in (0, 1):
        torch.manual_seed(seed)
        save_checkpoint(CoFFModel(**config), tmp_path / f"coff{seed}.pth", config={"name": "coff", **config})
    # model.select is no key of the eval config's preset model (feature_matching): only the checkpoints' models have it
    done = subprocess.run([sys.executable, "-m", "coff", "eval", "-m", *TOY, f"dataset.root={toy}", "--limit", "1",
                           "dataset.pixel_features=false", "dataset.views=false", "--out", str(tmp_path / "sweep"),
                           "model.select=oracle_gt",
                           f"checkpoint={tmp_path / 'coff0.pth'},{tmp_path / 'coff1.pth'}"],
                          env={**os.environ, "PYTHONPATH": str(REPO_ROOT), "OMP_NUM_THREADS": "1"},
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    jobs = sorted(p for p in (tmp_path / "sweep").iterdir() if p.is_dir())
    for job, seed in zip(jobs, (0, 1), strict=True):
        (row,) = summary_rows(job).values()
        assert row["method"] == f"coff[oracle_gt]@coff{seed}" and row["uses_ground_truth"] is True
        model = yaml.safe_load(next((job / "config").glob("*.yaml")).read_text())["model"]
        assert model["name"] == "coff" and model["select"] == "oracle_gt" and model["backbone"]["init_dim"] == 16


@pytest.fixture(scope="module")
def synthetic_run(synthetic_tiny, tmp_path_factory):
    """FPFH + RANSAC over the tiny synthetic 3DMatch benchmark (pairs (0, 1), planar score 0.66, and
    (0, 2), planar score 1.0): (dataset root, run folder)."""
    root, out = synthetic_tiny[0], tmp_path_factory.mktemp("full")
    assert coff_eval("--dataset", "threedmatch", f"dataset.root={root}", "--out", out, "--quiet") == 0
    return root, out


@pytest.mark.parametrize("subset, benchmark, pairs", [
    ("dataset.subset.planar_min=0.7", "3DMatch_planar0.7", ["0_2"]),
    ("dataset.subset.planar_max=0.7", "3DMatch_nonplanar0.7", ["0_1"]),
    ("dataset.subset.stride=2", "3DMatch_stride2", ["0_1"]),
    ("dataset.subset.limit=1", "3DMatch_first1", ["0_1"]),
    ('dataset.subset.pairs=["synth-001-room 0 2"]', None, ["0_2"]),
])
def test_a_subset_scored_from_the_full_run_equals_a_run_of_the_subset(synthetic_run, tmp_path, subset, benchmark,
                                                                         pairs):
    root, full = synthetic_run
    common = ["--dataset", "threedmatch", f"dataset.root={root}", subset, "--quiet"]
    assert coff_eval(*common, "--out", tmp_path / "direct") == 0
    assert coff_eval(*common, "--out", full, f"reuse={full}") == 0  # into the run's own folder
    (name,) = (b for b in summary_rows(tmp_path / "direct") if b != "3DMatch")
    assert benchmark is None or name == benchmark
    assert summary_rows(full)[name] == summary_rows(tmp_path / "direct")[name]
    assert summary_rows(full)["3DMatch"]["num_pairs"] == 2  # the run's own row stays
    direct_features = tmp_path / "direct" / "features"
    assert sorted(p.stem for p in direct_features.glob("*/*/*.npz")) == pairs
    assert sorted(p.name for p in (full / "features").iterdir()) == ["3DMatch"]  # nothing copied or linked
    reused = json.loads(next((full / "metrics").glob(f"{next(direct_features.iterdir()).name}.json")).read_text())
    assert reused["from_run"] == str(full) and reused["from_benchmark"] == "3DMatch"
    direct = json.loads(next((tmp_path / "direct" / "metrics").glob("*.json")).read_text())
    assert reused["metrics"] == direct["metrics"]  # every pair's and scene's numbers


def test_a_pairs_file_selects_its_pairs_in_the_dataset_order(toy, tmp_path):
    (tmp_path / "pairs.txt").write_text(f"# the non-consecutive pair, then the other\n{SCENE} 0 2\n{SCENE} 0 1\n")
    assert coff_eval(*TOY, f"dataset.root={toy}", "--out", tmp_path / "run",
                     f"dataset.subset.pairs={tmp_path / 'pairs.txt'}", "--limit", "1") == 0
    (row,) = summary_rows(tmp_path / "run").values()
    assert row["benchmark"] == "3DMatch_pairs-pairs" and row["num_pairs"] == 1
    assert [p.stem for p in (tmp_path / "run").glob("features/*/*/*.npz")] == ["0_1"]


@pytest.mark.parametrize("arguments, expect", [
    (["dataset.subset.stride=0"], ("dataset.subset.stride", ">= 1", "0")),
    (["dataset.subset.limit=-2"], ("dataset.subset.limit", ">= 1", "-2")),
    (["dataset.subset.planar_min=1.5"], ("dataset.subset.planar_min", "[0, 1]", "1.5")),
    (["dataset.subset.planar_min=0.7"], ("dataset.subset.planar_min", "no planar_score", f"{SCENE} 0 1")),
    (["dataset.subset.strid=2"], ("dataset.subset.strid",)),
    ([f'dataset.subset.pairs=["{SCENE} 0 5"]'], ("dataset.subset.pairs", "not pairs of", f"{SCENE} 0 5")),
    (['dataset.subset.pairs=["0 5"]'], ("dataset.subset.pairs[0]", "scene ref src", "0 5")),
    (["dataset.subset.pairs=nope.txt"], ("dataset.subset.pairs", "nope.txt", "not found")),
    (["dataset.subset.pairs=[]"], ("dataset.subset.pairs", "empty")),
    (["limit=0"], ("limit", ">= 1", "0")),
    (["device=gpu"], ("device", "cpu or cuda", "gpu")),
    (["quiet=maybe"], ("quiet", "true or false", "maybe")),
    (["bogus=1"], ("bogus",)),
    (["reuse=nowhere"], ("reuse=nowhere", "features/")),
    (["-m", "estimator=svd,bogus"], ("job 1 of the sweep", "estimator=bogus", "svd")),
])
def test_bad_keys_fail_in_one_line_before_any_pair_runs(toy, tmp_path, capsys, arguments, expect):
    capsys.readouterr()
    assert coff_eval(*TOY, f"dataset.root={toy}", "--out", tmp_path / "run", *arguments) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith("error: ") and len(captured.err.strip().splitlines()) == 1, captured.err
    for text in expect:
        assert text in captured.err, captured.err
    assert not (tmp_path / "run").exists()


def test_reuse_refuses_pairs_the_run_lacks_and_replacing_its_own_scores(toy, tmp_path, capsys):
    run = tmp_path / "run"
    assert coff_eval(*TOY, f"dataset.root={toy}", "--out", run, "--limit", "1") == 0  # pair (0, 1) only
    capsys.readouterr()
    assert coff_eval(*TOY, f"dataset.root={toy}", "--out", tmp_path / "other", f"reuse={run}") == 2
    err = capsys.readouterr().err
    assert "1 of the 2 selected pairs have no result" in err and "0_2.npz" in err
    assert coff_eval(*TOY, f"dataset.root={toy}", "--out", run, f"reuse={run}", "--limit", "1") == 2
    assert "would replace the run's own" in capsys.readouterr().err
    named = tmp_path / "named"
    assert coff_eval(*TOY, f"dataset.root={toy}", "--out", named, "--benchmark", "mine") == 0
    capsys.readouterr()
    assert coff_eval(*TOY, f"dataset.root={toy}", "--out", tmp_path / "other", f"reuse={named}") == 2
    err = capsys.readouterr().err
    assert "no per-pair results of benchmark 3DMatch" in err and "it holds: mine" in err
    assert not (tmp_path / "other").exists()


def test_scores_reused_into_another_folder_plot_from_the_run_they_came_from(synthetic_run, tmp_path):
    root, full = synthetic_run
    out = tmp_path / "planar"
    assert coff_eval("--dataset", "threedmatch", f"dataset.root={root}", "dataset.subset.planar_min=0.7",
                     "--out", out, f"reuse={full}", "--quiet") == 0
    assert not (out / "features").exists()
    assert main(["plot", str(out), "--out", str(tmp_path / "figures"), "--pairs", "1"]) == 0
    assert (tmp_path / "figures" / "fmr_3DMatch_planar0.7.png").stat().st_size > 0
    (picture,) = (tmp_path / "figures" / "pairs").glob("*.png")  # the subset's one pair, read from the run
    assert "3DMatch_planar0.7_best_1" in picture.name
