"""``coff eval`` (run a model over a dataset and score it, SPEC 11-12) and ``coff plot`` (figures of
evaluated runs)::

    coff eval --dataset threedmatch --out runs/geo [--checkpoint CKPT | checkpoint=CKPT] [--model NAME] [--device cpu|cuda]
        [--benchmark NAME] [--method LABEL] [--limit N] [--quiet] [key=value ...]
    coff plot RESULTS_DIR... --out DIR [--benchmark NAME] [--pairs K]

``key=value`` are overrides of the composed config, the dataset's under ``dataset.``:
``dataset.root=data/3DMatch dataset.benchmark=3DLoMatch model.select=oracle_gt estimator=svd``.
"""

from __future__ import annotations

import argparse

from coff.cli.arguments import positive_int


def add_parser(subparsers) -> None:
    """Add the ``eval`` and ``plot`` subcommands to ``subparsers`` (from ``add_subparsers``)."""
    ev = subparsers.add_parser(
        "eval", help="evaluate a model on a dataset (per-pair npz, est.log, metrics, summary table)",
        description="Run the model on every pair of the dataset and write OUT/features/<benchmark>/<scene>/"
                    "<ref>_<src>.npz, OUT/registration/<benchmark>/<scene>/est.log, OUT/metrics/<benchmark>.json and "
                    "OUT/summary.{md,json}. Pairs already in OUT are not run again.")
    ev.add_argument("--dataset", required=True, help="dataset plugin (config group dataset/): threedmatch, indoorlrs, "
                                                     "scannetpp, folder; set its options as dataset.KEY=VALUE")
    ev.add_argument("--model", help="model config: feature_matching (default), geotransformer, coff, predator, coff_predator")
    ev.add_argument("--checkpoint", help="weights of a learned model (selects model=geotransformer unless --model)")
    ev.add_argument("--out", required=True, metavar="DIR", help="results folder (resumable)")
    ev.add_argument("--device", choices=("cpu", "cuda"), default=None, help="default: the config's device (cpu)")
    ev.add_argument("--benchmark", help="benchmark name of the outputs (default: the dataset's)")
    ev.add_argument("--method", help="label of the summary row (default: model name, CoFF selection, checkpoint name)")
    ev.add_argument("--limit", type=positive_int, help="only the first N pairs")
    ev.add_argument("--quiet", action="store_true", help="no per-pair progress lines")
    ev.add_argument("overrides", nargs="*", metavar="key=value",
                    help="config overrides, e.g. dataset.root=data/3DMatch dataset.benchmark=3DLoMatch model.select=oracle_gt")
    ev.set_defaults(func=run_eval)

    plot = subparsers.add_parser("plot", help="figures of evaluated runs (ECDF, FMR and RR curves, pair pictures)",
                                 description="Plot every run found in the RESULTS_DIR folders written by coff eval.")
    plot.add_argument("results", nargs="+", metavar="RESULTS_DIR")
    plot.add_argument("--out", required=True, metavar="DIR", help="folder for the PNG files")
    plot.add_argument("--benchmark", help="only this benchmark")
    plot.add_argument("--pairs", type=int, default=2, help="best and worst pairs pictured per run (default: %(default)s)")
    plot.set_defaults(func=run_plot)


def run_eval(args: argparse.Namespace) -> int:
    from pathlib import Path

    from omegaconf import OmegaConf

    from coff.api import pipeline_and_dataset
    from coff.evaluation import evaluate
    from coff.metrics import markdown_table
    from coff.utils.atomic import atomic_write_text

    # `checkpoint=PATH` (the Hydra spelling, as `coff train` writes it) is the same as --checkpoint
    given_checkpoints = {o.partition("=")[2] for o in args.overrides if o.partition("=")[0] == "checkpoint"}
    args.overrides = [o for o in args.overrides if o.partition("=")[0] != "checkpoint"]
    if args.checkpoint:
        given_checkpoints.add(args.checkpoint)
    if len(given_checkpoints) > 1:
        raise SystemExit(f"coff eval: two different checkpoints given: {sorted(given_checkpoints)}")
    args.checkpoint = next(iter(given_checkpoints), None)
    overrides = [*([f"model={args.model}"] if args.model else []), *args.overrides]
    cfg, model, dataset = pipeline_and_dataset(args.dataset, overrides, args.checkpoint, args.device)
    method = args.method or "".join([str(cfg.model.name), f"[{cfg.model.select}]" if "select" in cfg.model else "",
                                     f"@{Path(args.checkpoint).stem}" if args.checkpoint else ""])
    report = evaluate(model, dataset, args.out, benchmark=args.benchmark, method=method, limit=args.limit,
                      progress=not args.quiet)
    atomic_write_text(Path(args.out) / "config" / f"{report.benchmark}.yaml", OmegaConf.to_yaml(cfg))
    print(f"{report.num_pairs} pairs ({report.num_run} run now, {report.num_skipped} already done) -> {report.out_dir}")
    print(markdown_table([report.summary]), end="")
    return 0


def run_plot(args: argparse.Namespace) -> int:
    from coff.plotting import plot_all

    for path in plot_all(args.results, args.out, benchmark=args.benchmark, count=args.pairs):
        print(f"wrote {path}")
    return 0
