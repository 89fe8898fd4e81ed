"""The report's rows from the runs found: each evaluated (method, benchmark) labelled by what tells
it apart from the others, grouped as the paper's tables are (by benchmark, then method), and each
training run with its last logged values."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from coff.report.runs import TRAINING_KEYS, EvaluatedBenchmark, FoundRuns, TrainingRun
from coff.report.settings import differing_settings, label, short_values
from coff.tools.training_curves import windowed

DATASET_PREFIX = "dataset."
# what a dataset loads for the model at hand (geometry-only models skip the images), not which pairs it scores
DATASET_LOADING = ("pixel_features", "views")
TIME_NOTE = ("s/pair: the mean compute time per pair (data preparation + model) that each pair's npz records; "
             "wall: the wall time of the coff eval call that ran every pair of the row itself, from its start to its "
             "last pair (not model loading; '-' for a resumed or shared run, a subset scored from another run's "
             "pairs, or a run from before it was recorded). Training wall time: from the first to the last line of "
             "the run's app.log.")


@dataclass(frozen=True)
class ReportRow:
    """One evaluated (method, benchmark). ``benchmark``: its name, with the dataset settings that
    tell it from another run's benchmark of that name (``3DMatch [root=RK]``); ``method``: the
    summary's method with the settings that tell it from the other runs (``settings``)."""

    benchmark: str
    method: str
    settings: dict[str, str]
    source: EvaluatedBenchmark

    def fields(self) -> dict[str, Any]:
        """The row as flat fields (the summary's numbers as ``summary.json`` has them: fractions, degrees,
        metres), for the CSV and JSON files."""
        summary, config, seconds = self.source.summary, self.source.config or {}, self.source.pair_seconds

        def setting(key):
            return None if config.get(key, "null") == "null" else config[key]

        return {
            "benchmark": self.benchmark, "method": self.method, "run": str(self.source.run_dir),
            "model": setting("model.name"), "select": setting("model.select"), "checkpoint": setting("checkpoint"),
            **{key: summary.get(key) for key in ("num_pairs", "feature_match_recall", "inlier_ratio",
                                                 "registration_recall", "rre", "rte", "pir", "rr_protocol")},
            "uses_ground_truth": bool(summary.get("uses_ground_truth")),
            "seconds_per_pair": sum(seconds) / len(seconds) if seconds else None,
            "seconds_total": sum(seconds) if seconds else None,
            "wall_seconds": self.source.wall_seconds,
        }


@dataclass(frozen=True)
class TrainingRow:
    """One training run: ``run`` (its folder's shortest distinct name), the config ``settings`` that
    tell it from the other training runs, its last logged step and the mean of each of
    ``TRAINING_KEYS`` over the last window of steps (NaN where not logged)."""

    run: str
    settings: dict[str, str]
    last_step: int | None
    last_values: dict[str, float]
    source: TrainingRun


@dataclass(frozen=True)
class Report:
    folders: list[str]
    rows: list[ReportRow]
    training: list[TrainingRow]
    window: int
    notes: list[str]

    @property
    def benchmarks(self) -> list[str]:
        """The benchmarks in the order their tables come."""
        return list(dict.fromkeys(row.benchmark for row in self.rows))


def build_report(found: FoundRuns, folders: Sequence[str], window: int = 50) -> Report:
    """The report of ``found`` (``find_runs(folders)``); ``window``: the steps a training run's last
    values are averaged over."""
    notes = [TIME_NOTE] if found.evaluated else []
    rows = _evaluated_rows(found.evaluated, notes)
    order = {name: index for index, name in enumerate(dict.fromkeys(row.benchmark for row in rows))}
    rows.sort(key=lambda row: order[row.benchmark])  # stable: methods stay in the order they were found
    return Report(list(folders), rows, _training_rows(found.training, window, notes), window, notes)


def _evaluated_rows(evaluated: list[EvaluatedBenchmark], notes: list[str]) -> list[ReportRow]:
    configured = [e for e in evaluated if e.config is not None]
    # a label shows the settings that tell a method apart from the runs of the same name (a sweep's
    # jobs); methods named apart already (a table's rows) keep their names
    method_settings: dict[int, dict[str, str]] = {}
    for name in dict.fromkeys(e.method for e in configured):
        group = [e for e in configured if e.method == name]
        method_settings.update(zip(map(id, group), differing_settings(
            [{k: v for k, v in e.config.items() if not k.startswith(DATASET_PREFIX)} for e in group])))
    benchmark_settings: dict[int, dict[str, str]] = {}
    for name in dict.fromkeys(e.benchmark for e in configured):
        group = [e for e in configured if e.benchmark == name]
        set_by_rows = set().union(*(row_keys(e.config) for e in group))  # a table's rows own these, in every run
        dataset_configs = [{k[len(DATASET_PREFIX):]: v for k, v in e.config.items()
                            if k.startswith(DATASET_PREFIX) and k[len(DATASET_PREFIX):] not in ("benchmark", *DATASET_LOADING)
                            and k not in set_by_rows}
                           for e in group]
        benchmark_settings.update(zip(map(id, group), differing_settings(dataset_configs)))
    for e in evaluated:
        if e.config is None:
            notes.append(f"{e.run_dir}: no config for {e.method} on {e.benchmark} (config/{e.benchmark}.yaml of "
                         f"this method, config.yaml or .hydra/config.yaml): its label shows no settings")
    rows = [ReportRow(label(e.benchmark, benchmark_settings.get(id(e), {})),
                      label(e.method, method_settings.get(id(e), {})), method_settings.get(id(e), {}), e)
            for e in evaluated]
    # one method on one benchmark from two folders with the same config: its folder joins the label on
    # all the method's rows (a method keeps one label across the benchmarks)
    folders = short_values([str(row.source.run_dir) for row in rows])
    cells = [(row.benchmark, row.method) for row in rows]
    colliding = {row.method for row in rows if cells.count((row.benchmark, row.method)) > 1}
    return [ReportRow(row.benchmark, f"{row.method} @{folder}", row.settings, row.source)
            if row.method in colliding else row for row, folder in zip(rows, folders)]


def row_keys(config: Mapping[str, str]) -> set[str]:
    """The keys a table row sets (``row`` and its ``rows.<row>`` overrides in a job's written config):
    they belong to the row's method, so a row's own ``dataset.root`` (Table F: each selector's
    features; the redkitchen table's FPFH row on other fragments) does not make its benchmark another one."""
    row = config.get("row", "null")
    overrides = config.get(f"rows.{row}") if row != "null" else None
    if overrides is None:
        return set()
    return {override.split("=", 1)[0].lstrip("+~") for override in json.loads(overrides) if "=" in override}


def _training_rows(training: list[TrainingRun], window: int, notes: list[str]) -> list[TrainingRow]:
    configured = [run for run in training if run.config is not None]
    settings = dict(zip(map(id, configured), differing_settings([run.config for run in configured])))
    names = short_values([str(run.run_dir) for run in training])
    rows = []
    for name, run in zip(names, training):
        if run.config is None:
            notes.append(f"{run.run_dir}: no config.yaml or .hydra/config.yaml: its settings are not compared")
        last = windowed(run.curves, list(TRAINING_KEYS), window)[-1][2] if run.curves else \
            {key: math.nan for key in TRAINING_KEYS}
        rows.append(TrainingRow(name, settings.get(id(run), {}), max(run.curves) if run.curves else None, last, run))
    return rows
