"""The ``coff`` command line.

    coff register REF SRC [--checkpoint CKPT] [--out OUT.json|OUT.npz] [--device cpu|cuda] [key=value ...]
    coff plugins
    coff extract-pixel-features --fragments DIR --frames DIR --out DIR [...]
    coff planar-subset --root DIR --benchmark NAME [...]
    coff eval [-m] --dataset NAME --out DIR [--checkpoint CKPT] [key=value ...]   (or Hydra style, see coff.cli.evaluate)
    coff plot RESULTS_DIR... --out DIR
    coff report RUN_OR_SWEEP_DIR... --out REPORT.md
    coff train [-m] [experiment=NAME] [key=value ...]   (Hydra app, see coff.training.app)
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from coff.checkpoints.official import CheckpointError
from coff.config import ConfigError
from coff.registry import PluginError

# Errors a user can cause with their input: reported in one line, without a traceback.
USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, PluginError, CheckpointError, ConfigError)


def _register(args: argparse.Namespace) -> int:
    from coff.api import register
    from coff.utils.atomic import atomic_savez, atomic_write_text

    if args.out is not None and Path(args.out).suffix not in (".json", ".npz"):
        raise ConfigError(f"--out {args.out}: the output must end in .json or .npz")
    if args.plot is not None and Path(args.plot).suffix != ".png":
        raise ConfigError(f"--plot {args.plot}: the picture must end in .png")
    for option, path in (("--out", args.out), ("--plot", args.plot)):
        if path is not None:
            check_writable(path, option)
    started = time.perf_counter()

    def progress(message: str) -> None:
        if not args.quiet:
            print(f"[{time.perf_counter() - started:6.1f} s] {message}", file=sys.stderr, flush=True)

    result = register(args.ref, args.src, checkpoint=args.checkpoint, overrides=args.overrides, device=args.device,
                      voxelize=False if args.no_voxelize else None, ref_views=args.ref_views, src_views=args.src_views,
                      progress=progress)
    t = result.transform
    status = "success" if result.success else f"FAILED ({result.reason})"
    print(f"registration {status}  [{result.pipeline}]")
    print(f"  correspondences {result.num_correspondences}, inliers {result.num_inliers} "
          f"(ratio {result.inlier_ratio:.3f}, threshold {result.inlier_threshold:g} m)")
    print(f"  fitness {result.fitness:.3f}, inlier RMSE {result.inlier_rmse:.4f} m, "
          f"time {sum(result.timings.values()):.2f} s")
    for warning in result.warnings:
        print(f"  warning: {warning}")
    for key, value in result.info.items():
        print(f"  {key}: {value:.3f}" if isinstance(value, float) else f"  {key}: {value}")
    print("  transform (maps SRC into REF):")
    for row in t:
        print("    " + " ".join(f"{v: .6f}" for v in row))
    if args.plot is not None:
        from coff.data.io import read_points
        from coff.plotting import plot_result, read_point_colors

        # the summary's threshold, inliers and verdict, and the clouds' own colours where the files have them
        ref_points, src_points = read_points(args.ref), read_points(args.src)
        plot_result(result, ref_points, src_points, args.plot,
                    title=f"{Path(args.src).name} -> {Path(args.ref).name} [{result.pipeline}]",
                    ref_colors=read_point_colors(args.ref, len(ref_points)),
                    src_colors=read_point_colors(args.src, len(src_points)))
        print(f"  wrote {args.plot}")
    if args.out is not None:
        if args.out.endswith(".json"):
            atomic_write_text(args.out, result.to_json() + "\n")
        else:
            atomic_savez(args.out, **result.arrays())
        print(f"  wrote {args.out}")
    return 0


def check_writable(path: str | Path, option: str) -> None:
    """Before any work: ``path``'s folder exists and takes a file (the result is written atomically
    through a temporary file beside it)."""
    import tempfile

    folder = Path(path).absolute().parent
    if not folder.is_dir():
        raise ConfigError(f"{option} {path}: the folder {folder} does not exist")
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise ConfigError(f"{option} {path}: cannot write into {folder} ({exc.strerror})") from None


def _plugins(args: argparse.Namespace) -> int:
    from coff.registry import REGISTRIES

    for kind, reg in REGISTRIES.items():
        names = reg.names()
        print(f"{kind}:")
        if not names:
            print("  (none)")
        for name in names:
            print(f"  {name:<20} {reg.origin(name)}")
    return 0


class OneLineErrorParser(argparse.ArgumentParser):
    """Usage errors in one line (argparse prints the whole usage block first)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineErrorParser(prog="coff", description="Cross-modal point cloud registration (CoFF).",
                                     epilog="coff train [-m] [key=value ...]: train a model (a Hydra app).")
    sub = parser.add_subparsers(dest="command", required=True)

    reg = sub.add_parser("register", help="register SRC onto REF and print the transform (SRC -> REF)")
    reg.add_argument("ref", help="reference cloud (.ply, .pcd, .npy, .npz, .pth)")
    reg.add_argument("src", help="source cloud, to be moved onto REF")
    reg.add_argument("--checkpoint", help="weights of a learned model (selects model=geotransformer unless model= is given)")
    reg.add_argument("--out", help="write the result to OUT.json (summary) or OUT.npz (with correspondences)")
    reg.add_argument("--plot", metavar="PNG", help="write a picture of the registration (before / after, correspondences)")
    reg.add_argument("--device", choices=("cpu", "cuda"), default=None, help="default: the config's device (cpu)")
    reg.add_argument("--no-voxelize", action="store_true", help="use the input points as they are")
    reg.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    reg.add_argument("--ref-views", help="cameras JSON of REF's RGB-D views; with both views and no model chosen, the shipped CoFF model registers them")
    reg.add_argument("--src-views", help="cameras JSON of SRC's RGB-D views")
    reg.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. estimator=svd model=geotransformer")
    reg.set_defaults(func=_register)

    plugins = sub.add_parser("plugins", help="list every registry and its plugins")
    plugins.set_defaults(func=_plugins)

    from coff.cli import (build_fragments, evaluate, extract_pixel_features, make_synthetic, planar_subset,
                          pretrain_pixel_encoder, report)

    for command in (build_fragments, evaluate, extract_pixel_features, make_synthetic, planar_subset,
                    pretrain_pixel_encoder, report):
        command.add_parser(sub)
    return parser


def check_train_overrides(args: list[str]) -> None:
    """Compose the training config from ``coff train``'s overrides first, so that an unknown
    experiment, key or plugin argument is one line (Hydra's own report is a multi-line dump). Sweeps
    (``-m``) and Hydra's flags are left to Hydra."""
    if any(a.startswith("-") for a in args):
        return
    from coff.config import compose
    from coff.registry import check_config

    check_config("model", compose("train", args).model)


def one_line_warning(message, category, filename, lineno, line=None) -> str:
    """``warnings.formatwarning`` of the coff commands: a user reads "warning: <what>", not our source line."""
    return f"warning: {message}\n"


def main(argv: list[str] | None = None) -> int:
    import warnings

    from coff.utils.allocator import keep_freed_memory

    warnings.formatwarning = one_line_warning
    keep_freed_memory()  # the process is ours: large tensors reuse freed memory (a third of a CPU training step)
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["train"]:  # a Hydra app: it parses its own overrides (-m, key=value, --cfg job, ...)
        from coff.training.app import main as train

        try:
            check_train_overrides(argv[1:])
        except USER_ERRORS as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2

        sys.argv = ["coff train", *argv[1:]]
        train()
        return 0
    parser = build_parser()
    # key=value overrides may come before or after options such as --out
    args, extra = parser.parse_known_args(argv)
    unknown = [a for a in extra if a.startswith("-") or "=" not in a or not hasattr(args, "overrides")]
    if unknown:
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    if extra:
        args.overrides = [*args.overrides, *extra]
    try:
        return args.func(args)
    except USER_ERRORS as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
