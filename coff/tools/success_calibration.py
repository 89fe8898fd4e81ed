"""How far a model's ``success`` flag can be trusted, measured on evaluated runs with ground truth.

    python -m coff.tools.success_calibration RUN_DIR... [--benchmark NAME] [--fit] [--precision 0.98]
    python -m coff.tools.success_calibration SWEEP_DIR --fit-on val      # docs/results.md 5 in one table

Reads the per-pair npz files ``coff eval`` wrote (``RUN_DIR/features/<benchmark>/*/*.npz``) and labels
each pair correct when the 3DMatch criterion holds: the RMSE of the src points under the estimate
against the ground truth, ``sqrt(mean_p |T_gt^-1 T_est p - p|^2)``, is below 0.2 m. It prints the
precision (how many "success" are correct) and recall (how many correct pairs say "success") of the
stored flag, and with ``--fit`` the inlier rule (``min_inliers``, ``min_inlier_ratio`` of the
correspondences within the estimator's inlier threshold) with the highest recall whose precision
reaches ``--precision`` on these runs. Fit on a tuning split (the synthetic ``val`` pairs), then
check the rule on test data; never fit on a test scene.

With ``--fit-on BENCHMARK`` (the folders of a ``coff eval -m`` sweep, e.g. ``+table=calibration``, run
under the rules as they were before), each estimator family's rule (``ransac``; ``lgr``: GeoTransformer
and CoFF together) is fitted on the runs of that benchmark; one row per run with the precision / recall
of the stored flag ("before"), of the family's rule as its config ships it ("now") and of the fitted one.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

RMSE_THRESHOLD = 0.2  # m, the 3DMatch registration criterion
MIN_INLIERS_GRID = (3, 5, 10, 15, 20, 30, 40, 50, 75, 100, 150, 200, 300, 400)
MIN_INLIER_RATIO_GRID = tuple(i / 100 for i in range(51))


@dataclass
class PairEvidence:
    """What the success rule can see of one registered pair, and whether it is right."""

    num_correspondences: int
    num_inliers: int
    flagged: bool
    rmse: float

    @property
    def correct(self) -> bool:
        return self.rmse < RMSE_THRESHOLD

    @property
    def inlier_ratio(self) -> float:
        return self.num_inliers / max(self.num_correspondences, 1)


@dataclass
class FlagQuality:
    """Precision and recall of a success flag against the 3DMatch criterion."""

    pairs: int
    correct: int
    flagged: int
    flagged_correct: int

    @property
    def precision(self) -> float:
        return self.flagged_correct / self.flagged if self.flagged else float("nan")

    @property
    def recall(self) -> float:
        return self.flagged_correct / self.correct if self.correct else float("nan")

    def row(self) -> dict[str, float | int]:
        return {**asdict(self), "precision": self.precision, "recall": self.recall}


def quality(evidence: Sequence[PairEvidence], flags: Sequence[bool] | None = None) -> FlagQuality:
    flags = [e.flagged for e in evidence] if flags is None else list(flags)
    correct = [e.correct for e in evidence]
    return FlagQuality(len(evidence), sum(correct), sum(flags), sum(f and c for f, c in zip(flags, correct)))


def estimator_config(run_dir: Path, benchmark: str) -> dict:
    """The estimator config the run used (from the config ``coff eval`` saved)."""
    from omegaconf import OmegaConf

    config = run_dir / "config" / f"{benchmark}.yaml"
    if not config.is_file():
        raise FileNotFoundError(f"{config}: no saved config, so the run's estimator is unknown")
    return OmegaConf.to_container(OmegaConf.load(config).model.estimator, resolve=True)


def run_benchmarks(run_dir: Path) -> list[str]:
    """The benchmarks a run folder holds (one saved config each)."""
    return sorted(p.stem for p in (run_dir / "config").glob("*.yaml"))


def run_folders(paths: Sequence[str | Path]) -> list[Path]:
    """``paths`` with each sweep folder (``coff eval -m``: no ``config/`` of its own) replaced by its
    jobs' folders."""
    runs = []
    for path in map(Path, paths):
        if (path / "config").is_dir():
            runs.append(path)
            continue
        jobs = sorted(p.parent for p in path.glob("*/config") if p.is_dir())
        if not jobs:
            raise FileNotFoundError(f"{path}: neither a coff eval run (no config/ folder) nor a sweep of them")
        runs += jobs
    return runs


def read_evidence(run_dir: str | Path, benchmark: str, estimator: dict | None = None) -> list[PairEvidence]:
    """The evidence of every pair of ``run_dir``'s ``benchmark``, inliers counted within the inlier
    threshold of the run's estimator (``estimator``: its config, when the caller has read it)."""
    from coff.evaluation.evaluate import features_dir, read_records
    from coff.registry import build

    run_dir = Path(run_dir)
    estimator = estimator_config(run_dir, benchmark) if estimator is None else estimator
    threshold = float(build("estimator", estimator).inlier_threshold)
    records = read_records(features_dir(run_dir, benchmark))
    if not records:
        raise FileNotFoundError(f"{features_dir(run_dir, benchmark)}: no evaluated pairs")
    evidence = []
    for record in records:
        estimate, truth = record.array("estimated_transform"), record.array("transform")
        ref, src = record.array("ref_corr_points").astype(np.float64), record.array("src_corr_points").astype(np.float64)
        residuals = np.linalg.norm(ref - (src @ estimate[:3, :3].T + estimate[:3, 3]), axis=1)
        points = record.array("src_points").astype(np.float64)
        error = np.linalg.inv(truth) @ estimate
        moved = points @ error[:3, :3].T + error[:3, 3]
        rmse = float(np.sqrt(np.mean(np.sum((moved - points) ** 2, axis=1))))
        evidence.append(PairEvidence(len(ref), int(np.count_nonzero(residuals < threshold)),
                                     bool(record.array("registration_success")), rmse))
    return evidence


def with_rule(evidence: Sequence[PairEvidence], min_inliers: int = 0, min_inlier_ratio: float = 0.0) -> list[bool]:
    """The flags the stored ones become under an inlier rule (what the estimator with these
    ``min_inliers`` / ``min_inlier_ratio`` would say: it counts the same inliers)."""
    return [e.flagged and e.num_inliers >= min_inliers and e.inlier_ratio >= min_inlier_ratio for e in evidence]


def fit_rule(evidence: Sequence[PairEvidence], target_precision: float) -> tuple[dict[str, float], FlagQuality] | None:
    """The (min_inliers, min_inlier_ratio) of the grids with the highest recall at ``target_precision``
    (ties: the higher precision, then the lower thresholds, which assume less about the data),
    applied on top of the stored flag. When no rule reaches it with any success left (a pipeline that
    is rarely right on these pairs), the rule that leaves no wrong success with the fewest inliers,
    then the lowest ratio (a share of the correspondences: random agreement grows with their number,
    a share does not); None when even that does not exist."""
    best, safest = None, None
    for min_inliers in MIN_INLIERS_GRID:
        for min_ratio in MIN_INLIER_RATIO_GRID:
            q = quality(evidence, with_rule(evidence, min_inliers, min_ratio))
            rule = {"min_inliers": min_inliers, "min_inlier_ratio": min_ratio}
            if q.flagged and q.precision >= target_precision:
                key = (q.recall, q.precision, -min_inliers, -min_ratio)
                if best is None or key > best[0]:
                    best = (key, rule, q)
            if q.flagged == q.flagged_correct:
                key = (-min_inliers, -min_ratio)
                if safest is None or key > safest[0]:
                    safest = (key, rule, q)
    chosen = best or safest
    return None if chosen is None else (chosen[1], chosen[2])


@dataclass
class EvaluatedRun:
    """One benchmark of one run folder: its estimator family and config, and its pairs' evidence."""

    folder: Path
    benchmark: str
    family: str
    estimator: dict
    evidence: list[PairEvidence]


@dataclass
class FamilyRule:
    """An estimator family's rules: ``shipped``, what its config (``conf/estimator/<family>.yaml``) holds
    now; ``fitted``, the grid's rule searched on top of the fit runs' stored flags, and ``effective``, the
    config it amounts to (the stronger of the runs' own thresholds and the fitted ones)."""

    family: str
    shipped: dict[str, float]
    fitted: dict[str, float] | None
    effective: dict[str, float] | None
    fit_quality: FlagQuality | None
    fit_pairs: int


def shipped_rule(family: str) -> dict[str, float]:
    """``min_inliers`` / ``min_inlier_ratio`` of the estimator config ``family`` as the package ships it."""
    from coff.config import compose

    estimator = compose("register", [f"estimator={family}"]).estimator
    return {"min_inliers": float(estimator.get("min_inliers") or 0),
            "min_inlier_ratio": float(estimator.get("min_inlier_ratio") or 0)}


def calibration_table(runs: Sequence[Path], fit_on: str, target_precision: float) -> tuple[list[dict], list[FamilyRule]]:
    """Each estimator family's rule fitted on the runs of benchmark ``fit_on``, and one row per run and
    benchmark: the quality of its stored flag ("before"), of the family's shipped rule ("now") and of
    the fitted one ("fitted"), each on top of the stored flag (it counts the estimator's own inliers)."""
    evaluated = []
    for run in runs:
        for benchmark in run_benchmarks(run):
            estimator = estimator_config(run, benchmark)
            evaluated.append(EvaluatedRun(run, benchmark, str(estimator["name"]), estimator,
                                          read_evidence(run, benchmark, estimator)))
    rules = {}
    for family in dict.fromkeys(e.family for e in evaluated):
        fit_runs = [e for e in evaluated if e.family == family and e.benchmark == fit_on]
        if not fit_runs:
            raise FileNotFoundError(f"no {fit_on} run of the {family} family to fit its rule on "
                                    f"(runs: {', '.join(dict.fromkeys(str(e.folder) for e in evaluated))})")
        pooled = [pair for e in fit_runs for pair in e.evidence]
        fitted = fit_rule(pooled, target_precision)
        effective = None if fitted is None else {
            key: max([value, *(float(e.estimator.get(key) or 0) for e in fit_runs)]) for key, value in fitted[0].items()}
        rules[family] = FamilyRule(family, shipped_rule(family), fitted and fitted[0], effective,
                                   fitted and fitted[1], len(pooled))
    rows = []
    for e in evaluated:
        rule = rules[e.family]
        fitted = quality(e.evidence, with_rule(e.evidence, **rule.fitted)).row() if rule.fitted else None
        rows.append({"run": str(e.folder), "benchmark": e.benchmark, "family": e.family,
                     "before": quality(e.evidence).row(),
                     "now": quality(e.evidence, with_rule(e.evidence, **rule.shipped)).row(), "fitted": fitted})
    return rows, list(rules.values())


def _precision_recall(row: dict | None) -> str:
    if row is None:
        return "- / -"
    return " / ".join("-" if row[k] != row[k] else f"{row[k]:.3f}" for k in ("precision", "recall"))


def _rule_text(rule: dict[str, float]) -> str:
    return f"min_inliers {int(rule['min_inliers'])}, min_inlier_ratio {rule['min_inlier_ratio']:.2f}"


def print_calibration_table(rows: Sequence[dict], rules: Sequence[FamilyRule], fit_on: str) -> None:
    for rule in rules:
        print(f"{rule.family}: shipped rule {_rule_text(rule.shipped)}; ", end="")
        if rule.effective is None:
            print(f"no rule of the grid reaches the precision on the {rule.fit_pairs} {fit_on} pairs")
            continue
        q = rule.fit_quality
        print(f"fitted {_rule_text(rule.effective)} (on {rule.fit_pairs} {fit_on} pairs: precision / recall "
              f"{_precision_recall(q.row())}, {q.flagged_correct} of {q.flagged} flagged correct, {q.correct} correct)")
    print("| run | benchmark | pairs | correct | \"success\" before | precision / recall before | \"success\" now "
          "| precision / recall now | \"success\" fitted | precision / recall fitted |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    runs = [Path(r["run"]) for r in rows]
    common = Path(os.path.commonpath([str(run.parent) for run in runs])) if runs else Path()
    for r, run in zip(rows, runs):
        cells = [f"{'-' if r[k] is None else r[k]['flagged']} | {_precision_recall(r[k])}" for k in ("before", "now", "fitted")]
        print(f"| {run.relative_to(common)} | {r['benchmark']} | {r['before']['pairs']} | {r['before']['correct']} | "
              + " | ".join(cells) + " |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m coff.tools.success_calibration", description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR", help="folders written by coff eval")
    parser.add_argument("--benchmark", action="append", help="benchmark(s) to read (default: every one in each run)")
    parser.add_argument("--fit", action="store_true", help="search the inlier rule with the best recall at --precision")
    parser.add_argument("--precision", type=float, default=0.98, help="target precision of --fit (default: %(default)s)")
    parser.add_argument("--rule", metavar="MIN_INLIERS,MIN_RATIO",
                        help="measure the stored flags with this inlier rule on top, e.g. 3,0.18 (a model run before "
                             "the rule was set then reads as if run with it)")
    parser.add_argument("--fit-on", metavar="BENCHMARK",
                        help="fit each estimator family's rule on the runs of this benchmark (e.g. val) and show every "
                             "run before / with it (RUN_DIR may be a coff eval -m sweep folder)")
    parser.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = parser.parse_args(argv)

    rule = None
    if args.rule:
        try:
            min_inliers, min_ratio = args.rule.split(",")
            rule = (int(min_inliers), float(min_ratio))
        except ValueError:
            parser.error(f"--rule {args.rule}: expected MIN_INLIERS,MIN_RATIO, e.g. 3,0.18")
    if args.fit_on and (args.fit or rule or args.benchmark):
        parser.error("--fit-on fits and applies the rules itself: leave out --fit, --rule and --benchmark")
    runs = run_folders(args.runs)
    if args.fit_on:
        rows, rules = calibration_table(runs, args.fit_on, args.precision)
        print_calibration_table(rows, rules, args.fit_on)
        if args.json:
            from coff.utils.atomic import atomic_write_text

            document = {"rules": [{"family": r.family, "shipped": r.shipped, "fitted": r.effective,
                                   "fit_pairs": r.fit_pairs} for r in rules],
                        "rows": rows}
            atomic_write_text(args.json, json.dumps(document, indent=2) + "\n")
        return 0
    rows, pooled = [], []
    for run in runs:
        benchmarks = args.benchmark or run_benchmarks(run)
        for benchmark in benchmarks:
            evidence = read_evidence(run, benchmark)
            pooled += evidence
            flags = with_rule(evidence, *rule) if rule else None
            rows.append({"run": str(run), "benchmark": benchmark, **quality(evidence, flags).row()})
    print("| run | benchmark | pairs | correct | flagged | flagged & correct | precision | recall |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['run']} | {r['benchmark']} | {r['pairs']} | {r['correct']} | {r['flagged']} | {r['flagged_correct']} "
              f"| {r['precision']:.3f} | {r['recall']:.3f} |")
    if args.fit:
        fitted = fit_rule(pooled, args.precision)
        if fitted is None:
            print(f"no rule of the grid reaches precision {args.precision} on these {len(pooled)} pairs")
        else:
            rule, q = fitted
            if not q.flagged:
                print(f"no rule of the grid reaches precision {args.precision} with a success left; the one "
                      f"with the fewest inliers, then the lowest ratio, that leaves no wrong success:")
            print(f"rule {rule}: precision {q.precision:.3f}, recall {q.recall:.3f} "
                  f"({q.flagged_correct} of {q.flagged} flagged are correct; {q.correct} correct pairs)")
            rows.append({"fit": rule, **q.row()})
    if args.json:
        from coff.utils.atomic import atomic_write_text

        atomic_write_text(args.json, json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
