"""One summary row per (method, benchmark) from a run's metric reports, and the table files
``summary.md`` / ``summary.json`` that collect the rows of every run written into a folder."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from coff.metrics.registration import MetricReport
from coff.utils.atomic import atomic_write_text

#: Which report gives the registration recall of a row, in order of preference (SPEC 12.2, 12.3, 11.6).
RR_METRICS = ("threedmatch_benchmark", "mean_distance_rr", "transform_rmse_rr")

#: (column, JSON key, scale, format) of the markdown table.
COLUMNS = (
    ("pairs", "num_pairs", 1, "{:.0f}"),
    ("FMR %", "feature_match_recall", 100, "{:.1f}"),
    ("IR %", "inlier_ratio", 100, "{:.1f}"),
    ("RR %", "registration_recall", 100, "{:.1f}"),
    ("RRE °", "rre", 1, "{:.3f}"),
    ("RTE m", "rte", 1, "{:.3f}"),
    ("PIR %", "pir", 100, "{:.1f}"),
)


def summary_row(method: str, benchmark: str, reports: Mapping[str, MetricReport], uses_ground_truth: bool) -> dict[str, Any]:
    """FMR / IR / PIR from ``fmr_ir``; RR and mean RRE / RTE from the first report of ``RR_METRICS``
    (3DMatch family: over the registered pairs). Fractions, not percent. ``rr_protocol`` names the
    report used; ``uses_ground_truth`` must be True for runs whose inference saw the GT (oracle_gt)."""
    row: dict[str, Any] = {"method": method, "benchmark": benchmark, "uses_ground_truth": bool(uses_ground_truth)}
    if "fmr_ir" in reports:
        summary = reports["fmr_ir"].summary
        row["num_pairs"] = summary["num_pairs"]
        for key in ("feature_match_recall", "inlier_ratio", "pir"):
            row[key] = summary.get(key, math.nan)
    protocol = next((name for name in RR_METRICS if name in reports), None)
    row["rr_protocol"] = protocol
    if protocol is not None:
        summary = reports[protocol].summary
        row.setdefault("num_pairs", summary["num_pairs"])
        row["registration_recall"] = summary["registration_recall"]
        row["rre"], row["rte"] = summary["mean_rre"], summary["mean_rte"]
    return row


def markdown_table(rows: Sequence[Mapping[str, Any]], extra_columns: Sequence[tuple[str, str, float, str]] = ()) -> str:
    """The rows as a markdown table (``-`` for values a row does not have); ``extra_columns``:
    more (column, key, scale, format) after the standard ones."""
    header = ["method", "benchmark", *(c[0] for c in COLUMNS), "RR protocol", "uses GT", *(c[0] for c in extra_columns)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        cells = [str(row["method"]), str(row["benchmark"]), *_number_cells(row, COLUMNS),
                 row.get("rr_protocol") or "-", "**yes**" if row["uses_ground_truth"] else "no",
                 *_number_cells(row, extra_columns)]
        lines.append("| " + " | ".join(cells) + " |")
    note = ("\nRows marked **uses GT** ran with the ground truth inside inference (CoFF `select=oracle_gt`, the "
            "official test path): they are not registrations that could run without it.\n"
            if any(r["uses_ground_truth"] for r in rows) else "")
    return "\n".join(lines) + "\n" + note


def _number_cells(row: Mapping[str, Any], columns: Sequence[tuple[str, str, float, str]]) -> list[str]:
    cells = []
    for _, key, scale, fmt in columns:
        value = row.get(key)
        cells.append("-" if value is None or (isinstance(value, float) and math.isnan(value)) else fmt.format(value * scale))
    return cells


def json_text(obj: Any) -> str:
    """Strict JSON (NaN and infinities as null; numpy scalars as numbers)."""

    def clean(value):
        if isinstance(value, Mapping):
            return {str(k): clean(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [clean(v) for v in value]
        if hasattr(value, "item") and not isinstance(value, (str, bytes)):
            value = value.item()
        if isinstance(value, float) and not math.isfinite(value):
            return None
        return value

    return json.dumps(clean(obj), indent=2, allow_nan=False) + "\n"


def write_summary(out_dir: str | Path, row: Mapping[str, Any]) -> tuple[Path, Path]:
    """Add ``row`` to ``out_dir/summary.json`` (replacing the row of the same method and benchmark)
    and rewrite ``out_dir/summary.md`` from all rows. Returns both paths."""
    out_dir = Path(out_dir)
    json_path, md_path = out_dir / "summary.json", out_dir / "summary.md"
    rows = json.loads(json_path.read_text())["rows"] if json_path.is_file() else []
    rows = [r for r in rows if (r["method"], r["benchmark"]) != (row["method"], row["benchmark"])] + [dict(row)]
    rows.sort(key=lambda r: (r["benchmark"], r["method"]))
    atomic_write_text(json_path, json_text({"rows": rows}))
    atomic_write_text(md_path, markdown_table(rows))
    return md_path, json_path
