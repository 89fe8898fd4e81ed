"""``coff.report`` on two real ``coff eval`` folders of the toy benchmark (FPFH + RANSAC, their
configs differing in one estimator setting), a Hydra sweep holding copies of them and a training
run folder: a row per run and benchmark with the summary's numbers, labelled by the differing key,
CSV / JSON / markdown agreeing, the figures and the training curves written."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from coff.evaluation import evaluate
from coff.report import FoundRuns, build_report, find_runs, write_report
from coff.report.runs import EvaluatedBenchmark, read_evaluated
from tests.evaluation.toy import classical_pipeline, make_toy_benchmark, toy_dataset
from tests.report.training_run import make_training_run

NUMBERS = ("num_pairs", "feature_match_recall", "inlier_ratio", "registration_recall", "rre", "rte", "pir")


def write_config(run_dir, benchmark, root, max_iterations):
    """``config/<benchmark>.yaml`` as ``coff eval`` writes it: the resolved config, ``model.estimator``
    a copy of ``estimator``."""
    estimator = {"name": "ransac", "max_iterations": max_iterations}
    config = {"model": {"name": "feature_matching", "estimator": estimator}, "estimator": estimator,
              "checkpoint": None, "device": "cpu", "dataset": {"name": "threedmatch", "root": str(root),
                                                               "benchmark": benchmark}}
    (run_dir / "config").mkdir(exist_ok=True)
    (run_dir / "config" / f"{benchmark}.yaml").write_text(OmegaConf.to_yaml(config))


@pytest.fixture(scope="module")
def eval_runs(shared_path, tmp_path_factory):
    """Two eval folders: ``a`` with 3DMatch (both pairs) and ``copy`` (one pair), ``b`` with 3DMatch (one pair)."""
    toy = make_toy_benchmark(tmp_path_factory.mktemp("toy"), shared_path)
    a, b = tmp_path_factory.mktemp("a"), tmp_path_factory.mktemp("b")
    for out, benchmark, limit, iterations in ((a, None, None, 1000), (a, "copy", 1, 1000), (b, None, 1, 5000)):
        report = evaluate(classical_pipeline(), toy_dataset(toy), out, benchmark=benchmark, method="fpfh", limit=limit,
                          progress=False)
        write_config(out, report.benchmark, toy, iterations)
    return a, b


def summary_rows(run_dir):
    return {r["benchmark"]: r for r in json.loads((run_dir / "summary.json").read_text())["rows"]}


def csv_value(text, like):
    """A CSV cell read back as the type of the JSON value ``like`` (an empty cell: None)."""
    if text == "":
        return None
    return text == "True" if isinstance(like, bool) else type(like)(text)


def test_one_row_per_run_and_benchmark_with_the_summarys_numbers_labelled_by_the_differing_key(eval_runs, tmp_path):
    a, b = eval_runs
    write_report([a, b], tmp_path / "REPORT.md")
    records = json.loads((tmp_path / "REPORT.json").read_text())["evaluated"]
    assert [(r["benchmark"], r["run"]) for r in records] == [("3DMatch", str(a)), ("3DMatch", str(b)), ("copy", str(a))]
    for record in records:
        row = summary_rows(Path(record["run"]))[record["benchmark"]]
        assert all(record[key] == row[key] for key in NUMBERS), record  # as summary.json has them, nulls included
        assert record["uses_ground_truth"] is False and record["model"] == "feature_matching"
        assert record["seconds_per_pair"] > 0 and record["seconds_total"] >= record["seconds_per_pair"]
        assert record["wall_seconds"] >= record["seconds_total"]  # one call ran every pair: its wall time covers them
    assert [r["method"] for r in records] == [
        "fpfh [estimator.max_iterations=1000]", "fpfh [estimator.max_iterations=5000]", "fpfh [estimator.max_iterations=1000]"]
    assert records[0]["settings"] == {"estimator.max_iterations": "1000"}  # not its copy model.estimator.max_iterations


def test_csv_and_json_agree_with_the_markdown(eval_runs, tmp_path):
    a, b = eval_runs
    write_report([a, b], tmp_path / "REPORT.md")
    records = json.loads((tmp_path / "REPORT.json").read_text())["evaluated"]
    with open(tmp_path / "REPORT.csv", newline="") as f:
        lines = list(csv.DictReader(f))
    assert len(lines) == len(records)
    for line, record in zip(lines, records):
        assert line["config.estimator.max_iterations"] == record["settings"]["estimator.max_iterations"]
        for key, value in record.items():
            if key != "settings":
                assert csv_value(line[key], value) == value, key  # floats written in full: equal, not close
    markdown = (tmp_path / "REPORT.md").read_text()
    benchmark_tables = markdown.split("## Methods")[0]
    tables = [line.split(" | ") for line in benchmark_tables.splitlines() if line.startswith("| fpfh")]
    assert len(tables) == len(records)
    for cells, record in zip(tables, records):  # method, benchmark, pairs, FMR, IR, RR, RRE, RTE, PIR, ...
        assert cells[0] == "| " + record["method"] and cells[1] == record["benchmark"]
        assert cells[2] == str(record["num_pairs"])
        assert cells[5] == ("-" if record["registration_recall"] is None else f"{100 * record['registration_recall']:.1f}")
        assert cells[11] == f"{record['seconds_per_pair']:.2f}" and cells[12] == f"{record['wall_seconds']:.0f} |"
    assert markdown.index("## 3DMatch") < markdown.index("## copy")  # a table per benchmark, in the order found


def test_figures_and_training_curves_are_written(eval_runs, tmp_path):
    a, b = eval_runs
    training = make_training_run(tmp_path / "runs" / "lr3", 1e-3)
    make_training_run(tmp_path / "runs" / "lr4", 1e-4)
    written = write_report([a, b, tmp_path / "runs"], tmp_path / "out" / "REPORT.md", window=10)
    figures = tmp_path / "out" / "REPORT_figures"
    for name in ("rr.png", "ecdf_3DMatch.png", "ecdf_copy.png", "training.png"):
        assert (figures / name) in written and (figures / name).stat().st_size > 0
    report = json.loads((tmp_path / "out" / "REPORT.json").read_text())
    assert set(report["figures"].values()) == {f"REPORT_figures/{p.name}" for p in written if p.suffix == ".png"}
    lr3 = report["training"][0]
    assert lr3["run"] == "lr3" and lr3["run_dir"] == str(training) and lr3["last_step"] == 19 and lr3["finished"]
    assert lr3["settings"] == {"optim.lr": "0.001"} and lr3["wall_seconds"] == 3723.5
    assert lr3["last_loss"] == pytest.approx(sum(3.0 - 0.1 * s for s in range(10, 20)) / 10)  # the last 10 steps
    assert lr3["last_coarse"] is None  # not logged
    markdown = (tmp_path / "out" / "REPORT.md").read_text()
    assert "| lr3 | 19 | yes | 1:02:04 |" in markdown and "optim.lr=0.001" in markdown
    assert "](REPORT_figures/training.png)" in markdown
    with open(tmp_path / "out" / "REPORT_training.csv", newline="") as f:
        assert [line["config.optim.lr"] for line in csv.DictReader(f)] == ["0.001", "0.0001"]


def test_a_sweep_is_found_by_the_walk_and_a_folder_counts_once(eval_runs, tmp_path):
    a, b = eval_runs
    sweep = tmp_path / "multirun" / "2026-01-01"
    sweep.mkdir(parents=True)
    (sweep / "multirun.yaml").write_text("hydra: {}\n")
    shutil.copytree(a, sweep / "0_estimator.max_iterations=1000")
    shutil.copytree(b, sweep / "1_estimator.max_iterations=5000")
    found = find_runs([tmp_path / "multirun", sweep / "0_estimator.max_iterations=1000"])
    assert [(e.run_dir.name, e.benchmark) for e in found.evaluated] == [
        ("0_estimator.max_iterations=1000", "3DMatch"), ("0_estimator.max_iterations=1000", "copy"),
        ("1_estimator.max_iterations=5000", "3DMatch")]


def test_the_same_method_in_two_folders_is_told_apart_by_the_folder(eval_runs, tmp_path):
    a, _ = eval_runs
    copy = shutil.copytree(a, tmp_path / "again")
    rows = build_report(find_runs([a, copy]), [str(a), str(copy)]).rows
    assert [(row.benchmark, row.method) for row in rows] == [
        ("3DMatch", f"fpfh @{a.name}"), ("3DMatch", "fpfh @again"), ("copy", f"fpfh @{a.name}"), ("copy", "fpfh @again")]


def test_same_named_benchmarks_of_other_datasets_are_qualified(eval_runs):
    a, b = eval_runs
    rows = read_evaluated(a)[:1] + read_evaluated(b)
    other_root = {**rows[1].config, "dataset.root": "/data/RK"}
    rows[1] = EvaluatedBenchmark(rows[1].run_dir, rows[1].summary, other_root, rows[1].config_path, rows[1].metrics,
                                 rows[1].pair_seconds)
    report = build_report(FoundRuns(rows, []), ["a", "b"])
    toy_root = Path(rows[0].config["dataset.root"]).name
    assert [row.benchmark for row in report.rows] == [f"3DMatch [root={toy_root}]", "3DMatch [root=RK]"]


@pytest.mark.parametrize("second_row_sets_root", [True, False])
def test_a_table_rows_own_dataset_root_keeps_its_benchmark(eval_runs, second_row_sets_root):
    """Table F's rows each read their selector's features (``dataset.root`` among the row's overrides),
    the redkitchen table's FPFH row reads other fragments than the rows that keep the table's root:
    one 3DMatch table with a row each, not one table per root (``roots.*`` label nothing)."""
    a, b = eval_runs
    rows = read_evaluated(a)[:1] + read_evaluated(b)
    for index, (name, root) in enumerate((("complement", "/data/MINI"), ("random", "/data/MINI_RANDOM"))):
        overrides = [f"checkpoint={name}.pth"]
        if index == 0 or second_row_sets_root:
            overrides.append(f"dataset.root={root}")
        config = {**rows[index].config, "dataset.root": root, "row": name, "rows." + name: json.dumps(overrides),
                  "roots.rk": "???" if index else root}
        rows[index] = EvaluatedBenchmark(rows[index].run_dir, {**rows[index].summary, "method": name}, config,
                                         rows[index].config_path, rows[index].metrics, rows[index].pair_seconds)
    report = build_report(FoundRuns(rows, []), ["a", "b"])
    assert [(row.benchmark, row.method) for row in report.rows] == [("3DMatch", "complement"), ("3DMatch", "random")]


def test_a_row_without_its_config_is_reported_with_a_note(eval_runs, tmp_path):
    a, _ = eval_runs
    bare = shutil.copytree(a, tmp_path / "bare")
    shutil.rmtree(bare / "config")
    report = build_report(find_runs([bare]), [str(bare)])
    assert [row.method for row in report.rows] == ["fpfh", "fpfh"]
    assert any(note.startswith(f"{bare}: no config for fpfh on 3DMatch") for note in report.notes)


def test_nothing_reportable_and_bad_files_are_clear_errors(tmp_path):
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    with pytest.raises(ValueError, match=f"{tmp_path / 'empty'}: nothing to report below it"):
        find_runs([tmp_path / "empty"])
    with pytest.raises(FileNotFoundError, match="missing: no such folder"):
        find_runs([tmp_path / "missing"])
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "summary.json").write_text('{"rows": [{"method": "x"}]}')
    with pytest.raises(ValueError, match=r"bad/summary.json: expected \{\"rows\""):
        find_runs([tmp_path / "bad"])
    with pytest.raises(ValueError, match="must end in .md"):
        write_report([tmp_path / "bad"], tmp_path / "REPORT.txt")
