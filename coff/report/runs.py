"""Find and read what ``coff report`` reports, anywhere below the folders it is given:

* an evaluated run: a ``coff eval`` folder (``summary.json``, ``metrics/<benchmark>.json``,
  ``config/<benchmark>.yaml``, ``features/<benchmark>/...``), one ``EvaluatedBenchmark`` per row of
  its ``summary.json``;
* a training run: a ``coff train`` folder (``logs/version_*/metrics.csv`` of the CSV logger, the
  resolved ``config.yaml`` or Hydra's ``.hydra/config.yaml``, ``metrics.json``, ``model.pth``).

Hydra sweeps need nothing of their own: their numbered job folders are found by the same walk.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from coff.evaluation.evaluate import pair_path
from coff.tools.training_curves import read_curves

#: The logged ``train/<key>_step`` values read from a training run.
TRAINING_KEYS = ("loss", "coarse", "feat_spread", "pir")

# Folders inside a run that hold its outputs, never another run: not walked (features/ holds a file per pair).
_RUN_CONTENTS = {"features", "registration", "metrics", "config", "checkpoints", "logs", "tensorboard"}
_LOG_TIME = re.compile(r"^\[(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3})\]")


@dataclass(frozen=True)
class EvaluatedBenchmark:
    """One (method, benchmark) row of a ``coff eval`` folder and what the folder keeps about it.

    ``summary``: the ``summary.json`` row as written; ``config``: the flattened resolved config the
    row ran with (None when the folder has none for it); ``metrics``: the per-pair records of
    ``metrics/<benchmark>.json`` (None when missing or overwritten by another method's run);
    ``pair_seconds``: each pair's recorded compute time (data preparation + model, from its npz;
    None when a pair's npz or its times are missing); ``wall_seconds``: the wall time of the
    ``coff eval`` call that wrote the metrics, when that call ran every pair itself (None for a
    resumed or shared run, a subset scored from another run, or a folder written before it was
    recorded)."""

    run_dir: Path
    summary: dict[str, Any]
    config: dict[str, str] | None
    config_path: Path | None
    metrics: dict[str, Any] | None
    pair_seconds: tuple[float, ...] | None
    wall_seconds: float | None = None

    @property
    def method(self) -> str:
        return str(self.summary["method"])

    @property
    def benchmark(self) -> str:
        return str(self.summary["benchmark"])


@dataclass(frozen=True)
class TrainingRun:
    """A ``coff train`` folder: its flattened resolved config (None without one), the logged step
    values (step -> {key: value}, ``TRAINING_KEYS``), whether it finished (``model.pth`` written)
    and the seconds between the first and last line of its ``app.log`` (None without one)."""

    run_dir: Path
    config: dict[str, str] | None
    config_path: Path | None
    curves: dict[int, dict[str, float]]
    finished: bool
    wall_seconds: float | None


@dataclass(frozen=True)
class FoundRuns:
    evaluated: list[EvaluatedBenchmark]
    training: list[TrainingRun]


def find_runs(folders: Sequence[str | Path]) -> FoundRuns:
    """Every evaluated and training run below ``folders``, in the order given (each folder walked in
    name order); a folder given twice, or inside another given one, counts once. A folder that
    does not exist, or below which nothing is reportable, is an error naming it."""
    evaluated, training, seen = [], [], set()
    for folder in map(Path, folders):
        if not folder.is_dir():
            raise FileNotFoundError(f"{folder}: no such folder")
        found = 0
        for run_dir, kind in _walk(folder):
            found += 1
            if run_dir.resolve() in seen:
                continue
            seen.add(run_dir.resolve())
            if kind == "eval":
                evaluated += read_evaluated(run_dir)
            else:
                training.append(read_training(run_dir))
        if not found:
            raise ValueError(f"{folder}: nothing to report below it: no coff eval folder (summary.json) and no "
                             f"coff train folder (logs/version_*/metrics.csv)")
    return FoundRuns(evaluated, training)


def _walk(top: Path) -> Iterator[tuple[Path, str]]:
    for dirpath, dirnames, filenames in os.walk(top):
        folder = Path(dirpath)
        trained = any(folder.glob("logs/version_*/metrics.csv"))
        kind = "eval" if "summary.json" in filenames else "train" if trained else None
        if kind is not None:
            yield folder, kind
            dirnames.clear()  # a run holds no other run
        else:
            dirnames[:] = sorted(d for d in dirnames if d not in _RUN_CONTENTS and not d.startswith("."))


def read_evaluated(run_dir: Path) -> list[EvaluatedBenchmark]:
    """The rows of ``run_dir/summary.json``, each with its config, per-pair metrics and times."""
    path = run_dir / "summary.json"
    rows = _read_json(path).get("rows")
    if not isinstance(rows, list) or not all(isinstance(r, Mapping) and {"method", "benchmark"} <= r.keys()
                                             for r in rows):
        raise ValueError(f"{path}: expected {{\"rows\": [{{\"method\": ..., \"benchmark\": ..., ...}}, ...]}} "
                         f"as coff eval writes it")
    # metrics/<benchmark>.json (and config/<benchmark>.yaml beside it) hold the last method evaluated on the benchmark
    metrics, walls = {}, {}
    for metrics_path in sorted((run_dir / "metrics").glob("*.json")):
        data = _read_json(metrics_path)
        metrics[(data.get("method"), data.get("benchmark"))] = data.get("metrics")
        if data.get("wall_seconds") is not None and data.get("pairs_run") == data.get("summary", {}).get("num_pairs"):
            walls[(data.get("method"), data.get("benchmark"))] = float(data["wall_seconds"])
    found = []
    for row in rows:
        key = (row["method"], row["benchmark"])
        candidates = [run_dir / "config" / f"{row['benchmark']}.yaml"] if key in metrics else []
        candidates += [run_dir / "config.yaml", run_dir / ".hydra" / "config.yaml"]
        config_path = next((p for p in candidates if p.is_file()), None)
        found.append(EvaluatedBenchmark(run_dir, dict(row), None if config_path is None else read_config(config_path),
                                        config_path, metrics.get(key),
                                        _pair_seconds(run_dir, str(row["benchmark"]), metrics.get(key)), walls.get(key)))
    return found


def _pair_seconds(run_dir: Path, benchmark: str, metrics: Mapping[str, Any] | None) -> tuple[float, ...] | None:
    pairs = next((metrics[name]["pairs"] for name in ("fmr_ir", "transform_rmse_rr") if name in (metrics or {})), None)
    if not pairs:
        return None
    seconds = []
    for pair in pairs:
        path = pair_path(run_dir, benchmark, pair["scene"], pair["ref"], pair["src"])
        if not path.is_file():
            return None
        with np.load(path, allow_pickle=False) as archive:
            if not {"time_data_s", "time_model_s"} <= set(archive.files):
                return None
            seconds.append(float(archive["time_data_s"]) + float(archive["time_model_s"]))
    return tuple(seconds)


def read_training(run_dir: Path) -> TrainingRun:
    """A ``coff train`` folder (see ``TrainingRun``)."""
    config_path = next((p for p in (run_dir / "config.yaml", run_dir / ".hydra" / "config.yaml") if p.is_file()), None)
    return TrainingRun(run_dir, None if config_path is None else read_config(config_path), config_path,
                       read_curves(run_dir, list(TRAINING_KEYS)), (run_dir / "model.pth").is_file(),
                       _log_span(run_dir / "app.log"))


def _log_span(path: Path) -> float | None:
    if not path.is_file():
        return None
    times = [datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f")
             for m in map(_LOG_TIME.match, path.read_text(errors="replace").splitlines()) if m]
    return (times[-1] - times[0]).total_seconds() if times else None


def read_config(path: Path) -> dict[str, str]:
    """The config at ``path`` flattened to {dotted key: value as text}, interpolations resolved
    where they can be (Hydra's own, such as ``${hydra:...}``, cannot outside a Hydra app)."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    try:
        config = OmegaConf.load(path)
    except Exception as exc:  # yaml's and OmegaConf's parse errors share no base class
        raise ValueError(f"{path}: not a YAML config ({exc})") from None
    try:
        tree = OmegaConf.to_container(config, resolve=True)
    except OmegaConfBaseException:
        tree = OmegaConf.to_container(config, resolve=False)
    if not isinstance(tree, dict):
        raise ValueError(f"{path}: expected a mapping of config keys, found a {type(tree).__name__}")
    return flatten(tree)


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """{"a": {"b": 1, "c": [2, 3]}} -> {"a.b": "1", "a.c": "[2, 3]"} (strings as they are, other
    values as JSON)."""
    flat = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            flat.update(flatten(value, name + "."))
        else:
            flat[name] = value if isinstance(value, str) else json.dumps(value)
    return flat


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object, found a {type(data).__name__}")
    return data
