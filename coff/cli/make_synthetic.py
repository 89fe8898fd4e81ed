"""``coff make-synthetic``: generate the synthetic ambiguous-geometry RGB-D benchmark
(``coff.data.synthetic``) in the threedmatch layout.

    coff make-synthetic --seed S --out DIR [--size tiny|default|large] [--scenes N] [--val-scenes N]
        [--test-scenes N] [--fragments-per-scene N] [--frames-per-fragment N] [--width W] [--height H]
        [--voxel-size M] [--texel M] [--workers N] [--check] [--no-progress]
"""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``make-synthetic`` subcommand to ``subparsers`` (from ``add_subparsers``)."""
    from coff.data.synthetic.generate import PRESETS

    sizes = "; ".join(f"{name}: {p['scenes']} scenes x {p['fragments_per_scene']} fragments x "
                      f"{p['frames_per_fragment']} frames of {p['width']}x{p['height']}" for name, p in PRESETS.items())
    p = subparsers.add_parser(
        "make-synthetic", help="generate a synthetic RGB-D registration benchmark with ambiguous geometry",
        description="Rooms, corridors and halls of large textured planes with repeated identical objects, scanned "
                    "by a hand-held-like RGB-D camera (rendered with Open3D's RaycastingScene, Kinect-like depth "
                    "noise), fused into 3DMatch-style fragments with per-point colour, written in the threedmatch "
                    "layout with 3DMatch / 3DLoMatch and planar benchmarks and train/val/test splits. The same "
                    f"seed and options give identical files; an interrupted run resumes. Sizes: {sizes}.")
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--out", required=True, metavar="DIR", help="output root")
    p.add_argument("--size", choices=sorted(PRESETS), default="default", help="preset (default: %(default)s)")
    p.add_argument("--scenes", type=int, help="override the preset's number of scenes")
    p.add_argument("--val-scenes", type=int)
    p.add_argument("--test-scenes", type=int)
    p.add_argument("--fragments-per-scene", type=int)
    p.add_argument("--frames-per-fragment", type=int)
    p.add_argument("--width", type=int, help="width of the fused frames (views are always 640x480)")
    p.add_argument("--height", type=int)
    p.add_argument("--voxel-size", type=float, metavar="M", help="TSDF voxel")
    p.add_argument("--texel", type=float, metavar="M", help="texture resolution")
    p.add_argument("--workers", type=int, default=1, help="scenes built in parallel processes (default: %(default)s)")
    p.add_argument("--check", action="store_true",
                   help="afterwards, run the ambiguity check (FPFH+RANSAC planar vs non-planar, colour vs "
                        "point-to-plane ICP) on the test pairs and print it")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from coff.data.synthetic.generate import SyntheticConfig, generate

    config = SyntheticConfig.preset(args.size, seed=args.seed, scenes=args.scenes, val_scenes=args.val_scenes,
                                    test_scenes=args.test_scenes, fragments_per_scene=args.fragments_per_scene,
                                    frames_per_fragment=args.frames_per_fragment, width=args.width, height=args.height,
                                    voxel_size=args.voxel_size, texel=args.texel, workers=args.workers)
    report = generate(args.out, config, progress=not args.no_progress)
    written = sum(s.fragments_written for s in report.scenes)
    total = config.scenes * config.fragments_per_scene
    print(f"{config.scenes} scenes, {written} of {total} fragments written ({total - written} complete already) "
          f"in {report.seconds:.0f} s -> {args.out}")
    for name, count in sorted(report.counts().items()):
        print(f"  {name}.pkl: {count} pairs")
    if args.check:
        from coff.data.synthetic.ambiguity import check_ambiguity

        print(check_ambiguity(args.out, progress=not args.no_progress).summary())
    return 0
