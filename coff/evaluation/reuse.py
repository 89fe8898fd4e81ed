"""Scores of some pairs from the per-pair results of a run that already covers them, without running
anything: ``coff eval ... dataset.subset.planar_min=0.7 reuse=RUN_DIR`` scores the planar pairs
from ``RUN_DIR/features/<benchmark>/`` (the dataset's benchmark: the run of the full set) and
writes their est.log, ``metrics/<name>.json`` (which records the run) and summary row into ``out``
as benchmark ``<name>`` (default ``<benchmark>_<subset label>``). ``out`` may be ``RUN_DIR`` itself:
its summary then gains the subset's row. The per-pair files stay where they are (no copies, no links).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from coff.evaluation.evaluate import (
    EvaluationReport,
    build_metric,
    dataset_benchmark,
    default_benchmark,
    default_metrics,
    features_dir,
    pair_keys,
    pair_path,
    read_record,
    score_records,
)


def _one(values: set, what: str, folder: Path, hint: str):
    if len(values) != 1:
        raise ValueError(f"{folder}: the selected pairs were written with different {what} {sorted(values)}; {hint}")
    return next(iter(values))


def score_from_run(run_dir: str | Path, dataset, out_dir: str | Path, *, benchmark: str | None = None,
                   method: str | None = None, metrics: Sequence[Mapping[str, Any] | str] | None = None,
                   limit: int | None = None, source: str | None = None) -> EvaluationReport:
    """Score the pairs of ``dataset`` (the first ``limit``) from the npz files of the run in
    ``run_dir`` (module docstring). ``benchmark``: the name of the outputs (default
    ``default_benchmark(dataset)``); ``method``: the summary row's label (default: the run's);
    ``metrics``: as for ``evaluate``; ``source``: the benchmark name the run wrote them under (default
    the dataset's own). Fails before writing anything when a pair has no result there."""
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    source = source or dataset_benchmark(dataset)
    folder = features_dir(run_dir, source)
    if not folder.is_dir():
        found = sorted(p.name for p in (run_dir / "features").glob("*") if p.is_dir())
        raise FileNotFoundError(f"reuse={run_dir}: no per-pair results of benchmark {source} ({folder} not found; "
                                f"it holds: {', '.join(found) or 'none'})")
    benchmark = str(benchmark or default_benchmark(dataset))
    if features_dir(out_dir, benchmark).resolve() == folder.resolve():
        raise ValueError(f"reuse={run_dir} with out={out_dir}: the scores of benchmark {benchmark} would replace the "
                         f"run's own; choose a subset (dataset.subset.*) or another name (benchmark=...)")
    plugins = [build_metric(c, dataset) for c in (default_metrics(dataset) if metrics is None else metrics)]
    count = len(dataset) if limit is None else min(int(limit), len(dataset))
    paths = [pair_path(run_dir, source, *key) for _, key, _ in pair_keys(dataset, count)]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"reuse={run_dir}: {len(missing)} of the {len(paths)} selected pairs have no result "
                                f"there, e.g. {missing[0]}; run them first (coff eval ... out={run_dir})")
    records = [read_record(p) for p in paths]
    uses_gt = _one({bool(r.data["uses_ground_truth"]) for r in records}, "uses_ground_truth", folder,
                   "score them separately")
    if method is None:
        method = _one({str(r.data["method"]) for r in records}, "methods", folder, "name the row with method=...")
    reports, row = score_records(records, dataset, out_dir, benchmark, method, uses_gt, plugins,
                                 provenance={"from_run": str(run_dir), "from_benchmark": source})
    return EvaluationReport(out_dir, benchmark, method, uses_gt, len(records), 0, len(records), reports, row)
