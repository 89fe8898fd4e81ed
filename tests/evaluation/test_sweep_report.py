"""Issue 13's acceptance, end to end: ``coff eval -m`` over two values of one key, run by Hydra's joblib
launcher as two parallel jobs, gives two job folders, and ``coff report`` on the sweep a table of two
rows whose numbers are the jobs' own summaries, labelled by the swept key alone."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT
from tests.evaluation.test_eval_app import TOY, summary_rows
from tests.evaluation.toy import make_toy_benchmark

SCORES = ("num_pairs", "feature_match_recall", "inlier_ratio", "registration_recall", "rre", "rte", "pir",
          "uses_ground_truth")


@pytest.fixture(scope="module")
def toy(shared_path, tmp_path_factory):
    return make_toy_benchmark(tmp_path_factory.mktemp("toy"), shared_path)


def run_coff(*argv: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "coff", *argv], env=env, capture_output=True, text=True, timeout=600)


def test_a_joblib_sweep_of_two_jobs_reports_two_rows_equal_to_the_jobs_summaries(toy, tmp_path):
    sweep = tmp_path / "sweep"
    done = run_coff("eval", "-m", *TOY, f"dataset.root={toy}", "--out", str(sweep), "estimator=svd,ransac",
                    "hydra/launcher=joblib", "hydra.launcher.n_jobs=2")
    assert done.returncode == 0, done.stderr[-3000:]
    assert "Joblib.Parallel(n_jobs=2" in done.stdout + done.stderr
    jobs = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert len(jobs) == 2

    done = run_coff("report", str(sweep), "--out", str(tmp_path / "report.md"))
    assert done.returncode == 0, done.stderr[-3000:]
    rows = json.loads((tmp_path / "report.json").read_text())["evaluated"]
    assert [row["method"] for row in rows] == ["feature_matching [estimator.name=svd]",
                                               "feature_matching [estimator.name=ransac]"]
    for row, job in zip(rows, jobs):
        assert row["run"] == str(job)
        summary = summary_rows(job)["3DMatch"]
        assert {key: row[key] for key in SCORES} == {key: summary[key] for key in SCORES}
    lines = (tmp_path / "report.md").read_text().splitlines()
    assert sum(line.startswith("| feature_matching [estimator.name=") and "| 3DMatch | 2 |" in line
               for line in lines) == 2  # the benchmark's table; the methods table lists them again
