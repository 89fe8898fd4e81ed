"""``coff planar-subset``: the planar ("ambiguous geometry") subset of a benchmark in OFF's layout
(SPEC 13), written beside it as ``<benchmark>_planar``.

    coff planar-subset --root data/3DMatch --benchmark 3DLoMatch [--dataset 3dmatch|indoorlrs|scannetpp]
        [--name NAME] [--tau1 0.1] [--tau2 0.7] [--seed 0] [--scores FILE.csv] [--overwrite]
"""

from __future__ import annotations

import argparse

# Per-dataset rules of the official scripts: (tau2, drop pairs with overlap exactly 1, gt.log header ref first)
PRESETS = {"3dmatch": (0.7, False, True), "indoorlrs": (0.8, True, True), "scannetpp": (0.7, False, False)}


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``planar-subset`` subcommand to ``subparsers`` (from ``add_subparsers``)."""
    p = subparsers.add_parser(
        "planar-subset", help="select a benchmark's pairs whose overlap is mostly one plane (SPEC 13)",
        description="Score every pair of ROOT/metadata/BENCHMARK.pkl by the plane-inlier ratio of its overlap "
                    "(seeded RANSAC) and write the pairs with ratio >= tau2 as ROOT/metadata/NAME.pkl and "
                    "ROOT/metadata/benchmarks/NAME/<scene>/gt.log (+ gt.info copied from the benchmark).")
    p.add_argument("--root", required=True, metavar="DIR", help="dataset root holding metadata/ and data/")
    p.add_argument("--benchmark", required=True, help="benchmark name, e.g. 3DMatch, 3DLoMatch, IndoorLRS, ScanNetpp_test")
    p.add_argument("--dataset", choices=tuple(PRESETS), default="3dmatch",
                   help="the official rules: tau2 0.8 and no overlap-1 pairs for indoorlrs, 'src ref' gt.log "
                        "headers for scannetpp (default: %(default)s)")
    p.add_argument("--name", help="subset name (default: BENCHMARK_planar)")
    p.add_argument("--tau1", type=float, default=0.1, help="plane inlier distance in metres (default: %(default)s)")
    p.add_argument("--tau2", type=float, default=None, help="minimum plane-inlier ratio (default: 0.7; 0.8 for indoorlrs)")
    p.add_argument("--overlap-radius", type=float, default=0.1, help="overlap radius in metres (default: %(default)s)")
    p.add_argument("--iterations", type=int, default=1000, help="RANSAC iterations (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="RANSAC seed (default: %(default)s)")
    p.add_argument("--scores", metavar="FILE", help="also write every pair's score to this CSV")
    p.add_argument("--overwrite", action="store_true", help="replace an existing subset of that name")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from coff.data.planar_subset import make_planar_subset
    from coff.utils.atomic import atomic_write_text

    tau2, drop_full_overlap, ref_first = PRESETS[args.dataset]
    result = make_planar_subset(args.root, args.benchmark, name=args.name, tau1=args.tau1,
                                tau2=tau2 if args.tau2 is None else args.tau2, overlap_radius=args.overlap_radius,
                                iterations=args.iterations, seed=args.seed, drop_full_overlap=drop_full_overlap,
                                ref_first=ref_first, overwrite=args.overwrite, progress=True)
    print(f"{result.name}: {len(result.kept)} of {result.num_pairs} pairs are planar")
    for scene, (planar, total) in result.per_scene().items():
        print(f"  {scene}: {planar} / {total}")
    for path in result.written:
        print(f"  wrote {path}")
    if args.scores:
        rows = ["scene,ref,src,score,planar"] + [f"{r['scene']},{r['ref']},{r['src']},{r['score']:.4f},{int(r['planar'])}"
                                                for r in result.scores]
        atomic_write_text(args.scores, "\n".join(rows) + "\n")
        print(f"  wrote {args.scores}")
    return 0
