"""Evaluate a registration model on every pair of a dataset plugin, the way OFF's ``test.py`` +
``eval_*.py`` do (SPEC 11-12), into ``out_dir``::

    features/<benchmark>/<scene>/<ref>_<src>.npz    # per pair: the official fields (SPEC 11.4) + ours
    registration/<benchmark>/<scene>/est.log        # estimates in gt.log format
    metrics/<benchmark>.json                        # every metric: per pair, per scene, summary
    summary.md, summary.json                        # one row per method and benchmark

Learned models (``prepare`` / ``run``) run in eval mode under ``no_grad``; they are given the
ground truth only when they fuse with it (CoFF ``select=oracle_gt``, SPEC 17.1), and then every
file of the run records ``uses_ground_truth``. The GT superpoint correspondences of the npz are
computed here, outside the model. Classical pipelines (``register_points``, e.g. FPFH + RANSAC)
and Predator have no superpoint correspondences: their npz has no coarse fields and PIR is not computed.

Runs are resumable: a pair whose npz exists is not run again (files are written atomically).
Several processes may evaluate into one folder at once: each pair is claimed first
(``<ref>_<src>.npz.claim``, created exclusively, holding pid, host and time), a pair another live
process has claimed is left to it, and at the end a process waits for the pairs others are running
before it computes the metrics. A claim whose process is dead (same host) or that is older than
``claim_timeout`` (another host, whose processes cannot be asked) is taken over.
"""

from __future__ import annotations

import inspect
import math
import re
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from coff.containers import PairItem
from coff.data.benchmark import LogEntry, write_gt_log
from coff.evaluation.claims import CLAIM_TIMEOUT_S, claim_path, describe_owner, read_claim, release_claim, try_claim
from coff.matchers.targets import ground_truth_node_correspondences
from coff.metrics.registration import MetricReport, PairRecord
from coff.metrics.summary import json_text, summary_row, write_summary
from coff.registry import build, registry
from coff.utils.atomic import atomic_savez, atomic_write_text

# Fragments per test scene (SPEC 2.1, 2.2), the third field of est.log headers as OFF writes them
# (no metric reads it); other scenes get their largest fragment id + 1.
NUM_FRAGMENTS = {
    "7-scenes-redkitchen": 60, "sun3d-home_at-home_at_scan1_2013_jan_1": 60,
    "sun3d-home_md-home_md_scan9_2012_sep_30": 60, "sun3d-hotel_uc-scan3": 55, "sun3d-hotel_umd-maryland_hotel1": 57,
    "sun3d-hotel_umd-maryland_hotel3": 37, "sun3d-mit_76_studyroom-76-1studyroom2": 66,
    "sun3d-mit_lab_hj-lab_hj_tea_nov_2_2012_scan1_erika": 38,
    "apartment": 320, "bedroom": 220, "boardroom": 244, "lobby": 200, "loft": 253,
}


WAIT_TIMEOUT_S = 3600.0  # give up waiting for other processes' pairs when none finished for this long
_WAIT_LINE_S = 10.0  # seconds between the progress lines while waiting


@dataclass
class EvaluationReport:
    """What ``evaluate`` did: pairs run now / found done (``num_waited`` of those: finished by
    another process while this one waited), the metric reports and the summary row."""

    out_dir: Path
    benchmark: str
    method: str
    uses_ground_truth: bool
    num_pairs: int
    num_run: int
    num_skipped: int
    metrics: dict[str, MetricReport]
    summary: dict[str, Any]
    num_waited: int = 0


def _file_part(value: int | str) -> str:
    return re.sub(r"[^A-Za-z0-9.-]+", "-", str(value)).strip("-") or "_"


def features_dir(out_dir: str | Path, benchmark: str) -> Path:
    """``<out_dir>/features/<benchmark>``."""
    return Path(out_dir) / "features" / _file_part(benchmark)


def pair_path(out_dir: str | Path, benchmark: str, scene: str, ref_id: int | str, src_id: int | str) -> Path:
    """``features/<benchmark>/<scene>/<ref>_<src>.npz`` (ids other than numbers made file-name safe)."""
    return features_dir(out_dir, benchmark) / _file_part(scene) / f"{_file_part(ref_id)}_{_file_part(src_id)}.npz"


class NpzFields(Mapping):
    """The arrays of one per-pair npz, read on access (a run's records fit in memory this way)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        with np.load(self.path, allow_pickle=False) as archive:
            self._keys = tuple(archive.files)

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self._keys:
            raise KeyError(key)
        with np.load(self.path, allow_pickle=False) as archive:
            return archive[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys)

    def __len__(self) -> int:
        return len(self._keys)


def read_record(path: str | Path) -> PairRecord:
    """A per-pair npz written by ``evaluate`` as a metrics record."""
    fields = NpzFields(path)
    ref_id, src_id = fields["ref_id"].item(), fields["src_id"].item()
    return PairRecord(str(fields["scene"]), ref_id, src_id, fields)


def read_records(features_dir: str | Path) -> list[PairRecord]:
    """Every per-pair npz below ``features/<benchmark>``, ordered by scene and (ref, src) id."""
    records = [read_record(p) for p in sorted(Path(features_dir).glob("*/*.npz"))]
    return sorted(records, key=lambda r: (r.scene, _id_order(r.ref_id), _id_order(r.src_id)))


def _id_order(value: int | str) -> tuple[int, Any]:
    return (0, value) if isinstance(value, int) else (1, str(value))


def _pair_key(dataset, index: int) -> tuple[str, int | str, int | str] | None:
    """(scene, ref id, src id) from the dataset's metadata without loading the pair, when it has it
    (the plugins with ``coff.data.subset.PairSubsetMixin`` do)."""
    if not hasattr(dataset, "pair_key"):
        return None
    scene, ref_id, src_id = dataset.pair_key(index)
    return str(scene), ref_id, src_id


def pair_keys(dataset, count: int) -> Iterator[tuple[int, tuple[str, int | str, int | str], PairItem | None]]:
    """(index, (scene, ref id, src id), the item if it had to be loaded for its key) of the first
    ``count`` pairs."""
    for index in range(count):
        key = _pair_key(dataset, index)
        if key is not None:
            yield index, key, None
        else:
            item = dataset[index]
            yield index, (item.scene, item.ref_id, item.src_id), item


def dataset_benchmark(dataset) -> str:
    """The name of a dataset's pairs: its ``benchmark``, else the name of its ``root`` folder."""
    return str(getattr(dataset, "benchmark", "") or Path(getattr(dataset, "root", "custom")).name)


def default_benchmark(dataset) -> str:
    """The name of a dataset's outputs: ``dataset_benchmark``, followed by ``_<label>`` of its
    ``subset`` (``coff.data.subset``) when it has one."""
    subset = getattr(dataset, "subset", None)
    return f"{dataset_benchmark(dataset)}_{subset.label}" if subset is not None else dataset_benchmark(dataset)


def model_uses_ground_truth(model) -> bool:
    """True for a model whose inference reads the GT (CoFF ``select=oracle_gt``)."""
    return getattr(model, "select", None) == "oracle_gt"


def _arrays(**values) -> dict[str, np.ndarray]:
    out = {}
    for key, value in values.items():
        if isinstance(value, torch.Tensor):
            value = value.detach().cpu().numpy()
        out[key] = np.asarray(value)
    return out


def _common_fields(item: PairItem, method: str, uses_ground_truth: bool) -> dict[str, np.ndarray]:
    return _arrays(
        transform=np.asarray(item.transform, dtype=np.float64),
        overlap=np.float64(math.nan if item.overlap is None else item.overlap),
        uses_ground_truth=bool(uses_ground_truth), scene=str(item.scene), ref_id=item.ref_id, src_id=item.src_id,
        method=method, ref_fragment=str(item.metadata.get("ref_path", "")), src_fragment=str(item.metadata.get("src_path", "")),
    )


def run_learned(model, item: PairItem, matching_radius: float) -> dict[str, np.ndarray]:
    """One pair through ``prepare`` / ``run`` (no_grad, eval mode) -> the npz fields; the coarse
    fields (for PIR) only for models that match superpoints (their outputs have ``partition``)."""
    device = next(model.parameters()).device
    start = time.perf_counter()
    inputs = model.prepare(item)
    if not model_uses_ground_truth(model):
        inputs.transform = None  # inference never sees the GT (SPEC 17.1 is the only exception)
    inputs = inputs.to(device)
    data_time = time.perf_counter() - start
    start = time.perf_counter()
    with torch.no_grad():
        out = model.run(inputs)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        model_time = time.perf_counter() - start
        coarse = {}
        if hasattr(out, "partition"):
            gt = torch.as_tensor(item.transform, dtype=torch.float32, device=device)
            truth = ground_truth_node_correspondences(out.ref_points_c, out.src_points_c, out.partition("ref"),
                                                      out.partition("src"), gt, matching_radius)
            coarse = dict(ref_points_c=out.ref_points_c, src_points_c=out.src_points_c,
                          ref_node_corr_indices=out.ref_node_corr_indices, src_node_corr_indices=out.src_node_corr_indices,
                          gt_node_corr_indices=truth.indices, gt_node_corr_overlaps=truth.scores)
    return _arrays(
        ref_points=out.ref_points, src_points=out.src_points, **coarse,
        ref_corr_points=out.ref_corr_points.float(), src_corr_points=out.src_corr_points.float(),
        corr_scores=out.corr_scores.float(), estimated_transform=out.estimated_transform.double(),
        registration_success=bool(out.registration_success), registration_reason=str(out.registration_reason),
        time_data_s=data_time, time_model_s=model_time,
    )


def run_classical(model, item: PairItem) -> dict[str, np.ndarray]:
    """One pair through a classical pipeline's ``register_points`` (no superpoints)."""
    start = time.perf_counter()
    out = model.register_points(item.ref_points, item.src_points,
                                names=(f"{item.scene} fragment {item.ref_id}", f"{item.scene} fragment {item.src_id}"))
    corr, estimate = out.correspondences, out.estimate
    return _arrays(
        ref_points=item.ref_points, src_points=item.src_points,
        ref_corr_points=corr.ref_points.float(), src_corr_points=corr.src_points.float(), corr_scores=corr.scores.float(),
        estimated_transform=estimate.transform.double(),
        registration_success=bool(estimate.success), registration_reason=str(estimate.reason),
        time_data_s=0.0, time_model_s=time.perf_counter() - start,
    )


def default_metrics(dataset) -> list[dict[str, Any]]:
    """``fmr_ir`` and ``transform_rmse_rr`` for every dataset, plus the benchmark's recall:
    ``threedmatch_benchmark`` for 3DMatch-family datasets, ``mean_distance_rr`` for IndoorLRS and
    ScanNet++ (when their ``metadata/benchmarks/<benchmark>`` folder exists)."""
    from coff.data.datasets import IndoorLRSDataset, ScanNetppDataset, ThreeDMatchDataset

    metrics: list[dict[str, Any]] = [{"name": "fmr_ir"}]
    benchmark_dir = getattr(dataset, "benchmark_dir", None)
    if benchmark_dir is not None and Path(benchmark_dir).is_dir():
        if isinstance(dataset, ThreeDMatchDataset):
            metrics.append({"name": "threedmatch_benchmark"})
        elif isinstance(dataset, (IndoorLRSDataset, ScanNetppDataset)):
            metrics.append({"name": "mean_distance_rr"})
    metrics.append({"name": "transform_rmse_rr"})
    return metrics


def build_metric(config: Mapping[str, Any] | str, dataset):
    """A metric plugin; ``benchmark_dir`` and ``ref_first`` default to the dataset's when it takes them."""
    config = {"name": config} if isinstance(config, str) else dict(config)
    parameters = inspect.signature(registry("metric").get(config["name"])).parameters
    if "benchmark_dir" in parameters and config.get("benchmark_dir") is None:
        if getattr(dataset, "benchmark_dir", None) is None:
            raise ValueError(f"metric {config['name']} needs benchmark_dir (a folder of <scene>/gt.log); the dataset "
                             f"{type(dataset).__name__} has none")
        config["benchmark_dir"] = str(dataset.benchmark_dir)
    if "ref_first" in parameters and config.get("ref_first") is None:
        config["ref_first"] = bool(getattr(dataset, "GT_LOG_REF_FIRST", True))
    return build("metric", config)


def write_estimates(out_dir: Path, benchmark: str, records: Sequence[PairRecord], ref_first: bool, method: str,
                    uses_ground_truth: bool) -> list[Path]:
    """``registration/<benchmark>/<scene>/est.log`` per scene, pairs in (ref, src) order, headers
    ``ref src n`` (``src ref n`` where the benchmark's gt.log puts the src first: ScanNet++). Only
    for integer fragment ids (the gt.log format has no names). The format has no room for the
    ``uses_ground_truth`` flag, so ``registration/<benchmark>/run.json`` records it beside them."""
    folder = out_dir / "registration" / _file_part(benchmark)
    atomic_write_text(folder / "run.json", json_text({"method": method, "benchmark": benchmark,
                                                      "uses_ground_truth": uses_ground_truth}))
    written = []
    scenes: dict[str, list[PairRecord]] = {}
    for record in records:
        scenes.setdefault(record.scene, []).append(record)
    for scene, group in scenes.items():
        if not all(isinstance(r.ref_id, int) and isinstance(r.src_id, int) for r in group):
            continue
        n = NUM_FRAGMENTS.get(scene, max(max(r.ref_id, r.src_id) for r in group) + 1)
        entries = [LogEntry(*((r.ref_id, r.src_id) if ref_first else (r.src_id, r.ref_id)), n,
                            r.data["estimated_transform"]) for r in group]
        path = folder / _file_part(scene) / "est.log"
        write_gt_log(path, entries)
        written.append(path)
    return written


def _check_resumable(path: Path, uses_ground_truth: bool) -> bool:
    """True when the pair's npz exists; refuses to mix runs with and without GT in inference."""
    if not path.is_file():
        return False
    with np.load(path, allow_pickle=False) as archive:
        done = bool(archive["uses_ground_truth"])
    if done != uses_ground_truth:
        raise ValueError(f"{path} was written by a run with uses_ground_truth={done}, this run has "
                         f"uses_ground_truth={uses_ground_truth}: evaluate into another out_dir")
    return True


def evaluate(model, dataset, out_dir: str | Path, *, benchmark: str | None = None, method: str | None = None,
             metrics: Sequence[Mapping[str, Any] | str] | None = None, matching_radius: float = 0.05,
             limit: int | None = None, progress: bool = True, claim_timeout: float = CLAIM_TIMEOUT_S,
             wait_timeout: float = WAIT_TIMEOUT_S, poll_interval: float = 2.0) -> EvaluationReport:
    """Run ``model`` on the pairs of ``dataset`` (the first ``limit`` ones) and evaluate them. A
    learned model is left in eval mode.

    ``benchmark``: the output folder name (default: ``default_benchmark(dataset)``); ``method``: the
    summary row's label (default: the model's class, with its ``select`` for CoFF); ``metrics``: metric
    configs (default ``default_metrics(dataset)``); ``matching_radius``: of the GT superpoint pairs
    stored for PIR (SPEC 8.2). Every pair needs its ground truth.

    ``metrics/<benchmark>.json`` records this call's ``wall_seconds`` (from its start to its last pair)
    and ``pairs_run`` (the pairs it ran itself, not found done or left to other processes).

    Pairs are claimed before they run (see the module docstring): ``claim_timeout`` is the age at
    which another host's claim is stale. Pairs claimed by other processes are waited for (checked
    every ``poll_interval`` s) before the metrics are computed; a ``TimeoutError`` when none of them
    finished for ``wait_timeout`` s.
    """
    started = time.perf_counter()
    out_dir = Path(out_dir)
    benchmark = str(benchmark or default_benchmark(dataset))
    learned = isinstance(model, torch.nn.Module)
    if not learned and not hasattr(model, "register_points"):
        raise TypeError(f"{type(model).__name__} is neither a learned model (prepare/run) nor a pipeline with "
                        f"register_points")
    uses_gt = model_uses_ground_truth(model)
    if method is None:
        method = type(model).__name__ + (f"[{model.select}]" if hasattr(model, "select") else "")
    if learned:
        model.eval()
    metric_plugins = [build_metric(c, dataset) for c in (default_metrics(dataset) if metrics is None else metrics)]

    count = len(dataset) if limit is None else min(int(limit), len(dataset))

    def run_claimed(index: int, key: tuple, path: Path, item: PairItem | None) -> bool:
        """Run the pair if this process gets its claim; False when another process holds it."""
        token = try_claim(path, claim_timeout)
        if token is None:
            return False
        try:
            if _check_resumable(path, uses_gt):  # finished by its previous claimer just before we claimed it
                return True
            item = dataset[index] if item is None else item
            if item.transform is None:
                raise ValueError(f"{item.scene} {item.ref_id}/{item.src_id}: evaluation needs every pair's ground truth")
            start = time.perf_counter()
            arrays = run_learned(model, item, matching_radius) if learned else run_classical(model, item)
            arrays.update(_common_fields(item, method, uses_gt))
            atomic_savez(path, **arrays)
            ran.append(path)
        finally:
            release_claim(path, token)
        if progress:
            status = "ok" if arrays["registration_success"] else f"failed ({arrays['registration_reason']})"
            print(f"[{index + 1}/{count}] {key[0]} {key[1]}_{key[2]}: {status}, "
                  f"{time.perf_counter() - start:.2f} s", file=sys.stderr, flush=True)
        return True

    paths, ran, elsewhere = [], [], {}
    for index, key, item in pair_keys(dataset, count):
        path = pair_path(out_dir, benchmark, *key)
        paths.append(path)
        if not _check_resumable(path, uses_gt) and not run_claimed(index, key, path, item):
            elsewhere[index] = (key, path, describe_owner(read_claim(claim_path(path))))
    num_waited = len(elsewhere)
    if elsewhere:
        _wait_for_others(elsewhere, run_claimed, lambda p: _check_resumable(p, uses_gt), wait_timeout, poll_interval,
                         progress)
        num_waited -= sum(path in ran for _, path, _ in elsewhere.values())
    num_run = len(ran)

    records = [read_record(p) for p in paths]
    timing = {"wall_seconds": time.perf_counter() - started, "pairs_run": num_run}
    reports, row = score_records(records, dataset, out_dir, benchmark, method, uses_gt, metric_plugins, timing)
    return EvaluationReport(out_dir, benchmark, method, uses_gt, len(records), num_run, len(records) - num_run,
                            reports, row, num_waited)


def score_records(records: Sequence[PairRecord], dataset, out_dir: Path, benchmark: str, method: str,
                  uses_ground_truth: bool, metric_plugins: Sequence, provenance: Mapping[str, Any] | None = None
                  ) -> tuple[dict[str, MetricReport], dict[str, Any]]:
    """Score per-pair ``records`` of ``dataset`` into ``out_dir`` as ``benchmark``: est.log per scene,
    ``metrics/<benchmark>.json`` (with ``provenance``'s keys, e.g. the run the records come from) and
    the summary row. Returns the metric reports and the row."""
    records = sorted(records, key=lambda r: (r.scene, _id_order(r.ref_id), _id_order(r.src_id)))
    write_estimates(out_dir, benchmark, records, bool(getattr(dataset, "GT_LOG_REF_FIRST", True)), method,
                    uses_ground_truth)
    reports = {plugin.name: plugin(records) for plugin in metric_plugins}
    row = summary_row(method, benchmark, reports, uses_ground_truth)
    atomic_write_text(out_dir / "metrics" / f"{_file_part(benchmark)}.json", json_text({
        "method": method, "benchmark": benchmark, "uses_ground_truth": uses_ground_truth, **(provenance or {}),
        "summary": row, "metrics": {name: report.to_dict() for name, report in reports.items()},
    }))
    write_summary(out_dir, row)
    return reports, row


def _wait_for_others(pending: dict[int, tuple[tuple, Path, str]], run_claimed, done, wait_timeout: float,
                     poll_interval: float, progress: bool) -> None:
    """Wait until every pair in ``pending`` (index -> (key, npz path, claim owner)) has its npz. A
    pair whose claim disappears without an npz (its process failed) or goes stale is run here."""
    pending, total = dict(pending), len(pending)
    last_finish = last_line = time.monotonic()
    if progress:
        owners = sorted({owner for _, _, owner in pending.values()})
        print(f"{total} pair(s) are being run by other processes ({', '.join(owners)}); waiting for them before "
              f"computing the metrics", file=sys.stderr, flush=True)
    while True:
        for index, (key, path, _) in list(pending.items()):
            if done(path) or run_claimed(index, key, path, None):
                del pending[index]
                last_finish = time.monotonic()
        if not pending:
            return
        now = time.monotonic()
        if now - last_finish > wait_timeout:
            key, path, owner = next(iter(pending.values()))
            raise TimeoutError(
                f"none of the {len(pending)} pair(s) claimed by other processes finished in {wait_timeout:g} s, e.g. "
                f"{key[0]} {key[1]}_{key[2]} ({claim_path(path)}, {owner}); "
                f"run the evaluation again once they are done (finished pairs are kept)")
        if progress and now - last_line >= _WAIT_LINE_S:
            last_line = now
            print(f"waiting for other processes: {total - len(pending)}/{total} of their pairs done",
                  file=sys.stderr, flush=True)
        time.sleep(poll_interval)
