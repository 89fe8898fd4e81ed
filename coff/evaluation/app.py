"""``coff eval`` as a job of the ``eval`` config (``coff/conf/eval.yaml``: the ``register`` config's
pipeline, a dataset plugin and the keys below), run in this process or as a Hydra app that sweeps::

    coff eval dataset=threedmatch dataset.root=data/3DMatch out=runs/fpfh
    coff eval -m dataset=threedmatch checkpoint=A.pth,B.pth model.select=all_valid,oracle_gt \\
        dataset.benchmark=3DMatch,3DLoMatch out=runs/sweep        # one job per combination: runs/sweep/<n>_<keys>/

Keys (besides the pipeline's ``model=``, its stages, ``checkpoint``, ``device`` and the dataset's
``dataset.KEY``): ``out``, ``benchmark``, ``method``, ``limit``, ``quiet``, ``reuse`` and ``subsets``
(``EvalSettings``).
A job writes what ``evaluate`` writes and ``config/<benchmark>.yaml`` (the resolved config) into its
folder and resumes there. Every job of a sweep is composed and checked (keys, values, the dataset and
its subset, the checkpoint's config) before the first one runs, so a bad value fails in one line.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf

from coff.config import ConfigError


@dataclass(frozen=True)
class EvalSettings:
    """The ``eval`` config's own keys, checked: ``out`` (the results folder; a sweep's job gets its
    own folder below it), ``benchmark`` (name of the outputs; default the dataset's, with its
    subset's label), ``method`` (summary row label; default from the model and the checkpoint, or the
    reused run's), ``limit`` (only the first N pairs), ``quiet`` (no per-pair lines), ``reuse`` (a
    run folder whose per-pair results are scored instead of running the model, ``coff.evaluation.reuse``),
    ``subsets`` (name -> ``dataset.subset`` keys added to the job's own: after the run, those pairs are
    scored again from its results as benchmark ``<benchmark>_<name>``, e.g. ``planar: {planar_min: 0.7}``)."""

    out: Path
    benchmark: str | None
    method: str | None
    limit: int | None
    quiet: bool
    reuse: Path | None
    subsets: dict[str, dict[str, Any]]

    @classmethod
    def from_config(cls, cfg: DictConfig, out: str | Path | None = None) -> EvalSettings:
        """From the composed config (``out``: the job's folder, instead of ``cfg.out``)."""
        def text(key: str) -> str | None:
            value = cfg.get(key)
            if value is not None and (isinstance(value, bool) or not isinstance(value, (str, int))):
                raise ConfigError(f"{key}: expected a name, got {value!r}")
            return None if value is None else str(value)

        limit, quiet, reuse = cfg.get("limit"), cfg.get("quiet"), cfg.get("reuse")
        if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
            raise ConfigError(f"limit: expected an integer >= 1 or null, got {limit!r}")
        if not isinstance(quiet, bool):
            raise ConfigError(f"quiet: expected true or false, got {quiet!r}")
        if reuse is not None and not (Path(str(reuse)) / "features").is_dir():
            raise ConfigError(f"reuse={reuse}: not the folder of a coff eval run (it has no features/ folder)")
        out = text("out") if out is None else str(out)
        if not out:
            raise ConfigError("out: expected the results folder, got nothing")
        subsets = OmegaConf.to_container(cfg.subsets, resolve=True) if cfg.get("subsets") is not None else {}
        if not isinstance(subsets, dict) or not all(isinstance(keys, dict) for keys in subsets.values()):
            raise ConfigError(f"subsets: expected NAME: {{planar_min: 0.7, ...}} entries (dataset.subset keys), "
                              f"got {subsets!r}")
        return cls(Path(out), text("benchmark"), text("method"), limit, quiet,
                   None if reuse is None else Path(str(reuse)), {str(name): keys for name, keys in subsets.items()})


@dataclass
class EvalJob:
    """One composed and checked job: its config, settings and dataset (built: its pairs are known), and
    the config and dataset of each of its ``subsets``."""

    cfg: DictConfig
    settings: EvalSettings
    dataset: Any
    subsets: dict[str, tuple[DictConfig, Any]]


def _parsed(overrides: Sequence[str]) -> list:
    """Hydra's parse of the overrides (``hydra.*`` ones left out), its errors in one line."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from coff.config import one_line

    try:
        return OverridesParser.create().parse_overrides([o for o in overrides if not o.startswith("hydra.")])
    except Exception as exc:  # noqa: BLE001 - Hydra's parse errors have no common user-facing type
        raise ConfigError(f"overrides {list(overrides)}: {one_line(str(exc))}") from None


def _checkpoint_override(overrides: Sequence[str]) -> str | None:
    """The value of the last ``checkpoint=`` override (as Hydra reads it: quotes removed)."""
    values = [o.value() for o in _parsed(overrides) if o.key_or_group == "checkpoint"]
    return None if not values or values[-1] is None else str(values[-1])


def row_overrides(cfg: DictConfig) -> list[str]:
    """The overrides of row ``cfg.row`` of ``cfg.rows`` (a table config, ``coff/conf/table``), their
    interpolations (``checkpoint=${checkpoints.coff}``) resolved."""
    import re

    rows = cfg.get("rows") or {}
    if cfg.row not in rows:
        raise ConfigError(f"row={cfg.row}: not a row of this config (rows: {', '.join(map(str, rows)) or 'none'})")
    raw = OmegaConf.to_container(rows[cfg.row], resolve=False)
    for key in re.findall(r"\$\{([^}]+)\}", " ".join(map(str, raw))):
        parent, _, leaf = key.rpartition(".")
        node = OmegaConf.select(cfg, parent) if parent else cfg
        if isinstance(node, DictConfig) and leaf in node.keys() and OmegaConf.is_missing(node, leaf):
            raise ConfigError(f"row {cfg.row} needs {key}: give it on the command line ({key}=PATH)")
    return [str(override) for override in rows[cfg.row]]


def prepare_job(overrides: Sequence[str], out: str | Path | None = None) -> EvalJob:
    """Compose the ``eval`` config with ``overrides`` (a checkpoint's own model config wins unless
    overridden, as in ``coff register``: ``coff.api.pipeline_config``), check it and build the dataset
    (its metadata and subset); nothing heavy (no weights, no pair) is loaded. ``out``: the job's folder."""
    from coff.api import build_dataset, check_dataset_config, pipeline_config, uses_images
    from coff.registry import check_config

    overrides = [o for o in overrides if not o.startswith("hydra.")]
    cfg = pipeline_config(overrides, _checkpoint_override(overrides), config_name="eval")
    if cfg.get("row") is not None:  # a table config's row: its overrides, as if given before the command line's
        row = row_overrides(cfg)
        given = {o.key_or_group: o.input_line for o in _parsed(overrides)}
        clashes = [(o.input_line, given[o.key_or_group]) for o in _parsed(row) if o.key_or_group in given]
        if clashes:  # the command line would silently replace what the table says this row is
            mine, theirs = clashes[0]
            raise ConfigError(f"row {cfg.row} sets {mine} and the command line sets {theirs}: give the table's own keys "
                              f"instead (its checkpoints.* / roots.*), or leave the row's keys alone")
        overrides = [*row, *overrides]
        cfg = pipeline_config(overrides, _checkpoint_override(overrides), config_name="eval")
        cfg.rows = {str(cfg.row): row}  # the other rows may name checkpoints this job was not given
        if cfg.get("method") is None:
            cfg.method = str(cfg.row)
    settings = EvalSettings.from_config(cfg, out)
    cfg.out = str(settings.out)
    if str(cfg.device).split(":")[0] not in ("cpu", "cuda"):
        raise ConfigError(f"device: expected cpu or cuda, got {cfg.device!r}")
    check_dataset_config(cfg)
    check_config("model", cfg.model)
    images = uses_images(cfg.model)
    subsets = {}
    for name, keys in settings.subsets.items():
        derived = cfg.copy()
        derived.dataset.subset = {**OmegaConf.to_container(cfg.dataset.get("subset") or {}, resolve=True), **keys}
        subsets[name] = derived, build_dataset(derived, overrides, images)
    return EvalJob(cfg, settings, build_dataset(cfg, overrides, images), subsets)


def default_method(cfg: DictConfig) -> str:
    """Model name, ``[select]`` of CoFF models, ``@<checkpoint stem>``."""
    checkpoint = cfg.get("checkpoint")
    return "".join([str(cfg.model.name), f"[{cfg.model.select}]" if "select" in cfg.model else "",
                    f"@{Path(checkpoint).stem}" if checkpoint else ""])


def run_job(job: EvalJob) -> list:
    """Run (or, with ``reuse``, score) the job, then score its ``subsets`` from its own results, and
    write the resolved config of each; their ``EvaluationReport``s, the job's first."""
    from coff.api import build_pipeline, resolve_device
    from coff.evaluation import evaluate
    from coff.evaluation.evaluate import default_benchmark
    from coff.evaluation.reuse import score_from_run
    from coff.utils.atomic import atomic_write_text

    cfg, settings = job.cfg, job.settings
    benchmark = settings.benchmark or default_benchmark(job.dataset)
    if settings.reuse is not None:
        report = score_from_run(settings.reuse, job.dataset, settings.out, benchmark=benchmark, method=settings.method,
                                limit=settings.limit)
    else:
        model = build_pipeline(cfg, resolve_device(cfg.device))
        report = evaluate(model, job.dataset, settings.out, benchmark=benchmark,
                          method=settings.method or default_method(cfg), limit=settings.limit,
                          progress=not settings.quiet)
    # a reused run's pairs stay in that run; a run's own are in its folder, under the name it gave them
    source_run, source = (settings.reuse, None) if settings.reuse is not None else (settings.out, report.benchmark)
    scored = [(cfg, report)]
    for name, (subset_cfg, dataset) in job.subsets.items():
        scored.append((subset_cfg, score_from_run(source_run, dataset, settings.out, method=report.method,
                                                  benchmark=f"{report.benchmark}_{name}", source=source)))
    for each_cfg, each in scored:  # each row's own config: a subset's names its dataset.subset
        atomic_write_text(settings.out / "config" / f"{each.benchmark}.yaml", OmegaConf.to_yaml(each_cfg, resolve=True))
    return [each for _, each in scored]


def print_report(job: EvalJob, reports: Sequence) -> None:
    from coff.metrics import markdown_table

    report = reports[0]
    if job.settings.reuse is not None:
        print(f"{report.num_pairs} pairs scored from the results in {job.settings.reuse} -> {report.out_dir}")
    else:
        print(f"{report.num_pairs} pairs ({report.num_run} run now, {report.num_skipped} already done) -> "
              f"{report.out_dir}")
    print(markdown_table([each.summary for each in reports]), end="")


def sweep_jobs(overrides: Sequence[str]) -> list[list[str]]:
    """The override lists of the jobs a sweep runs (every combination of the comma-separated values,
    in Hydra's order), the config's own ``hydra.sweeper.params`` (a table config's) first, as Hydra does."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.errors import HydraException

    from coff.config import compose

    parsed = _parsed(overrides)
    single = [o.input_line for o in parsed if not o.is_sweep_override()]
    params = compose("eval", single, return_hydra_config=True).hydra.sweeper.get("params") or {}
    given = {o.key_or_group for o in parsed}
    overrides = [*(f"{key}={value}" for key, value in params.items() if key not in given), *overrides]
    try:
        (jobs,) = BasicSweeper.split_arguments(_parsed(overrides), None)
    except HydraException as exc:  # a sweep the basic sweeper cannot run (a range, an interval)
        raise ConfigError(f"sweep {list(overrides)}: {exc}") from None
    return jobs


def check_sweep(overrides: Sequence[str]) -> int:
    """Compose and check every job of the sweep (``prepare_job``); the number of jobs. The message of
    a bad job names its overrides."""
    from coff.cli.main import USER_ERRORS

    jobs = sweep_jobs(overrides)
    for number, job in enumerate(jobs):
        try:
            prepare_job(job, out=".")
        except USER_ERRORS as exc:
            if len(jobs) == 1:
                raise
            raise ConfigError(f"job {number} of the sweep ({' '.join(job)}): {exc}") from None
    return len(jobs)


def launch(overrides: Sequence[str], multirun: bool) -> None:
    """Run the job(s) as the Hydra app (``multirun``: one folder per job), once every job is checked."""
    # Hydra composes each job's config itself before ``main`` composes it again with the checkpoint's
    # own model config: `++` lets a model.KEY override pass the preset, which may lack that key
    overrides = [f"++{o}" if o.startswith("model.") else o for o in overrides]
    check_sweep(overrides)
    sys.argv = ["coff eval", *(["--multirun"] if multirun else []), *overrides]
    main()


@hydra.main(version_base=None, config_path="../conf", config_name="eval")
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    import warnings

    from coff.cli.main import USER_ERRORS, one_line_warning

    warnings.formatwarning = one_line_warning  # a launcher's worker process has not run coff's main
    hydra_config = HydraConfig.get()
    try:
        job = prepare_job(list(hydra_config.overrides.task), out=hydra_config.runtime.output_dir)
        reports = run_job(job)
    except USER_ERRORS as exc:  # one line, as the other commands (Hydra would print a traceback)
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    print_report(job, reports)
