"""``coff extract-pixel-features``: the offline pixel-feature extractor (CoFF stage 1, SPEC 5) over a
folder of fragments, writing OFF's ``cloud_bin_<k>.npz`` (``xyz``, ``img_feats``, ``idx_img_feats_valid``).

    coff extract-pixel-features --fragments DIR --frames DIR [--intrinsics FILE] --out DIR
        [--encoder pri3d_res50unet] [--checkpoint resnet_50_pri3d.pth] [--selector complement]
        [--bn-mode batch_stats|running_stats] [--device cpu|cuda]
"""

from __future__ import annotations

import argparse

from coff.cli.arguments import positive_float, positive_int
import sys


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``extract-pixel-features`` subcommand to ``subparsers`` (from ``add_subparsers``)."""
    p = subparsers.add_parser(
        "extract-pixel-features", help="compute per-point pixel-wise image features for a folder of fragments",
        description="For every cloud_bin_<k>.{pth,ply,npy,npz} with a cloud_bin_<k>.info.txt beside it, encode its "
                    "views (frames [first, last, middle] of the info file), project the points and write "
                    "OUT/<relative path>/cloud_bin_<k>.npz. Existing outputs are skipped.")
    p.add_argument("--fragments", required=True, metavar="DIR", help="folder of fragments (searched recursively)")
    p.add_argument("--frames", required=True, metavar="DIR",
                   help="frames: DIR/<scene>/<seq>/frame-XXXXXX.* (3DMatch image/ layout) or DIR/frame-XXXXXX.* (flat)")
    p.add_argument("--intrinsics", metavar="FILE",
                   help="3x3 camera-intrinsics.txt (default: DIR/<scene>/camera-intrinsics.txt or DIR/camera-intrinsics.txt)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--encoder", metavar="NAME",
                   help="image_encoder plugin (default: the checkpoint's own config, e.g. from coff pretrain-pixel-encoder; "
                        "else pri3d_res50unet)")
    p.add_argument("--checkpoint", metavar="PATH",
                   help="encoder weights (pri3d_res50unet: resnet_50_pri3d.pth), or a packaged CoFF model with its "
                        "encoder written in (coff/weights/coff_mini_synthetic.pth)")
    p.add_argument("--selector", default="complement", metavar="NAME",
                   help="view_selector plugin: complement (3DMatch/IndoorLRS), mean (ScanNet++), random (default: %(default)s)")
    p.add_argument("--bn-mode", choices=("batch_stats", "running_stats"), default=None,
                   help="pri3d_res50unet BatchNorm: batch_stats (official, default) or running_stats")
    p.add_argument("--view-order", choices=("fixed_official", "by_camera_distance"), default="fixed_official")
    p.add_argument("--seed", type=int, default=None, help="random selector: seed its generator once")
    p.add_argument("--no-single-view-quirk", action="store_true",
                   help="random selector: a point seen by exactly one view takes that view's feature (official: "
                        "all ones, SPEC 17.11)")
    p.add_argument("--num-images", type=positive_int, default=3, help="views per fragment, 1-5 (default: %(default)s)")
    p.add_argument("--depth-threshold", type=float, default=0.1, help="depth gate in metres (default: %(default)s)")
    p.add_argument("--voxel-size", type=positive_float, default=None,
                   help="grid-subsample each fragment to this voxel (m) first, e.g. for a coarser model")
    p.add_argument("--overwrite", action="store_true", help="recompute fragments whose output exists")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    if args.no_single_view_quirk and args.selector != "random":
        print(f"error: --no-single-view-quirk is an option of the random selector, not of {args.selector!r}",
              file=sys.stderr)
        return 2
    from pathlib import Path

    for option, path in (("--fragments", args.fragments), ("--frames", args.frames)):  # before the encoder loads
        if not Path(path).is_dir():
            raise FileNotFoundError(f"{option} {path}: folder not found")
    for option, path in (("--checkpoint", args.checkpoint), ("--intrinsics", args.intrinsics)):
        if path is not None and not Path(path).is_file():
            raise FileNotFoundError(f"{option} {path}: no such file")
    import coff.cross_modal.view_selectors  # noqa: F401  (registers the view selectors)
    import coff.image_encoders.res50unet  # noqa: F401  (registers the encoders)
    import coff.image_encoders.small_unet  # noqa: F401
    from coff.cross_modal.pixel_features import extract_folder
    from coff.registry import build

    from coff.checkpoints import embedded_config

    saved = embedded_config(args.checkpoint) if args.checkpoint else None
    if saved and isinstance(saved.get("pixel_encoder"), dict):  # a packaged model: the encoder written into it
        saved = saved["pixel_encoder"]
    if saved and args.encoder in (None, saved.get("name")):
        encoder_config = dict(saved)  # widths etc. as pre-trained
    else:
        encoder_config = {"name": args.encoder or "pri3d_res50unet"}
    if args.checkpoint:
        encoder_config["checkpoint"] = args.checkpoint
    if args.bn_mode is not None:
        encoder_config["bn_mode"] = args.bn_mode
    encoder = build("image_encoder", encoder_config)
    report = getattr(encoder, "load_report", None)
    if report is not None:
        print(report.summary())
    if not args.checkpoint:
        print(f"warning: no --checkpoint; the {encoder_config['name']} encoder has random weights", file=sys.stderr)
    encoder.to(args.device).eval()

    selector_config = {"name": args.selector, "view_order": args.view_order}
    if args.seed is not None:
        selector_config["seed"] = args.seed
    if args.no_single_view_quirk:
        selector_config["official_single_view_quirk"] = False
    selector = build("view_selector", selector_config)

    summaries = extract_folder(args.fragments, args.frames, args.intrinsics, args.out, encoder, selector,
                               num_images=args.num_images, depth_threshold=args.depth_threshold,
                               voxel_size=args.voxel_size, overwrite=args.overwrite)
    written = [s for s in summaries if s["status"] == "written"]
    print(f"{len(written)} fragments written, {len(summaries) - len(written)} skipped (output exists) -> {args.out}")
    for s in written:
        note = f"; frames seeing no point: {s['frames_seeing_no_point']}" if s["frames_seeing_no_point"] else ""
        print(f"  {s['out']}: {s['num_points']} points, {100 * s['coverage']:.1f} % with a pixel feature{note}")
    return 0
