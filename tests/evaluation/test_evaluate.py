"""``evaluate`` on a toy 3DMatch-layout benchmark (a real fragment and two moved copies): the
classical FPFH + RANSAC pipeline registers both pairs exactly (RR 100 %, RRE / RTE ~ 0), runs resume,
a tiny learned model writes the coarse fields, an oracle_gt CoFF run records the GT use, and two
processes evaluating into one folder share the pairs through claim files."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import threading
import time

import numpy as np
import pytest
import torch

from coff.checkpoints import save_checkpoint
from coff.cli.evaluate import add_parser
from coff.data.benchmark import read_gt_log
from coff.evaluation import evaluate, pair_path
from coff.evaluation.claims import claim_path
from coff.models.coff import CoFFModel
from coff.models.geotransformer import GeoTransformerModel
from coff.report.runs import read_evaluated
from coff.utils.atomic import atomic_savez
from tests.evaluation.toy import SCENE, TRANSFORMS, VOXEL, classical_pipeline, make_toy_benchmark, toy_dataset

OFFICIAL_FIELDS = ("ref_points", "src_points", "ref_points_c", "src_points_c", "ref_node_corr_indices",
                   "src_node_corr_indices", "ref_corr_points", "src_corr_points", "corr_scores", "gt_node_corr_indices",
                   "gt_node_corr_overlaps", "estimated_transform", "transform", "overlap")
TINY = dict(backbone={"name": "kpconv_fpn", "init_dim": 16, "group_norm": 8, "voxel_size": VOXEL},
            matcher={"name": "geotransformer", "input_dim": 256, "hidden_dim": 64, "output_dim": 64, "num_heads": 2,
                     "blocks": ["self", "cross"]},
            pyramid={"voxel_size": VOXEL})


@pytest.fixture(scope="module")
def toy(shared_path, tmp_path_factory):
    return make_toy_benchmark(tmp_path_factory.mktemp("toy"), shared_path)


@pytest.fixture(scope="module")
def classical_run(toy, tmp_path_factory):
    out = tmp_path_factory.mktemp("classical")
    return out, evaluate(classical_pipeline(), toy_dataset(toy), out, method="fpfh", progress=False)


def test_classical_pipeline_registers_the_moved_copies(classical_run):
    out, report = classical_run
    assert report.num_pairs == 2 and report.num_run == 2 and not report.uses_ground_truth
    row = report.summary
    assert row["registration_recall"] == 1.0 and row["rr_protocol"] == "threedmatch_benchmark"
    assert row["rre"] < 0.05 and row["rte"] < 0.005 and row["feature_match_recall"] == 1.0
    assert row["inlier_ratio"] > 0.95 and math.isnan(row["pir"])  # no superpoints: no PIR
    rr = report.metrics["threedmatch_benchmark"]
    assert [(p["ref"], p["src"]) for p in rr.pairs] == [(0, 2)]  # (0, 1) is consecutive: not counted
    with np.load(pair_path(out, "3DMatch", SCENE, 0, 2)) as data:
        np.testing.assert_allclose(data["estimated_transform"], TRANSFORMS[2], atol=1e-3)
        np.testing.assert_allclose(data["transform"], TRANSFORMS[2], atol=1e-7)
        assert bool(data["registration_success"]) and str(data["registration_reason"]) is not None
        assert not bool(data["uses_ground_truth"]) and "ref_points_c" not in data.files
    est = read_gt_log(out / "registration" / "3DMatch" / SCENE / "est.log")
    assert [(e.i, e.j, e.n) for e in est] == [(0, 1, 60), (0, 2, 60)]
    np.testing.assert_allclose(est[1].matrix, TRANSFORMS[2], atol=1e-3)
    metrics = json.loads((out / "metrics" / "3DMatch.json").read_text())
    assert metrics["summary"]["registration_recall"] == 1.0 and metrics["uses_ground_truth"] is False
    assert "| fpfh | 3DMatch | 2 | 100.0 |" in (out / "summary.md").read_text()


def test_runs_resume(toy, classical_run):
    out, first = classical_run
    again = evaluate(classical_pipeline(), toy_dataset(toy), out, method="fpfh", progress=False)
    assert again.num_run == 0 and again.num_skipped == 2 and again.summary == first.summary
    assert json.loads((out / "metrics" / "3DMatch.json").read_text())["pairs_run"] == 0
    assert read_evaluated(out)[0].wall_seconds is None  # a resumed call's wall time is not the run's
    pair_path(out, "3DMatch", SCENE, 0, 1).unlink()
    assert evaluate(classical_pipeline(), toy_dataset(toy), out, method="fpfh", progress=False).num_run == 1


def test_learned_model_writes_the_official_fields_and_never_sees_the_ground_truth(toy, tmp_path):
    torch.manual_seed(0)
    model = GeoTransformerModel(**TINY)
    seen = []
    run = model.run
    model.run = lambda inputs, node_targets=None: seen.append(inputs.transform) or run(inputs, node_targets)
    report = evaluate(model, toy_dataset(toy), tmp_path, limit=1, progress=False)
    assert seen == [None] and report.num_pairs == 1 and not model.training
    with np.load(pair_path(tmp_path, "3DMatch", SCENE, 0, 1)) as data:
        assert set(OFFICIAL_FIELDS) <= set(data.files)
        assert data["gt_node_corr_indices"].shape[1] == 2 and len(data["gt_node_corr_overlaps"]) > 0
        assert bool((data["gt_node_corr_overlaps"] > 0).all())
    assert 0.0 <= report.summary["pir"] <= 1.0


def test_oracle_run_records_the_ground_truth_use_everywhere(toy, tmp_path):
    torch.manual_seed(0)
    model = CoFFModel(**TINY, select="oracle_gt", pixel_features=False, fusion="none")
    report = evaluate(model, toy_dataset(toy), tmp_path, limit=1, progress=False)
    assert report.uses_ground_truth and report.method == "CoFFModel[oracle_gt]"
    with np.load(pair_path(tmp_path, "3DMatch", SCENE, 0, 1)) as data:
        assert bool(data["uses_ground_truth"])
    assert json.loads((tmp_path / "metrics" / "3DMatch.json").read_text())["uses_ground_truth"] is True
    assert json.loads((tmp_path / "summary.json").read_text())["rows"][0]["uses_ground_truth"] is True
    assert json.loads((tmp_path / "registration" / "3DMatch" / "run.json").read_text())["uses_ground_truth"] is True
    assert "**yes**" in (tmp_path / "summary.md").read_text()
    with pytest.raises(ValueError, match="uses_ground_truth=True"):  # never mixed with a GT-free run
        evaluate(classical_pipeline(), toy_dataset(toy), tmp_path, limit=1, progress=False)


def test_eval_cli(toy, tmp_path, capsys):
    import argparse

    parser = argparse.ArgumentParser(prog="coff")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["eval", "--dataset", "threedmatch", "--out", str(tmp_path), "--limit", "1", "--quiet",
                              f"dataset.root={toy}", "dataset.source=gt_log", f"backbone.voxel_size={VOXEL}"])
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "1 pairs (1 run now" in printed and "| feature_matching | 3DMatch | 1 |" in printed
    assert (tmp_path / "config" / "3DMatch.yaml").is_file()
    args = parser.parse_args(["plot", str(tmp_path), "--out", str(tmp_path / "figures"), "--pairs", "1"])
    assert args.func(args) == 0
    assert (tmp_path / "figures" / "ecdf_3DMatch.png").stat().st_size > 0


def test_eval_cli_takes_the_checkpoint_as_an_override(toy, tmp_path, capsys):
    import argparse

    torch.manual_seed(0)
    save_checkpoint(GeoTransformerModel(**TINY), tmp_path / "tiny.pth", config={"name": "geotransformer", **TINY})
    parser = argparse.ArgumentParser(prog="coff")
    add_parser(parser.add_subparsers(dest="command", required=True))
    common = ["eval", "--dataset", "threedmatch", "--out", str(tmp_path / "run"), "--limit", "1", "--quiet",
              f"dataset.root={toy}", "dataset.source=gt_log"]
    args = parser.parse_args([*common, f"checkpoint={tmp_path / 'tiny.pth'}"])
    assert args.func(args) == 0
    assert "| geotransformer@tiny | 3DMatch | 1 |" in capsys.readouterr().out
    args = parser.parse_args(["eval", "--checkpoint", str(tmp_path / "tiny.pth"), *common[1:],
                              f"checkpoint={tmp_path / 'other.pth'}"])
    with pytest.raises(SystemExit, match="two different checkpoints"):
        args.func(args)


# --------------------------------------------------------------------------- two processes, one folder
def write_claim(path, pid, host=None, age=0.0):
    claim_path(path).parent.mkdir(parents=True, exist_ok=True)
    claim_path(path).write_text(json.dumps({"pid": pid, "host": host or socket.gethostname(),
                                            "time": time.time() - age, "token": "theirs"}))


def counting_pipeline(calls):
    pipeline = classical_pipeline()
    register = pipeline.register_points
    pipeline.register_points = lambda ref, src, names=None, **kw: (calls.append(names)
                                                                   or register(ref, src, names=names, **kw))
    return pipeline


def test_a_pair_claimed_by_a_live_process_is_left_to_it_and_waited_for(toy, classical_run, tmp_path, capsys):
    theirs, mine = pair_path(tmp_path, "3DMatch", SCENE, 0, 1), pair_path(tmp_path, "3DMatch", SCENE, 0, 2)
    other = subprocess.Popen(["sleep", "30"])  # stands for the other `coff eval`, running pair (0, 1)
    try:
        write_claim(theirs, other.pid)
        with np.load(pair_path(classical_run[0], "3DMatch", SCENE, 0, 1)) as data:
            their_arrays = dict(data)
        their_arrays["estimated_transform"] = TRANSFORMS[1].copy()
        their_arrays["estimated_transform"][:3, 3] += 0.02  # recognisable: their estimate, not ours

        def finish_theirs():  # once this process has done its own pair and waits, the other one finishes
            while not mine.is_file():
                time.sleep(0.02)
            time.sleep(0.2)
            atomic_savez(theirs, **their_arrays)
            claim_path(theirs).unlink()

        finisher = threading.Thread(target=finish_theirs)
        finisher.start()
        calls = []
        report = evaluate(counting_pipeline(calls), toy_dataset(toy), tmp_path, method="fpfh", poll_interval=0.05)
        finisher.join()
    finally:
        other.kill()
        other.wait()
    assert calls == [(f"{SCENE} fragment 0", f"{SCENE} fragment 2")]  # pair (0, 1) was not run here
    assert report.num_pairs == 2 and report.num_run == 1 and report.num_waited == 1 and report.num_skipped == 1
    assert "1 pair(s) are being run by other processes (pid" in capsys.readouterr().err
    est = read_gt_log(tmp_path / "registration" / "3DMatch" / SCENE / "est.log")
    np.testing.assert_allclose(est[0].matrix, their_arrays["estimated_transform"], atol=1e-6)  # theirs is used
    assert not list(tmp_path.rglob("*.claim*"))


def test_stale_claims_are_taken_over(toy, tmp_path):
    dead = subprocess.Popen(["true"])
    dead.wait()
    write_claim(pair_path(tmp_path, "3DMatch", SCENE, 0, 1), dead.pid)  # its process is gone
    write_claim(pair_path(tmp_path, "3DMatch", SCENE, 0, 2), 1, host="elsewhere", age=120)  # too old
    calls = []
    report = evaluate(counting_pipeline(calls), toy_dataset(toy), tmp_path, method="fpfh", progress=False,
                      claim_timeout=60)
    assert len(calls) == 2 and report.num_run == 2 and report.num_waited == 0
    assert not list(tmp_path.rglob("*.claim*"))


def test_waiting_gives_up_with_a_message(toy, tmp_path):
    write_claim(pair_path(tmp_path, "3DMatch", SCENE, 0, 1), 1, host="elsewhere")  # fresh, never finishes
    with pytest.raises(TimeoutError, match=r"none of the 1 pair\(s\) claimed by other processes finished in 0.2 s.*"
                                           r"pid 1 on elsewhere.*run the evaluation again"):
        evaluate(classical_pipeline(), toy_dataset(toy), tmp_path, limit=1, progress=False, wait_timeout=0.2,
                 poll_interval=0.05)


def test_a_failing_pair_releases_its_claim(toy, tmp_path):
    pipeline = classical_pipeline()

    def fail(*args, **kwargs):
        raise RuntimeError("boom")

    pipeline.register_points = fail
    with pytest.raises(RuntimeError, match="boom"):
        evaluate(pipeline, toy_dataset(toy), tmp_path, limit=1, progress=False)
    assert pair_path(tmp_path, "3DMatch", SCENE, 0, 1).parent.is_dir() and not list(tmp_path.rglob("*.claim*"))
