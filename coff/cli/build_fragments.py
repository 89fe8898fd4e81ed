"""``coff build-fragments``: RGB-D frames -> 3DMatch-style fragments, views and benchmark files
(``coff.data.fragments``; SPEC 2.1, 2.4b).

    coff build-fragments FRAMES_DIR OUT_DIR [--intrinsics FILE] [--frames-per-fragment 50]
        [--scene NAME] [--split test|train|val] [--layout auto|3dmatch|tum] [--depth-scale S]
        [--voxel-size 0.006] [--truncation 0.03] [--volume-origin X Y Z] [--volume-dims NX NY NZ]
        [--depth-max 6] [--min-weight 1] [--downsample first|mean|none] [--downsample-voxel 0.025]
        [--no-color] [--format npz|ply] [--fragments K ...] [--planar] [--overwrite] [--quiet]
"""

from __future__ import annotations

import argparse

from coff.cli.arguments import positive_float, positive_int


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``build-fragments`` subcommand to ``subparsers`` (from ``add_subparsers``)."""
    p = subparsers.add_parser(
        "build-fragments", help="fuse RGB-D frames into 3DMatch-style fragments (threedmatch layout)",
        description="Fragment k = TSDF fusion of frames n*k .. n*k+n-1 (n = --frames-per-fragment) in the camera frame "
                    "of its first frame, with 3DMatch's recipe by default (SPEC 2.4b). Writes OUT_DIR/data/<split>/"
                    "<scene>/cloud_bin_<k>.npz (xyz, rgb) and .info.txt, the views [first, last, middle] under "
                    "OUT_DIR/image/<scene>/<seq>/, the split file, the metadata pkl and (test split) the 3DMatch / "
                    "3DLoMatch benchmark folders. Complete fragments are skipped, so an interrupted run resumes.")
    p.add_argument("frames_dir", metavar="FRAMES_DIR",
                   help="3DMatch/7-Scenes frames (frame-XXXXXX.*), a scene folder of seq-* folders, or a TUM RGB-D folder")
    p.add_argument("out_dir", metavar="OUT_DIR", help="output root (threedmatch layout)")
    p.add_argument("--intrinsics", metavar="FILE",
                   help="3x3 camera-intrinsics.txt (default: FRAMES_DIR/camera-intrinsics.txt or the one above it)")
    p.add_argument("--frames-per-fragment", type=positive_int, default=50, metavar="N", help="default: %(default)s")
    p.add_argument("--scene", help="scene name (default: the folder name; a seq-* folder's parent)")
    p.add_argument("--split", choices=("test", "train", "val"), default="test",
                   help="test: data/test + benchmark folders; train/val: data/train + <split>.pkl (default: %(default)s)")
    p.add_argument("--layout", choices=("auto", "3dmatch", "tum"), default="auto")
    p.add_argument("--depth-scale", type=positive_float, metavar="S",
                   help="depth units per metre (default: 1000, TUM: 5000)")
    p.add_argument("--voxel-size", type=positive_float, default=0.006, metavar="M", help="TSDF voxel (default: %(default)s)")
    p.add_argument("--truncation", type=positive_float, default=0.03, metavar="M", help="default: %(default)s")
    p.add_argument("--volume-origin", type=float, nargs=3, default=(-1.5, -1.5, 0.5), metavar=("X", "Y", "Z"),
                   help="voxel (0,0,0) in the first camera's frame (default: -1.5 -1.5 0.5)")
    p.add_argument("--volume-dims", type=int, nargs=3, default=(500, 500, 500), metavar=("NX", "NY", "NZ"),
                   help="voxels per axis (default: 500 500 500)")
    p.add_argument("--depth-max", type=positive_float, default=6.0, metavar="M", help="ignore depth beyond (default: %(default)s)")
    p.add_argument("--min-weight", type=float, default=1.0,
                   help="keep voxels with more observations than this (default: %(default)s)")
    p.add_argument("--downsample", choices=("first", "mean", "none"), default="first",
                   help="first: first point per cell (Predator's 3DMatch files, default); mean: Open3D voxel_down_sample")
    p.add_argument("--downsample-voxel", type=positive_float, default=0.025, metavar="M", help="default: %(default)s")
    p.add_argument("--no-color", action="store_true", help="do not fuse colour (no rgb in the npz; faster)")
    p.add_argument("--format", choices=("npz", "ply"), default="npz", help="fragment files (default: %(default)s)")
    p.add_argument("--fragments", type=int, nargs="+", metavar="K", help="build only these fragment indices")
    p.add_argument("--planar", action="store_true",
                   help="add planar scores (SPEC 13) to the pkl entries and write the planar benchmark subsets")
    p.add_argument("--overwrite", action="store_true", help="rebuild fragments that are complete")
    p.add_argument("--quiet", "--no-progress", dest="quiet", action="store_true",
                   help="no progress lines on stderr (by default: at most one every 2 s, e.g. "
                        "'fragment 3/60 (cloud_bin_2): fusing frame 40/50')")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from coff.data.fragments.build import build_fragments
    from coff.data.fragments.fusion import FragmentRecipe, TSDFRecipe
    from coff.data.fragments.pairs import PairRules

    recipe = FragmentRecipe(
        frames_per_fragment=args.frames_per_fragment,
        tsdf=TSDFRecipe(voxel_size=args.voxel_size, truncation=args.truncation, origin=tuple(args.volume_origin),
                        dims=tuple(args.volume_dims), depth_max=args.depth_max, min_weight=args.min_weight),
        downsample=args.downsample, downsample_voxel=args.downsample_voxel, color=not args.no_color)
    summary = build_fragments(args.frames_dir, args.out_dir, scene=args.scene, split=args.split,
                              intrinsics=args.intrinsics, depth_scale=args.depth_scale, layout=args.layout,
                              recipe=recipe, fmt=args.format, fragments=args.fragments, overwrite=args.overwrite,
                              planar=args.planar, progress=not args.quiet)
    print(f"scene {summary.scene}: {len(summary.written)} fragments written, {len(summary.skipped)} skipped "
          f"(complete) -> {summary.root}")
    for k, seconds in summary.written.items():
        print(f"  cloud_bin_{k}: {seconds:.1f} s")
    counts = {}
    for pair in summary.pairs:
        name = PairRules().benchmark(pair["overlap"])
        counts[name] = counts.get(name, 0) + 1
    print(f"  pairs with overlap >= 0.1: {len(summary.pairs)} "
          f"({', '.join(f'{k} {v}' for k, v in sorted(counts.items())) or 'none'})")
    return 0
