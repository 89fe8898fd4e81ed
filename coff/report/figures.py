"""The report's figures (PNG, matplotlib, saved by ``coff.plotting.save_figure``):

* ``rr_figure``: RR per method and benchmark, a bar per method in each benchmark's group (bars of
  runs that use the ground truth in inference hatched);
* the RRE / RTE ECDF of every method of a benchmark on one axis (``coff.plotting.ecdf_figure``);
* ``training_figure``: loss, feature spread and PIR of the training runs against the step (windowed means).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from coff.plotting import Run, ecdf_figure, plt, save_figure  # plt with its Agg backend
from coff.report.build import Report, ReportRow, TrainingRow
from coff.tools.training_curves import windowed

CURVE_KEYS = ("loss", "feat_spread", "pir")  # pir: share of the coarse matches that are right (issue 12)


def rr_figure(rows: Sequence[ReportRow]) -> Figure:
    """RR (%) of each row: a group of horizontal bars per benchmark (long names read across), a bar
    per method, its value beside it; the legend below."""
    benchmarks = list(dict.fromkeys(row.benchmark for row in rows))
    methods = list(dict.fromkeys(row.method for row in rows))
    height = 1.0 + 0.3 * len(benchmarks) * len(methods) + 0.2 * len(benchmarks)
    fig, ax = plt.subplots(figsize=(9, height + _LEGEND_LINE_IN * (len(methods) + 1)))
    thickness = 0.8 / len(methods)
    for index, method in enumerate(methods):
        own = [row for row in rows if row.method == method and _finite(row.source.summary.get("registration_recall"))]
        uses_gt = any(row.source.summary.get("uses_ground_truth") for row in own)
        bars = ax.barh([benchmarks.index(row.benchmark) + (index - (len(methods) - 1) / 2) * thickness for row in own],
                       [100 * row.source.summary["registration_recall"] for row in own], thickness,
                       hatch="//" if uses_gt else None, label=method + (" (uses GT)" if uses_gt else ""))
        ax.bar_label(bars, fmt="%.1f", fontsize=7, padding=2)
    ax.set_yticks(range(len(benchmarks)), benchmarks, fontsize=8)
    ax.invert_yaxis()  # the first benchmark on top, as in the tables
    ax.set(xlabel="RR (%)", xlim=(0, 105), title="registration recall")
    ax.grid(axis="x", alpha=0.3)
    _legend_below(fig, ax, len(methods))
    return fig


def training_figure(rows: Sequence[TrainingRow], window: int) -> Figure:
    """``CURVE_KEYS`` of each training run: the mean of each ``window`` steps, at the mean of the steps
    logged in it (a short run's only point sits at its steps, with a marker to be seen)."""
    fig, axes = plt.subplots(1, len(CURVE_KEYS), figsize=(5 * len(CURVE_KEYS), 3.5 + _LEGEND_LINE_IN * (len(rows) + 1)))
    for row in rows:
        curves = row.source.curves
        for ax, key in zip(axes, CURVE_KEYS):
            points = []
            for first, last, means in windowed(curves, [key], window):
                steps = [step for step in curves if first <= step <= last and key in curves[step]]
                if steps:
                    points.append((sum(steps) / len(steps), means[key]))
            ax.plot(*(np.array(points).T if points else ([], [])), marker="o", markersize=2, label=row.run)
    for ax, key in zip(axes, CURVE_KEYS):
        ax.set(xlabel="step", ylabel=f"train/{key} (mean of {window} steps)")
        ax.grid(alpha=0.3)
    _legend_below(fig, axes[0], len(rows))
    return fig


_LEGEND_LINE_IN = 0.22  # inches per legend entry


def _legend_below(fig: Figure, ax, entries: int) -> None:
    """The legend of ``ax`` under the axes, one entry a line (labels can be long), with room kept for it."""
    if entries:
        fig.legend(*ax.get_legend_handles_labels(), fontsize=8, loc="lower center", ncol=1, frameon=False)
    fig.tight_layout(rect=(0, _LEGEND_LINE_IN * (entries + 0.5) / fig.get_figheight(), 1, 1))


def write_figures(report: Report, folder: Path) -> dict[str, Path]:
    """The figures of ``report`` in ``folder``: {title: path}. ``rr.png`` and ``ecdf_<benchmark>.png``
    when there are evaluated rows (an ECDF for the benchmarks whose rows have per-pair records),
    ``training.png`` when there are training runs with logged steps."""
    written = {}
    if report.rows:
        written["registration recall per method and benchmark"] = save_figure(rr_figure(report.rows), folder / "rr.png")
    for benchmark in report.benchmarks:
        runs = [Run(row.method, row.benchmark, row.source.run_dir, row.source.metrics,
                    row.source.summary.get("rr_protocol"))
                for row in report.rows if row.benchmark == benchmark and row.source.metrics is not None]
        if runs:
            path = folder / f"ecdf_{_file_name(benchmark)}.png"
            written[f"RRE / RTE ECDF, {benchmark}"] = save_figure(ecdf_figure(runs), path)
    logged = [row for row in report.training if row.source.curves]
    if logged:
        written["training curves"] = save_figure(training_figure(logged, report.window), folder / "training.png")
    return written


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def _file_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.-]+", "-", text).strip("-") or "_"
