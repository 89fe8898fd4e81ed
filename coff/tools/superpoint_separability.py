"""Does the geometry itself tell superpoints apart? (docs/results.md, section 3.2.)

A collapsed matcher (section 3.1) picks superpoint pairs at chance. This tool asks whether better is
there to be had from local shape alone: on each pair of a dataset it matches superpoints, with the
model's own matcher and patches, on three kinds of features and prints the PIR of each (the share of
picked pairs that overlap in the ground truth, ``train/pir``'s definition):

* ``model``: the model's superpoint features (what its coarse matching sees);
* ``fpfh``: each superpoint's mean FPFH over its patch points, L2-normalised (radii from the model's
  voxel size at the patch level): a hand-crafted local descriptor, no learning;
* ``chance``: the share of all superpoint pairs that overlap, the PIR of random picks.

    python -m coff.tools.superpoint_separability --checkpoint geo.pth --dataset threedmatch --stride 8 \\
        dataset.root=MINI dataset.benchmark=3DMatch dataset.metadata=sub/3DMatch.pkl
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch


def pooled_fpfh(points_f: torch.Tensor, partition, voxel_size: float) -> torch.Tensor:
    """(M, 33): per superpoint, the mean FPFH of its patch's points, L2-normalised."""
    from coff.backbones.fpfh import FPFHDescriptor

    fpfh = torch.from_numpy(FPFHDescriptor(voxel_size=voxel_size)(points_f.detach().cpu().numpy())).to(points_f)
    patches = torch.cat([fpfh, torch.zeros_like(fpfh[:1])])[partition.knn_indices]  # padding index -> zeros
    weights = partition.knn_masks.unsqueeze(-1).to(fpfh)
    return torch.nn.functional.normalize((patches * weights).sum(1) / weights.sum(1).clamp(min=1), dim=1)


def separability(model, item, options) -> dict[str, float]:
    """PIR of superpoint matching on the model's features, on pooled FPFH, and at chance, for one pair."""
    from coff.training.module import superpoint_inlier_ratio

    with torch.no_grad():
        inputs = model.prepare(item)
        targets = model.training_targets(inputs, options, None)  # the ground truth, for scoring only
        inputs.transform = None
        out = model.run(inputs)
        ref, src = out.partition("ref"), out.partition("src")
        patch_voxel = 2 * model.voxel_size  # the patches hold level-1 points
        fpfh = (pooled_fpfh(out.ref_points_f, ref, patch_voxel), pooled_fpfh(out.src_points_f, src, patch_voxel))
        pairs = int(ref.node_masks.sum()) * int(src.node_masks.sum())
        return {"model": superpoint_inlier_ratio(model, out, targets),
                "fpfh": superpoint_inlier_ratio(model, out, targets, feats=fpfh),
                "chance": len(targets.gt_node_corr) / max(pairs, 1)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m coff.tools.superpoint_separability",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a coff model.pth with superpoint matching (its config inside)")
    parser.add_argument("--dataset", required=True, help="dataset plugin, e.g. threedmatch (options as dataset.KEY=VALUE)")
    parser.add_argument("--stride", type=int, default=1, help="every N-th pair (default: all)")
    parser.add_argument("overrides", nargs="*", metavar="key=value")
    args = parser.parse_args(argv)
    if args.stride < 1:
        parser.error(f"--stride must be a positive integer, got {args.stride}")

    from coff.api import pipeline_and_dataset
    from coff.training.module import DEFAULT_TRAINING

    _, model, dataset = pipeline_and_dataset(args.dataset, args.overrides, args.checkpoint, "cpu")
    if not hasattr(model.matcher, "match_superpoints"):
        parser.error(f"{args.checkpoint}: not a model with superpoint matching")
    rows = []
    print("pair  PIR model / fpfh / chance (%)")
    for index in range(0, len(dataset), args.stride):
        item = dataset[index]
        row = separability(model, item, DEFAULT_TRAINING)
        rows.append([row["model"], row["fpfh"], row["chance"]])
        print(f"{index} ({item.scene} {item.ref_id}/{item.src_id})  " + " / ".join(f"{100 * v:.1f}" for v in rows[-1]),
              flush=True)
    means = 100 * np.asarray(rows).mean(0)
    print(f"mean over {len(rows)} pairs: model {means[0]:.1f} %, fpfh {means[1]:.1f} %, chance {means[2]:.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
