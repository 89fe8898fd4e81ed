"""Figures of evaluation runs (PNG, matplotlib Agg), from the folders ``coff.evaluation.evaluate``
writes (``metrics/<benchmark>.json`` and ``features/<benchmark>/...``):

* ``plot_error_ecdf``: ECDF of RRE and RTE per method over all pairs (paper Fig. A.1);
* ``plot_fmr_curves``: FMR against the inlier distance threshold and against the inlier-ratio
  threshold (Fig. A.2);
* ``plot_rr_curve``: RR against the RMSE threshold (Fig. 8);
* ``plot_registration``: one pair before / after alignment and its correspondences coloured by
  inlier / outlier under the ground truth, as projections on the ref cloud's two main axes (a
  top-down view for a floor-parallel scan); ``plot_best_worst`` draws it for the best and worst
  pairs of a run.

Every curve is averaged the way its metric is (per scene, then over scenes).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from coff.evaluation.evaluate import features_dir as run_features_dir  # noqa: E402
from coff.evaluation.evaluate import pair_path, read_records  # noqa: E402
from coff.metrics.registration import (  # noqa: E402
    ACCEPTANCE_RADIUS,
    INLIER_RATIO_THRESHOLD,
    NUM_CORRESPONDENCES,
    apply_transform,
    by_scene,
    correspondence_residuals,
    top_correspondences,
)

DPI = 100
ECDF_LIMITS = (15.0, 0.3)  # RRE degrees, RTE metres: the scripts' (unused) rre/rte thresholds (SPEC 19)


@dataclass
class Run:
    """One evaluated (method, benchmark) of a results folder."""

    method: str
    benchmark: str
    results_dir: Path
    metrics: dict[str, Any]
    rr_protocol: str | None

    @property
    def features_dir(self) -> Path:
        return run_features_dir(self.results_dir, self.benchmark)


def load_runs(results_dirs: Sequence[str | Path], benchmark: str | None = None) -> list[Run]:
    """The runs (``metrics/*.json``) of each results folder, optionally of one benchmark only."""
    runs = []
    for results_dir in map(Path, results_dirs):
        files = sorted((results_dir / "metrics").glob("*.json"))
        if not files:
            raise FileNotFoundError(f"{results_dir}: no metrics/*.json (not a folder written by coff eval)")
        for path in files:
            data = json.loads(path.read_text())
            if benchmark is None or data["benchmark"] == benchmark:
                runs.append(Run(data["method"], data["benchmark"], results_dir, data["metrics"],
                                data["summary"].get("rr_protocol")))
    if not runs:
        raise ValueError(f"no run of benchmark {benchmark!r} in {[str(d) for d in results_dirs]}")
    return runs


def _label(run: Run) -> str:
    return f"{run.method} ({run.benchmark})"


def _save(fig, out_path: str | Path) -> Path:
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, dpi=DPI, format="png")
    plt.close(fig)
    return out_path


def _legend(ax) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="lower right")


def _scene_mean(scenes: list[str], values: np.ndarray) -> np.ndarray:
    """(pairs, k) values -> (k,) mean per scene, then over scenes."""
    per_scene = [values[[s == scene for s in scenes]].mean(axis=0) for scene in sorted(set(scenes))]
    return np.mean(per_scene, axis=0) if per_scene else np.full(values.shape[1], math.nan)


def plot_error_ecdf(runs: Sequence[Run], out_path: str | Path, size: tuple[float, float] = (10, 4)) -> Path:
    """ECDF of RRE (degrees) and RTE (m) over all pairs of each run, against each pair's ground truth
    (the ``transform_rmse_rr`` records)."""
    fig, axes = plt.subplots(1, 2, figsize=size)
    for run in runs:
        pairs = run.metrics.get("transform_rmse_rr", {}).get("pairs", [])
        for ax, key in zip(axes, ("rre", "rte")):
            values = np.sort([p[key] for p in pairs])
            ax.step(values, np.arange(1, len(values) + 1) / max(len(values), 1), where="post", label=_label(run))
    for ax, name, limit in zip(axes, ("RRE (°)", "RTE (m)"), ECDF_LIMITS):
        ax.set(xlabel=name, ylabel="fraction of pairs", xlim=(0, limit), ylim=(0, 1))
        ax.grid(alpha=0.3)
    _legend(axes[0])
    fig.tight_layout()
    return _save(fig, out_path)


def plot_fmr_curves(runs: Sequence[Run], out_path: str | Path, distances: Sequence[float] = tuple(np.linspace(0.0, 0.2, 21)),
                    ratios: Sequence[float] = tuple(np.linspace(0.0, 0.2, 21)), size: tuple[float, float] = (10, 4),
                    num_correspondences: int | None = NUM_CORRESPONDENCES) -> Path:
    """FMR against the inlier distance threshold (inlier ratio threshold 0.05) and against the
    inlier-ratio threshold (distance 0.1 m), on each pair's top ``num_correspondences``."""
    distances, ratios = np.asarray(distances, dtype=np.float64), np.asarray(ratios, dtype=np.float64)
    fig, axes = plt.subplots(1, 2, figsize=size)
    for run in runs:
        scenes, by_distance, by_ratio = [], [], []
        for scene, records in by_scene(read_records(run.features_dir)).items():
            for record in records:
                ref_c, src_c, _ = top_correspondences(record.array("ref_corr_points"), record.array("src_corr_points"),
                                                      record.array("corr_scores"), num_correspondences)
                residuals = correspondence_residuals(ref_c, src_c, record.array("transform"))
                ir = (residuals[None, :] < distances[:, None]).mean(1) if residuals.size else np.zeros(len(distances))
                ir_fixed = float(np.mean(residuals < ACCEPTANCE_RADIUS)) if residuals.size else 0.0
                scenes.append(scene)
                by_distance.append(ir >= INLIER_RATIO_THRESHOLD)
                by_ratio.append(ir_fixed >= ratios)
        if scenes:
            axes[0].plot(distances, 100 * _scene_mean(scenes, np.array(by_distance, dtype=float)), label=_label(run))
            axes[1].plot(ratios, 100 * _scene_mean(scenes, np.array(by_ratio, dtype=float)), label=_label(run))
    axes[0].set(xlabel="inlier distance threshold τ1 (m)", ylabel="FMR (%)", ylim=(0, 101))
    axes[1].set(xlabel="inlier ratio threshold τ2", ylabel="FMR (%)", ylim=(0, 101))
    for ax in axes:
        ax.grid(alpha=0.3)
    _legend(axes[0])
    fig.tight_layout()
    return _save(fig, out_path)


def plot_rr_curve(runs: Sequence[Run], out_path: str | Path, thresholds: Sequence[float] = tuple(np.linspace(0.0, 0.5, 51)),
                  size: tuple[float, float] = (6, 4)) -> Path:
    """RR against the RMSE threshold, with each run's recall protocol: ``sqrt(e)`` of the pairs that
    count for 3DMatch (``<``), the mean distance for IndoorLRS / ScanNet++ (``<=``), the per-pair
    RMSE otherwise (``<``)."""
    thresholds = np.asarray(thresholds, dtype=np.float64)
    fig, ax = plt.subplots(figsize=size)
    for run in runs:
        pairs = run.metrics.get(run.rr_protocol or "", {}).get("pairs", [])
        if not pairs:
            continue
        rmse = np.array([p["rmse"] for p in pairs])[:, None]
        registered = rmse <= thresholds if run.rr_protocol == "mean_distance_rr" else rmse < thresholds
        ax.plot(thresholds, 100 * _scene_mean([p["scene"] for p in pairs], registered.astype(float)), label=_label(run))
    ax.set(xlabel="RMSE threshold (m)", ylabel="RR (%)", ylim=(0, 101))
    ax.grid(alpha=0.3)
    _legend(ax)
    fig.tight_layout()
    return _save(fig, out_path)


def _main_axes(points: np.ndarray) -> np.ndarray:
    """(3, 2): the two directions of largest spread of ``points``."""
    centred = points - points.mean(0)
    _, _, vt = np.linalg.svd(centred[:: max(1, len(centred) // 20000)], full_matrices=False)
    return vt[:2].T


def plot_registration(npz_path: str | Path, out_path: str | Path, title: str | None = None, **options) -> Path:
    """``plot_pair`` of one evaluated pair (a per-pair npz of ``coff eval``), inliers under its ground truth."""
    with np.load(npz_path, allow_pickle=False) as data:
        return plot_pair(data["ref_points"], data["src_points"], data["estimated_transform"], data["ref_corr_points"],
                         data["src_corr_points"], out_path, truth=data["transform"],
                         title=title or Path(npz_path).stem, **options)


def plot_pair(ref: np.ndarray, src: np.ndarray, estimate: np.ndarray, ref_corr: np.ndarray, src_corr: np.ndarray,
              out_path: str | Path, *, truth: np.ndarray | None = None, title: str = "",
              size: tuple[float, float] = (15, 5), max_points: int = 20000, max_correspondences: int = 300,
              acceptance_radius: float = ACCEPTANCE_RADIUS) -> Path:
    """One pair: ref and src as given, ref and src moved by the estimate, and (a sample of) the
    correspondences drawn from each ref point to its src point moved by the estimate, green when it
    is an inlier (residual < ``acceptance_radius``) under ``truth``, or under the estimate itself
    when there is no ground truth, red otherwise."""
    ref, src = np.asarray(ref, dtype=np.float64), np.asarray(src, dtype=np.float64)
    ref_c, src_c = np.asarray(ref_corr, dtype=np.float64), np.asarray(src_corr, dtype=np.float64)
    rng = np.random.default_rng(0)

    def sample(points, n):
        return points[rng.choice(len(points), n, replace=False)] if len(points) > n else points

    axes_3d, centre = _main_axes(ref), ref.mean(0)

    def project(points):
        return (np.asarray(points, dtype=np.float64) - centre) @ axes_3d

    ref_s, src_s = sample(ref, max_points), sample(src, max_points)
    fig, axes = plt.subplots(1, 3, figsize=size)
    for ax, moved, name in ((axes[0], src_s, "before"), (axes[1], apply_transform(src_s, estimate), "after (estimate)")):
        ax.scatter(*project(ref_s).T, s=0.3, c="tab:blue", label="ref")
        ax.scatter(*project(moved).T, s=0.3, c="tab:orange", label="src")
        ax.set_title(name)
    judge = "GT" if truth is not None else "estimate"
    inlier = correspondence_residuals(ref_c, src_c, truth if truth is not None else estimate) < acceptance_radius
    keep = rng.choice(len(ref_c), min(len(ref_c), max_correspondences), replace=False)
    segments = np.stack([project(ref_c[keep]), project(apply_transform(src_c[keep], estimate))], axis=1)
    axes[2].scatter(*project(ref_s).T, s=0.2, c="0.8")
    colors = np.where(inlier[keep], "tab:green", "tab:red")
    axes[2].add_collection(LineCollection(segments, colors=colors, linewidths=0.6))
    axes[2].scatter(*project(ref_c[keep]).T, s=3, c=colors)
    axes[2].set_title(f"correspondences: {int(inlier.sum())} / {len(inlier)} inliers ({judge}, < {acceptance_radius:g} m)")
    for ax in axes:
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0].legend(markerscale=10, fontsize=8, loc="upper right")
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, out_path)


def plot_best_worst(run: Run, out_dir: str | Path, count: int = 2) -> list[Path]:
    """``plot_registration`` of the ``count`` pairs with the smallest and the largest error of the
    run's recall protocol (RMSE), as ``<method>_<benchmark>_{best,worst}_<k>.png`` in ``out_dir``."""
    pairs = sorted(run.metrics.get(run.rr_protocol or "", {}).get("pairs", []), key=lambda p: p["rmse"])
    chosen = [("best", k, p) for k, p in enumerate(pairs[:count])]
    chosen += [("worst", k, p) for k, p in enumerate(pairs[::-1][:min(count, max(len(pairs) - count, 0))])]
    stem = "".join(c if c.isalnum() or c in "-._" else "-" for c in f"{run.method}_{run.benchmark}")
    written = []
    for kind, k, p in chosen:
        title = f"{run.method} {run.benchmark} {p['scene']} {p['ref']}_{p['src']}: RMSE {p['rmse']:.3f} m, " \
                f"RRE {p['rre']:.2f}°, RTE {p['rte']:.3f} m ({kind})"
        written.append(plot_registration(pair_path(run.results_dir, run.benchmark, p["scene"], p["ref"], p["src"]),
                                         Path(out_dir) / f"{stem}_{kind}_{k}.png", title=title))
    return written


def plot_all(results_dirs: Sequence[str | Path], out_dir: str | Path, benchmark: str | None = None,
             count: int = 2) -> list[Path]:
    """Every figure for the runs of ``results_dirs``: per benchmark ``ecdf_<b>.png``, ``fmr_<b>.png``,
    ``rr_<b>.png`` over all methods, and the best / worst pairs of each run under ``pairs/``."""
    runs = load_runs(results_dirs, benchmark)
    out_dir = Path(out_dir)
    written = []
    for name in sorted({r.benchmark for r in runs}):
        group = [r for r in runs if r.benchmark == name]
        written.append(plot_error_ecdf(group, out_dir / f"ecdf_{name}.png"))
        written.append(plot_fmr_curves(group, out_dir / f"fmr_{name}.png"))
        written.append(plot_rr_curve(group, out_dir / f"rr_{name}.png"))
        for run in group:
            written += plot_best_worst(run, out_dir / "pairs", count)
    return written
