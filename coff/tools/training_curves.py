"""The training curves of ``coff train`` runs, side by side: windowed means of the logged step values.

    python -m coff.tools.training_curves RUN [RUN ...] [--window 50] [--keys loss,coarse,feat_spread,pir]

RUN is a run folder (its ``logs/version_*/metrics.csv``, the CSV logger's file). For each run, one
row per window of ``--window`` steps: the mean of every ``train/<key>_step`` value logged in it
(``feat_spread``: the collapse diagnostic of docs/results.md 3.1; ``pir``: the share of the coarse
matches that are right). Meant for the experiment tables of docs/results.md.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path


def read_curves(run: str | Path, keys: list[str]) -> dict[int, dict[str, float]]:
    """step -> {key: value} of the ``train/<key>_step`` columns of the run's CSV log(s)."""
    logs = sorted(Path(run).glob("logs/version_*/metrics.csv"))
    if not logs:
        raise FileNotFoundError(f"{run}: no logs/version_*/metrics.csv (is it a coff train run folder?)")
    curves: dict[int, dict[str, float]] = {}
    for log in logs:  # a resumed run logs into a new version folder
        with open(log, newline="") as f:
            for row in csv.DictReader(f):
                values = {key: float(row[f"train/{key}_step"]) for key in keys if row.get(f"train/{key}_step")}
                if values:
                    curves.setdefault(int(row["step"]), {}).update(values)
    return curves


def windowed(curves: dict[int, dict[str, float]], keys: list[str], window: int) -> list[tuple[int, int, dict[str, float]]]:
    """(first step, last step, {key: mean}) per window of ``window`` steps."""
    by_window: dict[int, list[int]] = {}
    for step in sorted(curves):
        by_window.setdefault(step // window, []).append(step)
    rows = []
    for index, steps in sorted(by_window.items()):
        means = {}
        for key in keys:
            values = [curves[s][key] for s in steps if key in curves[s]]
            means[key] = sum(values) / len(values) if values else math.nan
        rows.append((index * window, (index + 1) * window - 1, means))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m coff.tools.training_curves", description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", metavar="RUN")
    parser.add_argument("--window", type=int, default=50, help="steps per row (default 50)")
    parser.add_argument("--keys", default="loss,coarse,feat_spread,pir",
                        help="train/<key>_step columns (default loss,coarse,feat_spread,pir)")
    args = parser.parse_args(argv)
    if args.window < 1:
        parser.error(f"--window must be at least 1, got {args.window}")
    keys = [k for k in args.keys.split(",") if k]
    for run in args.runs:
        try:
            curves = read_curves(run, keys)
        except FileNotFoundError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"{run} ({len(curves)} logged steps)")
        print("| steps | " + " | ".join(keys) + " |")
        print("|---|" + "---|" * len(keys))
        for first, last, means in windowed(curves, keys, args.window):
            print(f"| {first}-{last} | " + " | ".join(f"{means[k]:.4f}" for k in keys) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
