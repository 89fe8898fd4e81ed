"""``coff report``: the runs of ``coff eval`` and ``coff train`` below some folders, side by side, as
the paper's tables are (a table per benchmark, a row per method) and the figures methods are
compared by (RR bars, RRE / RTE ECDF, training curves). ``runs`` finds and reads the runs,
``settings`` tells them apart by their configs, ``build`` makes the rows, ``figures`` and ``write``
the files."""

from coff.report.build import Report, ReportRow, TrainingRow, build_report
from coff.report.runs import EvaluatedBenchmark, FoundRuns, TrainingRun, find_runs
from coff.report.write import write_report

__all__ = ["EvaluatedBenchmark", "FoundRuns", "Report", "ReportRow", "TrainingRow", "TrainingRun", "build_report",
           "find_runs", "write_report"]
