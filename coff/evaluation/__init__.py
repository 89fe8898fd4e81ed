"""Running a model over a dataset plugin and scoring it the official way (SPEC 11-12)."""

from coff.evaluation.evaluate import (
    EvaluationReport,
    default_metrics,
    evaluate,
    features_dir,
    model_uses_ground_truth,
    pair_path,
    read_record,
    read_records,
    write_estimates,
)

__all__ = ["EvaluationReport", "default_metrics", "evaluate", "features_dir", "model_uses_ground_truth", "pair_path",
           "read_record", "read_records", "write_estimates"]
