"""Registration metrics of the official evaluation scripts (SPEC 12), per pair and aggregated the
official way: within each scene first, then the unweighted mean over scenes.

Metric plugins (registry kind ``metric``) take the per-pair records of a run (``PairRecord``: the
fields of ``features/<benchmark>/<scene>/<ref>_<src>.npz``, SPEC 11.4) and return a ``MetricReport``:

* ``fmr_ir``: inlier ratio, feature-match recall and correspondence overlap on the top-5000
  correspondences, coarse precision PIR / PMR (all pairs; SPEC 12.1);
* ``threedmatch_benchmark``: registration recall from ``gt.log`` / ``gt.info`` with the information-
  matrix error on the non-consecutive pairs, RRE / RTE over the registered ones (SPEC 12.2);
* ``mean_distance_rr``: IndoorLRS / ScanNet++ recall, mean point distance <= 0.2 m over the first id's
  fragment, all pairs (SPEC 12.3);
* ``transform_rmse_rr``: the per-pair online evaluator (SPEC 11.6) against each pair's own ground
  truth, for datasets without benchmark files, and the all-pairs RRE / RTE for plots.

Deviations from the scripts, only where they would give NaN or pair the wrong poses: an empty
correspondence set has IR 0 (as OFF's online evaluator; the script's mean over nothing is NaN); a
scene where a metric has no pair to average is left out of that metric's mean over scenes (the
script's mean would be NaN); ``mean_distance_rr`` matches est/gt poses by pair ids (the IndoorLRS
script pairs them by position, which is the same when every gt.log pair was evaluated). Transforms
are compared in float64 (OFF reads gt.log / gt.info as float32).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from coff.data.benchmark import BenchmarkFileError, LogEntry, read_gt_info, read_gt_log
from coff.registry import register

NUM_CORRESPONDENCES = 5000
ACCEPTANCE_RADIUS = 0.1
INLIER_RATIO_THRESHOLD = 0.05
RMSE_THRESHOLD = 0.2
PMR_THRESHOLDS = (0.1, 0.3, 0.5)


# ------------------------------------------------------------------------------------------ records
@dataclass
class PairRecord:
    """One evaluated pair: its scene and fragment ids and the arrays of its per-pair npz."""

    scene: str
    ref_id: int | str
    src_id: int | str
    data: Mapping[str, np.ndarray]

    def has(self, *keys: str) -> bool:
        return all(k in self.data for k in keys)

    def array(self, key: str) -> np.ndarray:
        if key not in self.data:
            raise KeyError(f"{self.scene} {self.ref_id}_{self.src_id}: the pair's record has no '{key}' "
                           f"(has {sorted(self.data)})")
        return np.asarray(self.data[key])


@dataclass
class MetricReport:
    """``pairs``: one dict per pair the metric counts (``scene``, ``ref``, ``src`` + values);
    ``scenes``: per-scene values; ``summary``: the mean over scenes (+ pair counts)."""

    name: str
    pairs: list[dict[str, Any]] = field(default_factory=list)
    scenes: dict[str, dict[str, float]] = field(default_factory=dict)
    summary: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "summary": self.summary, "scenes": self.scenes, "pairs": self.pairs}


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values)) if len(values) else math.nan


def _median(values: Sequence[float]) -> float:
    return float(np.median(values)) if len(values) else math.nan


def scene_average(scenes: Mapping[str, Mapping[str, float]]) -> dict[str, float]:
    """Unweighted mean over scenes of every per-scene value; a scene whose value is NaN (nothing to
    average there) is left out of that value's mean."""
    keys = dict.fromkeys(k for values in scenes.values() for k in values)
    out = {}
    for key in keys:
        values = [v[key] for v in scenes.values() if key in v and not math.isnan(v[key])]
        out[key] = _mean(values)
    return out


def by_scene(records: Iterable[PairRecord]) -> dict[str, list[PairRecord]]:
    """Records grouped by scene, scenes sorted by name (the scripts glob the scene folders sorted)."""
    groups: dict[str, list[PairRecord]] = {}
    for record in records:
        groups.setdefault(record.scene, []).append(record)
    return {scene: groups[scene] for scene in sorted(groups)}


def _pair_dict(record: PairRecord, **values) -> dict[str, Any]:
    return {"scene": record.scene, "ref": record.ref_id, "src": record.src_id, **values}


# ------------------------------------------------------------------------------------- per pair
def apply_transform(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    transform = np.asarray(transform, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]


def top_correspondences(ref_corr_points: np.ndarray, src_corr_points: np.ndarray, corr_scores: np.ndarray,
                        num: int | None = NUM_CORRESPONDENCES) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``num`` correspondences with the highest scores when there are more (SPEC 12.1, 17.20);
    ``np.argsort(-scores)`` as the scripts (ties at the cut: numpy's default sort)."""
    if num is None or corr_scores.shape[0] <= num:
        return ref_corr_points, src_corr_points, corr_scores
    keep = np.argsort(-corr_scores)[:num]
    return ref_corr_points[keep], src_corr_points[keep], corr_scores[keep]


def correspondence_residuals(ref_corr_points: np.ndarray, src_corr_points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """``|x - (R y + t)|`` per correspondence under the ground truth ``transform`` (src -> ref)."""
    return np.linalg.norm(np.asarray(ref_corr_points, dtype=np.float64) - apply_transform(src_corr_points, transform), axis=1)


def inlier_ratio(residuals: np.ndarray, radius: float = ACCEPTANCE_RADIUS) -> float:
    """Fraction of residuals below ``radius`` (strict); 0 for no correspondences (see the module doc)."""
    return float(np.mean(residuals < radius)) if residuals.size else 0.0


def correspondence_overlap(ref_corr_points: np.ndarray, src_corr_points: np.ndarray, transform: np.ndarray,
                           radius: float = ACCEPTANCE_RADIUS) -> float:
    """The scripts' "f_OV": fraction of ref correspondence points with a GT-aligned src correspondence
    point closer than ``radius`` (0 for no correspondences)."""
    if ref_corr_points.shape[0] == 0:
        return 0.0
    distances, _ = cKDTree(apply_transform(src_corr_points, transform)).query(np.asarray(ref_corr_points, dtype=np.float64))
    return float(np.mean(distances < radius))


def coarse_precision(ref_node_corr_indices: np.ndarray, src_node_corr_indices: np.ndarray,
                     gt_node_corr_indices: np.ndarray, num_ref_nodes: int, num_src_nodes: int) -> float:
    """PIR: distinct predicted node pairs that are GT pairs (overlap > 0) / distinct predicted pairs;
    0 without predictions (``/ (n + 1e-12)`` as the scripts)."""
    gt = np.zeros((num_ref_nodes, num_src_nodes), dtype=bool)
    gt_node_corr_indices = np.asarray(gt_node_corr_indices, dtype=np.int64).reshape(-1, 2)
    gt[gt_node_corr_indices[:, 0], gt_node_corr_indices[:, 1]] = True
    pred = np.zeros_like(gt)
    pred[np.asarray(ref_node_corr_indices, dtype=np.int64), np.asarray(src_node_corr_indices, dtype=np.int64)] = True
    return float((gt & pred).sum() / (pred.sum() + 1e-12))


def rotation_error(gt_rotation: np.ndarray, est_rotation: np.ndarray) -> float:
    """RRE in degrees: ``arccos(clip((tr(R_est^T R_gt) - 1) / 2, -1, 1))``."""
    cos = 0.5 * (np.trace(np.asarray(est_rotation, dtype=np.float64).T @ np.asarray(gt_rotation, dtype=np.float64)) - 1.0)
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def translation_error(gt_translation: np.ndarray, est_translation: np.ndarray) -> float:
    """RTE in metres: ``|t_gt - t_est|``."""
    return float(np.linalg.norm(np.asarray(gt_translation, dtype=np.float64) - np.asarray(est_translation, dtype=np.float64)))


def registration_errors(gt_transform: np.ndarray, est_transform: np.ndarray) -> tuple[float, float]:
    return (rotation_error(gt_transform[:3, :3], est_transform[:3, :3]),
            translation_error(gt_transform[:3, 3], est_transform[:3, 3]))


def nearest_rigid(transform: np.ndarray) -> np.ndarray:
    """``transform`` with its 3x3 block replaced by the nearest rotation (SVD, det +1)."""
    u, _, vt = np.linalg.svd(np.asarray(transform, dtype=np.float64)[:3, :3])
    out = np.array(transform, dtype=np.float64)
    out[:3, :3] = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    return out


def mat2quat(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` of a 3x3 rotation, ``w >= 0``: the eigenvector of the largest
    eigenvalue of the symmetric 4x4 matrix of Bar-Itzhack's method, as ``nibabel.quaternions.mat2quat``
    (also the nearest rotation's quaternion for a slightly non-orthonormal matrix)."""
    qxx, qyx, qzx, qxy, qyy, qzy, qxz, qyz, qzz = np.asarray(rotation, dtype=np.float64).flat
    k = np.array([
        [qxx - qyy - qzz, 0.0, 0.0, 0.0],
        [qyx + qxy, qyy - qxx - qzz, 0.0, 0.0],
        [qzx + qxz, qzy + qyz, qzz - qxx - qyy, 0.0],
        [qyz - qzy, qzx - qxz, qxy - qyx, qxx + qyy + qzz],
    ]) / 3.0
    values, vectors = np.linalg.eigh(k)  # reads the lower triangle, as nibabel
    q = vectors[[3, 0, 1, 2], np.argmax(values)]
    return -q if q[0] < 0 else q


def transform_error(gt_transform: np.ndarray, information: np.ndarray, est_transform: np.ndarray) -> float:
    """3DMatch's squared-RMSE approximation (SPEC 12.2): ``dT = T_gt^-1 T_est``,
    ``er = [t_dT; q_dT(x, y, z)]`` (w >= 0), ``e = er^T Sigma er / Sigma[0, 0]``."""
    delta = np.linalg.inv(np.asarray(gt_transform, dtype=np.float64)) @ np.asarray(est_transform, dtype=np.float64)
    er = np.concatenate([delta[:3, 3], mat2quat(delta[:3, :3])[1:]])
    information = np.asarray(information, dtype=np.float64)
    return float(er @ information @ er / information[0, 0])


def mean_point_distance(points: np.ndarray, transform_a: np.ndarray, transform_b: np.ndarray) -> float:
    """``mean_p |A p - B p|`` (the scripts' "RMSE", a mean distance, SPEC 12.3)."""
    return float(np.linalg.norm(apply_transform(points, transform_a) - apply_transform(points, transform_b), axis=1).mean())


# ---------------------------------------------------------------------------------- benchmark files
class _BenchmarkFiles:
    """``<benchmark_dir>/<scene>/gt.log`` (+ ``gt.info``) of a benchmark, read once per scene."""

    def __init__(self, benchmark_dir: str | Path | None, with_info: bool):
        if benchmark_dir is None:
            raise ValueError("this metric needs benchmark_dir, the folder of <scene>/gt.log"
                             + (" and gt.info" if with_info else "") + " (coff.evaluation passes the dataset's)")
        self.benchmark_dir = Path(benchmark_dir)
        self.with_info = with_info
        self._cache: dict[str, tuple[list[LogEntry], list[LogEntry] | None]] = {}

    def scene(self, scene: str) -> tuple[list[LogEntry], list[LogEntry] | None]:
        if scene not in self._cache:
            folder = self.benchmark_dir / scene
            logs = read_gt_log(folder / "gt.log")
            infos = read_gt_info(folder / "gt.info") if self.with_info else None
            if infos is not None:
                if len(infos) != len(logs):
                    raise BenchmarkFileError(f"{folder}: gt.info has {len(infos)} pairs, gt.log {len(logs)}")
                for log, info in zip(logs, infos):
                    if (log.i, log.j) != (info.i, info.j):
                        raise BenchmarkFileError(f"{folder}: gt.info pair {info.i} {info.j} is not in the order of "
                                                 f"gt.log (expected {log.i} {log.j})")
            self._cache[scene] = (logs, infos)
        return self._cache[scene]


def _int_ids(record: PairRecord, metric: str) -> tuple[int, int]:
    try:
        return int(record.ref_id), int(record.src_id)
    except (TypeError, ValueError):
        raise ValueError(f"{metric}: pair {record.scene} {record.ref_id}/{record.src_id} has no integer fragment ids, "
                         f"so it cannot be looked up in the benchmark's gt.log") from None


# ------------------------------------------------------------------------------------------ plugins
def _recall_scene(pairs: list[dict]) -> dict[str, float]:
    """A scene's recall and the mean / median of its pairs' RMSE, RRE and RTE."""
    return {"registration_recall": _mean([float(p["registered"]) for p in pairs]),
            **{f"{stat}_{k}": fn([p[k] for p in pairs]) for k in ("rmse", "rre", "rte")
               for stat, fn in (("mean", _mean), ("median", _median))}}


def _with_recall_summary(report: MetricReport) -> MetricReport:
    """The scene average plus the pair counts, as every recall metric reports them."""
    report.summary = {**scene_average(report.scenes), "num_pairs": len(report.pairs),
                      "num_registered": sum(p["registered"] for p in report.pairs), "num_scenes": len(report.scenes)}
    return report


@register("metric", "fmr_ir")
class FeatureMatchingMetric:
    """IR / FMR / correspondence overlap on the top ``num_correspondences`` (null: all) under each
    pair's own ground truth (the pkl one, npz ``transform``), and, for pairs with superpoint fields,
    PIR and PMR>0 / >=0.1 / >=0.3 / >=0.5. Averaged over all pairs of a scene, then over scenes."""

    name = "fmr_ir"

    def __init__(self, num_correspondences: int | None = NUM_CORRESPONDENCES, acceptance_radius: float = ACCEPTANCE_RADIUS,
                 inlier_ratio_threshold: float = INLIER_RATIO_THRESHOLD):
        self.num_correspondences = num_correspondences
        self.acceptance_radius = acceptance_radius
        self.inlier_ratio_threshold = inlier_ratio_threshold

    def pair(self, record: PairRecord) -> dict[str, Any]:
        transform = record.array("transform")
        ref_c, src_c, _ = top_correspondences(record.array("ref_corr_points"), record.array("src_corr_points"),
                                              record.array("corr_scores"), self.num_correspondences)
        ir = inlier_ratio(correspondence_residuals(ref_c, src_c, transform), self.acceptance_radius)
        values: dict[str, Any] = {
            "inlier_ratio": ir,
            "feature_match_recall": float(ir >= self.inlier_ratio_threshold),  # >=, SPEC 17.19
            "corr_overlap": correspondence_overlap(ref_c, src_c, transform, self.acceptance_radius),
            "num_corr": int(ref_c.shape[0]),
            "overlap": float(record.data["overlap"]) if "overlap" in record.data else math.nan,
        }
        if record.has("ref_node_corr_indices", "src_node_corr_indices", "gt_node_corr_indices", "ref_points_c",
                      "src_points_c"):
            pir = coarse_precision(record.array("ref_node_corr_indices"), record.array("src_node_corr_indices"),
                                   record.array("gt_node_corr_indices"), record.array("ref_points_c").shape[0],
                                   record.array("src_points_c").shape[0])
            values["pir"] = pir
            values["pmr>0"] = float(pir > 0)
            values.update({f"pmr>={t:g}": float(pir >= t) for t in PMR_THRESHOLDS})
        return _pair_dict(record, **values)

    def __call__(self, records: Sequence[PairRecord]) -> MetricReport:
        report = MetricReport(self.name)
        for scene, group in by_scene(records).items():
            pairs = [self.pair(r) for r in group]
            report.pairs += pairs
            keys = dict.fromkeys(k for p in pairs for k in p if k not in ("scene", "ref", "src", "num_corr"))
            # PIR only over the pairs that have superpoints; overlap only where the dataset knows it
            report.scenes[scene] = {k: _mean([p[k] for p in pairs if k in p and not math.isnan(p[k])]) for k in keys}
        report.summary = {**scene_average(report.scenes), "num_pairs": len(report.pairs), "num_scenes": len(report.scenes)}
        return report


@register("metric", "threedmatch_benchmark")
class ThreeDMatchRegistration:
    """3DMatch / 3DLoMatch (+ planar) registration recall (SPEC 12.2): for the pairs of ``gt.log`` with
    ``j > i + 1`` (others are not counted), ``e < rmse_threshold**2`` (strict) with the information
    matrix of ``gt.info``; ``rre`` / ``rte`` against the ``gt.log`` pose for every counted pair, their
    per-scene mean / median over the registered pairs only. ``rmse`` = sqrt(e).

    ``orthonormalize_gt``: the 7-Scenes gt.log rotations are not orthonormal (det 0.9995-0.9999), which
    gives a perfect estimate an RRE of about 1 degree against them; OFF uses them as they are (False);
    True replaces each gt.log rotation by its nearest rotation (SVD) first."""

    name = "threedmatch_benchmark"

    def __init__(self, benchmark_dir: str, rmse_threshold: float = RMSE_THRESHOLD, orthonormalize_gt: bool = False):
        self.files = _BenchmarkFiles(benchmark_dir, with_info=True)
        self.rmse_threshold = rmse_threshold
        self.orthonormalize_gt = bool(orthonormalize_gt)

    def __call__(self, records: Sequence[PairRecord]) -> MetricReport:
        report = MetricReport(self.name)
        for scene, group in by_scene(records).items():
            logs, infos = self.files.scene(scene)
            index = {(e.i, e.j): k for k, e in enumerate(logs) if e.j > e.i + 1}
            pairs = []
            for record in group:
                key = _int_ids(record, self.name)
                if key not in index:
                    continue  # consecutive pairs and pairs outside gt.log do not count (SPEC 12.2)
                gt, info = logs[index[key]].matrix, infos[index[key]].matrix
                if self.orthonormalize_gt:
                    gt = nearest_rigid(gt)
                est = record.array("estimated_transform")
                error = transform_error(gt, info, est)
                rre, rte = registration_errors(gt, est)
                pairs.append(_pair_dict(record, error=error, rmse=math.sqrt(max(error, 0.0)),
                                        registered=bool(error < self.rmse_threshold**2), rre=rre, rte=rte))
            report.pairs += pairs
            registered = [p for p in pairs if p["registered"]]
            report.scenes[scene] = {
                "registration_recall": _mean([float(p["registered"]) for p in pairs]),
                "mean_rre": _mean([p["rre"] for p in registered]), "mean_rte": _mean([p["rte"] for p in registered]),
                "median_rre": _median([p["rre"] for p in registered]),
                "median_rte": _median([p["rte"] for p in registered]),
            }
        report.summary = {**scene_average(report.scenes), "num_pairs": len(report.pairs),
                          "num_registered": sum(p["registered"] for p in report.pairs), "num_scenes": len(report.scenes)}
        return report


@register("metric", "mean_distance_rr")
class MeanDistanceRegistration:
    """IndoorLRS / ScanNet++ registration recall (SPEC 12.3): every pair counts; ``rmse`` = mean
    distance between the first id's fragment points moved by the estimate and by the ``gt.log`` pose;
    registered iff ``rmse <= rmse_threshold``. ``ref_first``: the gt.log block ``i j`` has the ref
    first (IndoorLRS: the first id is the ref) or the src first (ScanNet++: the src); the first id's
    points are its fragment file (npz ``<side>_fragment``) when recorded, else the npz points.
    Per scene: RR, and mean / median rmse, RRE, RTE over all pairs."""

    name = "mean_distance_rr"

    def __init__(self, benchmark_dir: str, rmse_threshold: float = RMSE_THRESHOLD, ref_first: bool = True):
        if not isinstance(ref_first, bool):
            raise ValueError(f"mean_distance_rr: ref_first must be true (IndoorLRS) or false (ScanNet++), got {ref_first!r}")
        self.files = _BenchmarkFiles(benchmark_dir, with_info=False)
        self.rmse_threshold = rmse_threshold
        self.ref_first = ref_first

    def first_points(self, record: PairRecord) -> np.ndarray:
        from coff.data.io import read_points

        side = "ref" if self.ref_first else "src"
        fragment = record.data.get(f"{side}_fragment")
        if fragment is not None and str(fragment):
            return read_points(str(fragment))
        return record.array(f"{side}_points")

    def __call__(self, records: Sequence[PairRecord]) -> MetricReport:
        report = MetricReport(self.name)
        for scene, group in by_scene(records).items():
            logs, _ = self.files.scene(scene)
            poses = {(e.i, e.j): e.matrix for e in logs}
            pairs = []
            for record in group:
                ref, src = _int_ids(record, self.name)
                key = (ref, src) if self.ref_first else (src, ref)
                if key not in poses:
                    raise BenchmarkFileError(f"{self.files.benchmark_dir / scene / 'gt.log'}: no pair {key[0]} {key[1]} "
                                             f"(evaluated pair ref {ref}, src {src})")
                gt, est = poses[key], record.array("estimated_transform")
                rmse = mean_point_distance(self.first_points(record), est, gt)
                rre, rte = registration_errors(gt, est)
                pairs.append(_pair_dict(record, rmse=rmse, registered=bool(rmse <= self.rmse_threshold), rre=rre, rte=rte))
            report.pairs += pairs
            report.scenes[scene] = _recall_scene(pairs)
        return _with_recall_summary(report)


@register("metric", "transform_rmse_rr")
class TransformRMSERegistration:
    """Against each pair's own ground truth (npz ``transform``): RRE, RTE and the online evaluator's
    "RMSE" = ``mean_p |T_gt^-1 T_est p - p|`` over the src points (SPEC 11.6), registered iff
    ``rmse < rmse_threshold``; every pair counts. Per scene means / medians, then over scenes."""

    name = "transform_rmse_rr"

    def __init__(self, rmse_threshold: float = RMSE_THRESHOLD):
        self.rmse_threshold = rmse_threshold

    def __call__(self, records: Sequence[PairRecord]) -> MetricReport:
        report = MetricReport(self.name)
        for scene, group in by_scene(records).items():
            pairs = []
            for record in group:
                gt, est = record.array("transform"), record.array("estimated_transform")
                rmse = mean_point_distance(record.array("src_points"), np.linalg.inv(gt) @ est, np.eye(4))
                rre, rte = registration_errors(gt, est)
                pairs.append(_pair_dict(record, rmse=rmse, registered=bool(rmse < self.rmse_threshold), rre=rre, rte=rte))
            report.pairs += pairs
            report.scenes[scene] = _recall_scene(pairs)
        return _with_recall_summary(report)
