"""``coff report``: the evaluated and training runs below some folders, side by side::

    coff report RUN_OR_SWEEP_DIR... --out REPORT.md [--window 50]

Writes REPORT.md (a table per benchmark, a row per method), REPORT.csv, REPORT.json,
REPORT_training.csv (with training runs) and the figures in REPORT_figures/ (see ``coff.report``).
"""

from __future__ import annotations

import argparse

from coff.cli.arguments import positive_int


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``report`` subcommand to ``subparsers`` (from ``add_subparsers``)."""
    p = subparsers.add_parser(
        "report", help="tables and figures of the coff eval / coff train runs below some folders",
        description="Find every coff eval folder (summary.json) and coff train folder (logs/version_*/metrics.csv) "
                    "below the folders (Hydra sweeps included) and write OUT (.md: a table per benchmark, a row per "
                    "method, labelled by the config keys that differ between the runs), OUT's .csv and .json beside "
                    "it, and the figures (RR per method and benchmark, RRE / RTE ECDF, training curves of loss and "
                    "feature spread) in OUT_figures/.")
    p.add_argument("folders", nargs="+", metavar="RUN_OR_SWEEP_DIR")
    p.add_argument("--out", required=True, metavar="REPORT.md", help="the report (its .csv and .json go beside it)")
    p.add_argument("--window", type=positive_int, default=50,
                   help="training steps averaged per curve point and for the last values (default: %(default)s)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from coff.cli.main import check_writable
    from coff.report import write_report

    check_writable(args.out, "--out")
    for path in write_report(args.folders, args.out, args.window):
        print(f"wrote {path}")
    return 0
