"""Has a trained model's superpoint matching collapsed? (docs/results.md, section 3.)

A model whose superpoint features stopped depending on the input gives every superpoint of the
reference cloud one vector and every superpoint of the source cloud another; its coarse circle loss
then sits at a stationary point (~0.96 at this project's mini presets) and superpoint matching is
random. This tool runs a model on a few pairs of a dataset, each also with its two clouds swapped,
and prints, per input:

* ``spread``: the mean over channels of the standard deviation over superpoints of the features that
  superpoint matching saw (``coff.training.module.feature_spread``; ~0.02 for an untrained model, ~0
  when collapsed), for CoFF ``geo_spread``, the same for the geometric features before fusion, and
  ``backbone_spread``, the same for the backbone's (normalised) superpoint features, the
  transformer's input;
* the cosine between the mean reference-side features of every two inputs (all ~1.0 when the
  features are one fixed vector per cloud role, whatever the input).

    python -m coff.tools.feature_collapse --checkpoint geo.pth --dataset threedmatch --pairs 0,900 \\
        dataset.root=MINI dataset.benchmark=train dataset.split=train
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np
import torch


def swapped(item):
    """The pair with its two clouds (and their image data) exchanged, and the inverse transform."""
    changes = {"transform": None if item.transform is None else np.linalg.inv(item.transform)}
    for field in ("id", "points", "pixel_feats", "views"):
        changes[f"ref_{field}"], changes[f"src_{field}"] = getattr(item, f"src_{field}"), getattr(item, f"ref_{field}")
    return dataclasses.replace(item, **changes)


def collapse_report(model, items, names) -> str:
    from coff.training.module import feature_spread

    lines, means = [], []
    with torch.no_grad():
        for name, item in zip(names, items):
            inputs = model.prepare(item)
            inputs.transform = None  # inference only
            out = model.run(inputs.to(next(model.parameters()).device))
            spread = f"spread ref {feature_spread(out.ref_feats_c):.4f} src {feature_spread(out.src_feats_c):.4f}"
            if hasattr(out, "ref_feats_c_prefusion"):
                spread += (f"  geo_spread ref {feature_spread(out.ref_feats_c_prefusion):.4f} "
                           f"src {feature_spread(out.src_feats_c_prefusion):.4f}")
            if hasattr(out, "ref_feats_c_backbone"):  # where it collapses: in the backbone or after it
                spread += (f"  backbone_spread ref {feature_spread(out.ref_feats_c_backbone, normalize=True):.4f} "
                           f"src {feature_spread(out.src_feats_c_backbone, normalize=True):.4f}")
            lines.append(f"{name}: {spread}")
            means.append(torch.nn.functional.normalize(out.ref_feats_c.mean(0), dim=0).cpu())
    cosines = torch.stack(means) @ torch.stack(means).T
    lines.append("cosine between the inputs' mean reference-side features:")
    lines += ["  " + " ".join(f"{value:7.4f}" for value in row) for row in cosines.tolist()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m coff.tools.feature_collapse", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a coff model.pth (with its config inside)")
    parser.add_argument("--dataset", required=True, help="dataset plugin, e.g. threedmatch (options as dataset.KEY=VALUE)")
    parser.add_argument("--pairs", type=lambda text: [int(v) for v in text.split(",")], default=[0, 1],
                        metavar="I,J,...", help="dataset indices (default: 0,1)")
    parser.add_argument("overrides", nargs="*", metavar="key=value")
    args = parser.parse_args(argv)

    from coff.api import pipeline_and_dataset

    _, model, dataset = pipeline_and_dataset(args.dataset, args.overrides, args.checkpoint, "cpu")
    if not hasattr(model, "prepare"):
        parser.error(f"{args.checkpoint}: not a learned model with superpoint features")
    bad = [i for i in args.pairs if not 0 <= i < len(dataset)]
    if bad:
        parser.error(f"--pairs {bad}: the dataset has {len(dataset)} pairs")
    items, names = [], []
    for index in args.pairs:
        item = dataset[index]
        items += [item, swapped(item)]
        names += [f"pair {index} ({item.scene} {item.ref_id}/{item.src_id})", f"pair {index} swapped"]
    print(collapse_report(model, items, names))
    return 0


if __name__ == "__main__":
    sys.exit(main())
