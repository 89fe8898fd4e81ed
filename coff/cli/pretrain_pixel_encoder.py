"""``coff pretrain-pixel-encoder``: teach a pixel encoder multi-view pixel correspondence on the RGB-D
frames of a threedmatch-layout tree (``coff.image_encoders.pretrain``), for CoFF's frozen pixel stage.

    coff pretrain-pixel-encoder ROOT --out ENCODER.pth [--split train] [--steps 2000] [--encoder small_unet]
        [--widths 16 32 64 128] [--out-channels 128] [--lr 1e-3] [--seed 0] [--device cpu|cuda]
"""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``pretrain-pixel-encoder`` subcommand to ``subparsers`` (from ``add_subparsers``)."""
    p = subparsers.add_parser(
        "pretrain-pixel-encoder", help="pre-train a pixel encoder by multi-view pixel correspondence (Pri3D-style)",
        description="InfoNCE over pixels of neighbouring views that see the same 3D point (depth + poses), on the "
                    "scenes of one split (metadata/split/<split>_3dmatch.txt). Writes {'model': state_dict, 'config': "
                    "encoder config, 'report': ...} atomically; load it with pixel_encoder.checkpoint=ENCODER.pth (coff extract-pixel-features --checkpoint ENCODER.pth takes the encoder config from it).")
    p.add_argument("root", metavar="ROOT", help="threedmatch-layout tree with image/<scene>/<seq>/ frames")
    p.add_argument("--out", required=True, metavar="FILE")
    p.add_argument("--split", default="train", help="scenes of this split only (default: %(default)s); 'all': every scene")
    p.add_argument("--encoder", default="small_unet", help="image_encoder plugin (default: %(default)s)")
    p.add_argument("--widths", type=int, nargs=4, default=(16, 32, 64, 128), metavar="W")
    p.add_argument("--out-channels", type=int, default=128)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--samples", type=int, default=1024, help="correspondences per step (default: %(default)s)")
    p.add_argument("--temperature", type=float, default=0.07)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np
    import torch

    from coff.checkpoints import save_checkpoint
    from coff.image_encoders.pretrain import correspondence_accuracy, pretrain_pixel_encoder, view_pairs
    from coff.registry import build

    scenes = None
    if args.split != "all":
        split_file = Path(args.root) / "metadata" / "split" / f"{args.split}_3dmatch.txt"
        if not split_file.is_file():
            raise FileNotFoundError(f"{split_file}: split file not found (use --split all for every scene)")
        scenes = split_file.read_text().split()
    pairs = view_pairs(args.root, scenes)
    config = {"name": args.encoder, "widths": list(args.widths), "out_channels": args.out_channels}
    torch.manual_seed(args.seed)
    encoder = build("image_encoder", config)
    held_out = [pairs[i] for i in np.random.default_rng(args.seed + 1).choice(len(pairs), min(20, len(pairs)), replace=False)]
    before = correspondence_accuracy(encoder, held_out, device=args.device)
    report = pretrain_pixel_encoder(encoder, pairs, steps=args.steps, lr=args.lr, samples=args.samples,
                                    temperature=args.temperature, seed=args.seed, device=args.device,
                                    progress=not args.no_progress)
    after = correspondence_accuracy(encoder, held_out, device=args.device)
    summary = {"steps": report.steps, "view_pairs": report.pairs, "skipped": report.skipped, "split": args.split,
               "seed": args.seed, "final_loss": float(np.mean(report.losses[-50:])) if report.losses else None,
               "match_accuracy_before": before, "match_accuracy_after": after}
    save_checkpoint(encoder.cpu(), args.out, config=config, report=summary)
    print(f"{report.pairs} view pairs, {report.steps} steps ({report.skipped} skipped): loss {summary['final_loss']}, "
          f"nearest-feature match accuracy on 20 pairs {before:.3f} -> {after:.3f} -> {args.out}")
    return 0
