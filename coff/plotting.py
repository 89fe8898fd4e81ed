"""Figures of evaluation runs (PNG, matplotlib Agg), from the folders ``coff.evaluation.evaluate``
writes (``metrics/<benchmark>.json`` and ``features/<benchmark>/...``):

* ``plot_error_ecdf``: ECDF of RRE and RTE per method over all pairs (paper Fig. A.1); a run
  without any registered pair says so instead of leaving its curve off the axes;
* ``plot_fmr_curves``: FMR against the inlier distance threshold and against the inlier-ratio
  threshold (Fig. A.2);
* ``plot_rr_curve``: RR against the RMSE threshold (Fig. 8);
* ``plot_pair``: one pair before / after alignment and its correspondences, inliers (green, on
  top) and outliers (thin, light red, a sample, underneath), as projections on the ref cloud's two
  main axes (a top-down view for a floor-parallel scan), points in their RGB when given;
  ``plot_result`` draws a ``coff.register`` result with its own inlier threshold, ``plot_registration``
  an evaluated pair with inliers under its ground truth, and ``plot_best_worst`` the best and worst
  pairs of a run.

Each figure is built by a ``*_figure`` function that returns it (for tests and notebooks) and saved
by its ``plot_*`` function.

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
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from coff.evaluation.evaluate import features_dir as run_features_dir  # noqa: E402
from coff.evaluation.evaluate import pair_path, read_record, read_records  # noqa: E402
from coff.metrics.registration import (  # noqa: E402
    ACCEPTANCE_RADIUS,
    INLIER_RATIO_THRESHOLD,
    NUM_CORRESPONDENCES,
    PairRecord,
    apply_transform,
    by_scene,
    correspondence_residuals,
    top_correspondences,
)
from coff.utils.atomic import atomic_path  # noqa: E402

DPI = 100
ECDF_LIMITS = (15.0, 0.3)  # RRE degrees, RTE metres: the scripts' (unused) rre/rte thresholds (SPEC 19)
NO_PAIR_REGISTERED = "no pair registered (RR 0 %)"
INLIER_COLOR, OUTLIER_COLOR = "tab:green", (0.86, 0.3, 0.3, 0.35)  # outliers light: a success must not look red
REF_TINT, SRC_TINT = np.array([0.12, 0.47, 0.71]), np.array([1.0, 0.5, 0.05])  # tab:blue, tab:orange


@dataclass
class Run:
    """One evaluated (method, benchmark) of a results folder; ``reused_from``: the (run folder,
    benchmark) whose per-pair files it scored (``coff eval ... reuse=RUN_DIR``), None for its own."""

    method: str
    benchmark: str
    results_dir: Path
    metrics: dict[str, Any]
    rr_protocol: str | None
    reused_from: tuple[Path, str] | None = None

    def pair_path(self, scene: str, ref_id: int | str, src_id: int | str) -> Path:
        folder, benchmark = self.reused_from or (self.results_dir, self.benchmark)
        return pair_path(folder, benchmark, scene, ref_id, src_id)

    def records(self) -> list[PairRecord]:
        """The per-pair records it scored, ordered by scene and (ref, src) id."""
        if self.reused_from is None:
            return read_records(run_features_dir(self.results_dir, self.benchmark))
        # its metrics list the pairs (in order); the reused folder holds others too
        scored = dict.fromkeys((p["scene"], p["ref"], p["src"]) for report in self.metrics.values()
                               for p in report.get("pairs", []))
        return [read_record(self.pair_path(*key)) for key in scored]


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
                reused_from = (Path(data["from_run"]), data["from_benchmark"]) if "from_run" in data else None
                runs.append(Run(data["method"], data["benchmark"], results_dir, data["metrics"],
                                data["summary"].get("rr_protocol"), reused_from))
    if not runs:
        raise ValueError(f"no run of benchmark {benchmark!r} in {[str(d) for d in results_dirs]}")
    return runs


def _label(run: Run) -> str:
    return f"{run.method} ({run.benchmark})"


def save_figure(fig, out_path: str | Path) -> Path:
    """``fig`` as a PNG at ``out_path`` (written atomically), then closed."""
    out_path = Path(out_path)
    with atomic_path(out_path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=DPI, format="png")
    plt.close(fig)
    return out_path


def _legend(ax) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="lower right")


def _scene_mean(scenes: list[str], values: np.ndarray) -> np.ndarray:
    """(pairs, k) values -> (k,) mean per scene, then over scenes."""
    per_scene = [values[[s == scene for s in scenes]].mean(axis=0) for scene in sorted(set(scenes))]
    return np.mean(per_scene, axis=0) if per_scene else np.full(values.shape[1], math.nan)


def _registered(run: Run) -> list[bool]:
    """Per pair of the run's recall protocol (``transform_rmse_rr`` without one): registered or not."""
    protocol = run.rr_protocol if run.rr_protocol in run.metrics else "transform_rmse_rr"
    return [bool(p["registered"]) for p in run.metrics.get(protocol, {}).get("pairs", []) if "registered" in p]


def ecdf_figure(runs: Sequence[Run], size: tuple[float, float] = (10, 4)) -> Figure:
    """The figure of ``plot_error_ecdf``. A run without a registered pair gets "no pair registered
    (RR 0 %)" in its legend entry, and the axes say it when no run has one (its errors lie beyond
    the axes, which would look empty)."""
    fig, axes = plt.subplots(1, 2, figsize=size)
    evaluated = registered = 0
    for run in runs:
        pairs = run.metrics.get("transform_rmse_rr", {}).get("pairs", [])
        flags = _registered(run)
        evaluated += len(pairs)
        registered += sum(flags)
        label = _label(run) + ("" if any(flags) or not flags else f": {NO_PAIR_REGISTERED}")
        for ax, key in zip(axes, ("rre", "rte")):
            values = np.sort([p[key] for p in pairs])
            ax.step(values, np.arange(1, len(values) + 1) / max(len(values), 1), where="post", label=label)
    for ax, name, limit in zip(axes, ("RRE (°)", "RTE (m)"), ECDF_LIMITS):
        ax.set(xlabel=name, ylabel="fraction of pairs", xlim=(0, limit), ylim=(0, 1))
        ax.grid(alpha=0.3)
        if registered == 0:
            ax.text(0.5, 0.5, NO_PAIR_REGISTERED if evaluated else "no evaluated pair", transform=ax.transAxes,
                    ha="center", va="center", fontsize=12, color="darkred")
    _legend(axes[0])
    fig.tight_layout()
    return fig


def plot_error_ecdf(runs: Sequence[Run], out_path: str | Path, size: tuple[float, float] = (10, 4)) -> Path:
    """ECDF of RRE (degrees) and RTE (m) over all pairs of each run, against each pair's ground truth
    (the ``transform_rmse_rr`` records); see ``ecdf_figure``."""
    return save_figure(ecdf_figure(runs, size), out_path)


def plot_fmr_curves(runs: Sequence[Run], out_path: str | Path, distances: Sequence[float] = tuple(np.linspace(0.0, 0.2, 21)),
                    ratios: Sequence[float] = tuple(np.linspace(0.0, 0.2, 21)), size: tuple[float, float] = (10, 4),
                    num_correspondences: int | None = NUM_CORRESPONDENCES) -> Path:
    """FMR against the inlier distance threshold (inlier ratio threshold 0.05) and against the
    inlier-ratio threshold (distance 0.1 m), on each pair's top ``num_correspondences``."""
    distances, ratios = np.asarray(distances, dtype=np.float64), np.asarray(ratios, dtype=np.float64)
    fig, axes = plt.subplots(1, 2, figsize=size)
    for run in runs:
        scenes, by_distance, by_ratio = [], [], []
        for scene, records in by_scene(run.records()).items():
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
    return save_figure(fig, out_path)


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
    return save_figure(fig, out_path)


def _main_axes(points: np.ndarray) -> np.ndarray:
    """(3, 2): the two directions of largest spread of ``points``."""
    centred = points - points.mean(0)
    _, _, vt = np.linalg.svd(centred[:: max(1, len(centred) // 20000)], full_matrices=False)
    return vt[:2].T


def read_point_colors(path: str | Path, count: int | None = None) -> np.ndarray | None:
    """RGB (N, 3) in [0, 1] of a .ply / .pcd cloud that has colours; None for other files, clouds
    without colours, or when the count differs from ``count`` (the points the colours belong to)."""
    if Path(path).suffix.lower() not in (".ply", ".pcd"):
        return None
    import open3d as o3d

    colors = np.asarray(o3d.io.read_point_cloud(str(path)).colors, dtype=np.float64)
    if len(colors) == 0 or (count is not None and len(colors) != count):
        return None
    return colors


def _check_colors(colors, points: np.ndarray, name: str) -> np.ndarray | None:
    if colors is None:
        return None
    colors = np.asarray(colors, dtype=np.float64)
    if colors.shape != (len(points), 3):
        raise ValueError(f"{name}: expected ({len(points)}, 3) colours for its points, got shape {colors.shape}")
    return colors / 255.0 if colors.max(initial=0.0) > 1.0 else colors  # 8-bit colours


def plot_registration(npz_path: str | Path, out_path: str | Path, title: str | None = None, **options) -> Path:
    """``plot_pair`` of one evaluated pair (a per-pair npz of ``coff eval``), inliers under its ground
    truth (residual < ``ACCEPTANCE_RADIUS``), with the estimator's success and reason."""
    with np.load(npz_path, allow_pickle=False) as data:
        if "registration_success" in data.files:
            options.setdefault("success", bool(data["registration_success"]))
            options.setdefault("reason", str(data["registration_reason"]) if "registration_reason" in data.files else "")
        return plot_pair(data["ref_points"], data["src_points"], data["estimated_transform"], data["ref_corr_points"],
                         data["src_corr_points"], out_path, truth=data["transform"],
                         title=title or Path(npz_path).stem, **options)


def pair_figure(ref: np.ndarray, src: np.ndarray, estimate: np.ndarray, ref_corr: np.ndarray, src_corr: np.ndarray,
                *, truth: np.ndarray | None = None, title: str = "", size: tuple[float, float] = (15, 5),
                max_points: int = 20000, max_correspondences: int = 300, max_outliers: int = 200,
                inlier_threshold: float = ACCEPTANCE_RADIUS, success: bool | None = None, reason: str = "",
                ref_colors: np.ndarray | None = None, src_colors: np.ndarray | None = None) -> Figure:
    """The figure of ``plot_pair``: ref and src as given, ref and src moved by the estimate, and the
    correspondences drawn from each ref point to its src point moved by the estimate. A
    correspondence is an inlier when its residual is below ``inlier_threshold`` under ``truth``, or
    under the estimate itself without one; the panel title counts all of them, the drawing shows up
    to ``max_correspondences`` inliers (green, on top) and ``max_outliers`` outliers (thin, light
    red, underneath). ``success`` / ``reason``: the estimator's verdict, in the figure title.
    ``ref_colors`` / ``src_colors``: (N, 3) RGB in [0, 1] (or 0-255) of the points, drawn tinted
    blue / orange so that the two clouds stay apart."""
    ref, src = np.asarray(ref, dtype=np.float64), np.asarray(src, dtype=np.float64)
    ref_c, src_c = np.asarray(ref_corr, dtype=np.float64), np.asarray(src_corr, dtype=np.float64)
    ref_colors, src_colors = _check_colors(ref_colors, ref, "ref"), _check_colors(src_colors, src, "src")
    rng = np.random.default_rng(0)

    def sample(count, n):
        return np.sort(rng.choice(count, n, replace=False)) if count > n else np.arange(count)

    axes_3d, centre = _main_axes(ref), ref.mean(0)

    def project(points):
        return (np.asarray(points, dtype=np.float64) - centre) @ axes_3d

    def colours(colors, keep, tint):
        return tint[None] if colors is None else 0.75 * colors[keep] + 0.25 * tint

    ref_keep, src_keep = sample(len(ref), max_points), sample(len(src), max_points)
    ref_s, src_s = ref[ref_keep], src[src_keep]
    fig, axes = plt.subplots(1, 3, figsize=size)
    for ax, moved, name in ((axes[0], src_s, "before"), (axes[1], apply_transform(src_s, estimate), "after (estimate)")):
        ax.scatter(*project(ref_s).T, s=0.3, c=colours(ref_colors, ref_keep, REF_TINT))
        ax.scatter(*project(moved).T, s=0.3, c=colours(src_colors, src_keep, SRC_TINT))
        ax.set_title(name)

    residuals = correspondence_residuals(ref_c, src_c, truth if truth is not None else estimate)
    inlier = residuals < inlier_threshold
    background = "0.8" if ref_colors is None else 0.5 * ref_colors[ref_keep] + 0.5  # pale: the lines stand out
    axes[2].scatter(*project(ref_s).T, s=0.2, c=background)
    # outliers first and thin, inliers over them: a good registration reads green at a glance
    for kind, mask, limit, width in (("outliers", ~inlier, max_outliers, 0.4),
                                     ("inliers", inlier, max_correspondences, 0.8)):
        chosen = np.flatnonzero(mask)[sample(int(mask.sum()), limit)]
        segments = np.stack([project(ref_c[chosen]), project(apply_transform(src_c[chosen], estimate))], axis=1) \
            if len(chosen) else np.zeros((0, 2, 2))
        color = INLIER_COLOR if kind == "inliers" else OUTLIER_COLOR
        axes[2].add_collection(LineCollection(segments, colors=[color], linewidths=width,
                                              zorder=3 if kind == "inliers" else 2,
                                              label=f"{kind} ({len(chosen)} of {int(mask.sum())} drawn)"))
        if kind == "inliers" and len(chosen):
            axes[2].scatter(*project(ref_c[chosen]).T, s=3, c=INLIER_COLOR, zorder=4)
    judge = " under the GT" if truth is not None else ""
    axes[2].set_title(f"{int(inlier.sum())} of {len(inlier)} inliers{judge} (< {inlier_threshold:g} m)")
    axes[2].legend(fontsize=8, loc="upper right")
    for ax in axes:
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xticks([])
        ax.set_yticks([])
    # legend markers in the tints: one point's RGB would say nothing
    tinted = " (RGB, tinted)" if ref_colors is not None or src_colors is not None else ""
    axes[0].legend(handles=[Line2D([], [], ls="", marker="o", color=tint, label=f"{name}{tinted}")
                            for name, tint in (("ref", REF_TINT), ("src", SRC_TINT))], fontsize=8, loc="upper right")
    verdict, color = "", "black"
    if success is not None:
        shown = reason if reason and reason != "ok" else ""
        verdict = "registration succeeded" + (f" ({shown})" if shown else "") if success \
            else f"registration FAILED ({reason or 'no reason given'})"
        color = "darkgreen" if success else "darkred"
    fig.suptitle(": ".join(t for t in (title, verdict) if t), color=color)
    fig.tight_layout()
    return fig


def plot_pair(ref: np.ndarray, src: np.ndarray, estimate: np.ndarray, ref_corr: np.ndarray, src_corr: np.ndarray,
              out_path: str | Path, **options) -> Path:
    """One pair as a PNG; ``options`` as for ``pair_figure``."""
    return save_figure(pair_figure(ref, src, estimate, ref_corr, src_corr, **options), out_path)


def result_figure(result, ref: np.ndarray, src: np.ndarray, **options) -> Figure:
    """``pair_figure`` of a ``coff.register`` result: its correspondences, inliers under its transform
    with its own ``inlier_threshold`` (the count it prints as ``num_inliers``), its success and reason."""
    return pair_figure(ref, src, result.transform, result.ref_corr_points, result.src_corr_points,
                       inlier_threshold=result.inlier_threshold, success=result.success, reason=result.reason,
                       **options)


def plot_result(result, ref: np.ndarray, src: np.ndarray, out_path: str | Path, **options) -> Path:
    """``result_figure`` as a PNG."""
    return save_figure(result_figure(result, ref, src, **options), out_path)


def best_worst_pairs(run: Run, count: int = 2) -> list[tuple[str, int, dict]]:
    """``(kind, rank, pair record)`` of the ``count`` best and ``count`` worst pairs of a run by RMSE:
    ``("best", 1, ...)`` is the smallest. Ranked over every evaluated pair (``transform_rmse_rr``,
    each against its own ground truth; the recall protocol's pairs without it). The two lists never
    share a pair: with fewer than ``2 * count`` pairs the worst get the lower half (one pair: best only)."""
    records = (run.metrics.get("transform_rmse_rr", {}).get("pairs")
               or run.metrics.get(run.rr_protocol or "", {}).get("pairs", []))
    pairs = sorted(records, key=lambda p: (not math.isfinite(p["rmse"]), p["rmse"]))
    num_worst = min(count, len(pairs) // 2)
    num_best = min(count, len(pairs) - num_worst)
    return ([("best", k + 1, p) for k, p in enumerate(pairs[:num_best])]
            + [("worst", k + 1, p) for k, p in enumerate(pairs[::-1][:num_worst])])


def plot_best_worst(run: Run, out_dir: str | Path, count: int = 2) -> list[Path]:
    """``plot_registration`` of ``best_worst_pairs(run, count)`` as
    ``<method>_<benchmark>_{best,worst}_<rank>.png`` in ``out_dir``, titled "best #1", "worst #1", ..."""
    stem = "".join(c if c.isalnum() or c in "-._" else "-" for c in f"{run.method}_{run.benchmark}")
    written = []
    for kind, rank, p in best_worst_pairs(run, count):
        registered = "" if "registered" not in p else (", registered" if p["registered"] else ", not registered")
        title = f"{kind} #{rank}: {run.method} {run.benchmark} {p['scene']} {p['ref']}_{p['src']}: " \
                f"RMSE {p['rmse']:.3f} m, RRE {p['rre']:.2f}°, RTE {p['rte']:.3f} m{registered}"
        written.append(plot_registration(run.pair_path(p["scene"], p["ref"], p["src"]),
                                         Path(out_dir) / f"{stem}_{kind}_{rank}.png", title=title))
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
