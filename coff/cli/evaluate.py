"""``coff eval`` (run a model over a dataset and score it, SPEC 11-12) and ``coff plot`` (figures of
evaluated runs)::

    coff eval --dataset threedmatch --out runs/geo [--checkpoint CKPT | checkpoint=CKPT] [--model NAME] [--device cpu|cuda]
        [--benchmark NAME] [--method LABEL] [--limit N] [--quiet] [-m] [key=value ...]
    coff plot RESULTS_DIR... --out DIR [--benchmark NAME] [--pairs K]

``coff eval`` runs a job of the ``eval`` config (``coff/conf/eval.yaml``, ``coff.evaluation.app``);
the options are shorthands of its keys (``--dataset X`` is ``dataset=X``, ``--out D`` is ``out=D``,
``--limit N`` is ``limit=N``, ...), so ``coff eval dataset=threedmatch out=runs/geo`` is the same run.
``key=value`` are overrides of that config, the dataset's under ``dataset.``:
``dataset.root=data/3DMatch dataset.benchmark=3DLoMatch model.select=oracle_gt estimator=svd``.

``-m`` sweeps (a Hydra app): one job per combination of the comma-separated values, each in its own
folder ``OUT/<n>_<keys>/`` (resumable, with its ``config/<benchmark>.yaml``); every job is checked
before the first one runs::

    coff eval -m --dataset threedmatch --out runs/sweep model=coff model.select=all_valid,oracle_gt \
        checkpoint=A.pth,B.pth dataset.benchmark=3DMatch,3DLoMatch

Subsets of the pairs (``coff.data.subset``), named ``<benchmark>_<label>`` unless ``--benchmark``
names them, and their scores from a run that already covers them (``reuse=RUN_DIR``: no pair runs,
``coff.evaluation.reuse``)::

    coff eval --dataset threedmatch --out runs/geo dataset.subset.stride=10          # every 10th pair
    coff eval --dataset threedmatch --out runs/geo dataset.subset.pairs=pairs.txt   # "scene ref src" lines
    coff eval --dataset threedmatch --out runs/geo dataset.subset.planar_min=0.7 reuse=runs/geo
    coff eval --dataset threedmatch --out runs/geo 'subsets={planar: {planar_min: 0.7}, nonplanar: {planar_max: 0.7}}'
        # the run, then its planar / non-planar rows scored from its own results

The results tables of docs/results.md are configs (``coff/conf/table``): their rows (each a list of
overrides), benchmarks and subsets, one job per row and benchmark::

    coff eval -m +table=synthetic dataset.root=MINI checkpoints.coff=C.pth checkpoints.geometry=G.pth out=results/synthetic
    coff report results/synthetic --out synthetic.md
"""

from __future__ import annotations

import argparse
import re

from coff.cli.arguments import positive_int


def add_parser(subparsers) -> None:
    """Add the ``eval`` and ``plot`` subcommands to ``subparsers`` (from ``add_subparsers``)."""
    ev = subparsers.add_parser(
        "eval", help="evaluate a model on a dataset (per-pair npz, est.log, metrics, summary table)",
        description="Run the model on every pair of the dataset and write OUT/features/<benchmark>/<scene>/"
                    "<ref>_<src>.npz, OUT/registration/<benchmark>/<scene>/est.log, OUT/metrics/<benchmark>.json, "
                    "OUT/summary.{md,json} and OUT/config/<benchmark>.yaml. Pairs already in OUT are not run again. "
                    "The options are shorthands of the keys of the eval config (coff/conf/eval.yaml): --dataset X "
                    "is dataset=X, --out D is out=D, and so on.")
    ev.add_argument("--dataset", help="dataset plugin (config group dataset/): threedmatch, indoorlrs, "
                                      "scannetpp, folder; set its options as dataset.KEY=VALUE")
    ev.add_argument("--model", help="model config: feature_matching (default), geotransformer, coff, predator, coff_predator")
    ev.add_argument("--checkpoint", help="weights of a learned model (selects model=geotransformer unless --model)")
    ev.add_argument("--out", metavar="DIR", help="results folder (resumable; default outputs/eval/<time>); with -m the "
                                                 "sweep's folder, one subfolder per job")
    ev.add_argument("--device", choices=("cpu", "cuda"), default=None, help="default: the config's device (cpu)")
    ev.add_argument("--benchmark", help="benchmark name of the outputs (default: the dataset's, with its subset's label)")
    ev.add_argument("--method", help="label of the summary row (default: model name, CoFF selection, checkpoint name)")
    ev.add_argument("--limit", type=positive_int, help="only the first N pairs")
    ev.add_argument("--quiet", action="store_true", help="no per-pair progress lines")
    ev.add_argument("-m", "--multirun", action="store_true",
                    help="sweep: one job per combination of comma-separated values (key=a,b), each in its own folder")
    ev.add_argument("overrides", nargs="*", metavar="key=value",
                    help="config overrides, e.g. dataset.root=data/3DMatch dataset.benchmark=3DLoMatch "
                         "model.select=oracle_gt dataset.subset.planar_min=0.7 reuse=RUN_DIR")
    ev.set_defaults(func=run_eval)

    plot = subparsers.add_parser("plot", help="figures of evaluated runs (ECDF, FMR and RR curves, pair pictures)",
                                 description="Plot every run found in the RESULTS_DIR folders written by coff eval.")
    plot.add_argument("results", nargs="+", metavar="RESULTS_DIR")
    plot.add_argument("--out", required=True, metavar="DIR", help="folder for the PNG files")
    plot.add_argument("--benchmark", help="only this benchmark")
    plot.add_argument("--pairs", type=int, default=2, help="best and worst pairs pictured per run (default: %(default)s)")
    plot.set_defaults(func=run_plot)


def quoted(value: str) -> str:
    """``value`` as a quoted Hydra override value, a string whatever it holds (paths and labels may
    hold ``,``, ``=``, spaces, brackets, or read as a number)."""
    return "'" + re.sub(r"(\\*)('|$)", lambda m: m.group(1) * 2 + ("\\'" if m.group(2) else ""), value) + "'"


def eval_overrides(args: argparse.Namespace) -> list[str]:
    """The ``eval`` config overrides the options stand for, then the given ``key=value`` ones."""
    # `checkpoint=PATH` (the Hydra spelling, as `coff train` writes it) is the same as --checkpoint
    given_checkpoints = {o.partition("=")[2] for o in args.overrides if o.partition("=")[0] == "checkpoint"}
    checkpoints = given_checkpoints | ({args.checkpoint} if args.checkpoint else set())
    if len(checkpoints) > 1:
        raise SystemExit(f"coff eval: two different checkpoints given: {sorted(checkpoints)}")
    choices = {"dataset": args.dataset, "model": args.model, "device": args.device}  # names: no quotes needed
    texts = {"out": args.out, "benchmark": args.benchmark, "method": args.method,
             "checkpoint": None if given_checkpoints else args.checkpoint}
    overrides = [f"{key}={value}" for key, value in choices.items() if value is not None]
    overrides += [f"{key}={quoted(value)}" for key, value in texts.items() if value is not None]
    overrides += [f"limit={args.limit}"] * (args.limit is not None) + ["quiet=true"] * args.quiet
    return [*overrides, *args.overrides]


def run_eval(args: argparse.Namespace) -> int:
    from coff.evaluation.app import launch, prepare_job, print_report, run_job

    overrides = eval_overrides(args)
    if args.multirun or any(o.startswith("hydra.") for o in overrides):
        launch(overrides, args.multirun)
        return 0
    job = prepare_job(overrides)
    print_report(job, run_job(job))
    return 0


def run_plot(args: argparse.Namespace) -> int:
    from coff.plotting import plot_all

    for path in plot_all(args.results, args.out, benchmark=args.benchmark, count=args.pairs):
        print(f"wrote {path}")
    return 0
