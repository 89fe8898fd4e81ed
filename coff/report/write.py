"""The report's files: ``REPORT.md`` (a table per benchmark, the methods, the training runs, the
figures, notes), ``REPORT.csv`` (a line per evaluated method and benchmark), ``REPORT_training.csv``
(a line per training run, when there are any), ``REPORT.json`` (all of it) and the figures in
``REPORT_figures/``. The CSV and JSON numbers are the runs' ``summary.json`` values as they are
(fractions, degrees, metres); the markdown shows them as ``summary.md`` does (percent)."""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from coff.metrics.summary import json_text, markdown_table
from coff.report.build import Report, TrainingRow, build_report
from coff.report.figures import write_figures
from coff.report.runs import TRAINING_KEYS, find_runs
from coff.utils.atomic import atomic_write_text

#: Columns the report adds to ``coff.metrics.summary.markdown_table``'s.
EXTRA_COLUMNS = (("s/pair", "seconds_per_pair", 1, "{:.2f}"), ("wall s", "wall_seconds", 1, "{:.0f}"))
SETTING_PREFIX = "config."  # the CSV column of a differing config key


def write_report(folders: Sequence[str | Path], out: str | Path, window: int = 50) -> list[Path]:
    """Report every run below ``folders`` into ``out`` (``.md``) and the files beside it (see the
    module docstring); ``window``: the steps a training run's last values and curves average over.
    Returns the paths written."""
    out = Path(out)
    if out.suffix != ".md":
        raise ValueError(f"--out {out}: the report must end in .md (its .csv and .json are written beside it)")
    if window < 1:
        raise ValueError(f"--window must be at least 1, got {window}")
    report = build_report(find_runs(folders), [str(f) for f in folders], window)
    figures = write_figures(report, out.with_name(out.stem + "_figures"))  # first: the report links them
    links = {title: os.path.relpath(path, out.parent) for title, path in figures.items()}
    evaluated = evaluated_records(report)
    training = [training_record(row, report.window) for row in report.training]
    files = {out: markdown_text(report, links), out.with_suffix(".csv"): csv_text(evaluated),
             out.with_suffix(".json"): json_text({"folders": report.folders, "evaluated": evaluated,
                                                  "training": training, "figures": links, "notes": report.notes})}
    if training:
        files[out.with_name(out.stem + "_training.csv")] = csv_text(training)
    written = list(figures.values())
    for path, text in files.items():
        atomic_write_text(path, text)
        written.append(path)
    return written


def evaluated_records(report: Report) -> list[dict[str, Any]]:
    """A record per evaluated row: ``ReportRow.fields`` and its differing settings (``settings`` in
    the JSON; a ``config.<key>`` column each in the CSV, where ``settings`` is left out)."""
    return [{**row.fields(), "settings": row.settings} for row in report.rows]


def training_record(row: TrainingRow, window: int) -> dict[str, Any]:
    """A record per training run: ``last_<key>``, the mean of the last ``window`` logged steps."""
    return {"run": row.run, "run_dir": str(row.source.run_dir), "last_step": row.last_step,
            "finished": row.source.finished, "wall_seconds": row.source.wall_seconds, "window": window,
            **{f"last_{key}": row.last_values[key] for key in TRAINING_KEYS}, "settings": row.settings}


def csv_text(records: Sequence[Mapping[str, Any]]) -> str:
    """``records`` as CSV (empty cells for None); a record's ``settings`` become ``config.<key>`` columns."""
    flat = [{**{k: v for k, v in r.items() if k != "settings"}, **_setting_columns(r.get("settings") or {})}
            for r in records]
    columns = list(dict.fromkeys(key for record in flat for key in record))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, columns, lineterminator="\n")
    writer.writeheader()
    for record in flat:
        writer.writerow({key: "" if value is None or (isinstance(value, float) and math.isnan(value)) else value
                         for key, value in record.items()})
    return buffer.getvalue()


def _setting_columns(settings: Mapping[str, str]) -> dict[str, str]:
    return {SETTING_PREFIX + key: value for key, value in settings.items()}


def markdown_text(report: Report, figures: Mapping[str, str]) -> str:
    """``REPORT.md``: ``figures`` are {title: path relative to the report}."""
    parts = [f"# Registration report\n\nRuns found below {', '.join(f'`{f}`' for f in report.folders)}.\n"]
    records = [row.fields() for row in report.rows]
    for benchmark in report.benchmarks:
        parts.append(f"## {benchmark}\n\n" + markdown_table([r for r in records if r["benchmark"] == benchmark],
                                                           EXTRA_COLUMNS))
    if report.rows:
        methods = list(dict.fromkeys(r["method"] for r in records))
        parts.append("## Methods\n\n" + _table(("method", "model", "select", "checkpoint", "run folders"), [
            [method, *(_text(next(r[key] for r in records if r["method"] == method))
                       for key in ("model", "select", "checkpoint")),
             ", ".join(f"`{run}`" for run in dict.fromkeys(r["run"] for r in records if r["method"] == method))]
            for method in methods]))
    if report.training:
        parts.append(f"## Training runs\n\nThe mean of each logged value over the last {report.window} steps; "
                     f"settings: the config keys that differ between the training runs.\n\n" + _table(
                         ("run", "last step", "finished", "wall time", *TRAINING_KEYS, "settings"),
                         [[row.run, _text(row.last_step), "yes" if row.source.finished else "no",
                           _duration(row.source.wall_seconds),
                           *(f"{row.last_values[key]:.4f}" for key in TRAINING_KEYS),
                           ", ".join(f"{k}={v}" for k, v in row.settings.items()) or "-"] for row in report.training]))
    if figures:
        parts.append("## Figures\n\n" + "\n\n".join(f"![{title}]({path})" for title, path in figures.items()) + "\n")
    if report.notes:
        parts.append("## Notes\n\n" + "".join(f"- {note}\n" for note in report.notes))
    return "\n".join(parts)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join([*lines, *("| " + " | ".join(row) + " |" for row in rows)]) + "\n"


def _text(value: Any) -> str:
    return "-" if value is None else str(value)


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    minutes, secs = divmod(round(seconds), 60)
    return f"{minutes // 60}:{minutes % 60:02d}:{secs:02d}"
