"""Evaluation metrics (registry kind ``metric``, SPEC 12): ``fmr_ir``, ``threedmatch_benchmark``,
``mean_distance_rr``, ``transform_rmse_rr``, and the summary table of a run."""

from coff.metrics.registration import (
    FeatureMatchingMetric,
    MeanDistanceRegistration,
    MetricReport,
    PairRecord,
    ThreeDMatchRegistration,
    TransformRMSERegistration,
    coarse_precision,
    correspondence_residuals,
    inlier_ratio,
    mat2quat,
    mean_point_distance,
    registration_errors,
    scene_average,
    top_correspondences,
    transform_error,
)
from coff.metrics.summary import json_text, markdown_table, summary_row, write_summary

__all__ = ["FeatureMatchingMetric", "MeanDistanceRegistration", "MetricReport", "PairRecord", "ThreeDMatchRegistration",
           "TransformRMSERegistration", "coarse_precision", "correspondence_residuals", "inlier_ratio", "json_text",
           "markdown_table", "mat2quat", "mean_point_distance", "registration_errors", "scene_average", "summary_row",
           "top_correspondences", "transform_error", "write_summary"]
