"""Benchmark of the full CoFF forward on the coff_3dmatch parity fixture (official weights layout,
seeded recipe weights, the official test mode ``select=oracle_gt``).

    PYTHONPATH=. python bench/bench_coff.py [--repeats 3] [--threads 2] [--select oracle_gt]

One warm-up, then ``--repeats`` timed ``model(pyramid, pixel_feats, patches, ground_truth)`` calls
in eval mode under ``torch.no_grad()``. The official CoFF forward took 13.13 s here (2 threads,
median of 3).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
for path in (REPO_ROOT, REPO_ROOT / "bench"):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

from bench_pyramid import peak_rss_mib  # noqa: E402
from coff.checkpoints import load_official_checkpoint  # noqa: E402
from coff.containers import ImagePatches, PointPyramid  # noqa: E402
from coff.models.coff import CoFFModel  # noqa: E402
from coff.models.official_config import coff_model_config  # noqa: E402
from coff.tools.recipe_weights import fixture_seed, load_recipe_state_dict  # noqa: E402

DEFAULT_FIXTURE = Path(os.environ.get("COFF_SHARED_DIR", REPO_ROOT.parent / "shared")) / "fixtures" / "coff_3dmatch"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fixture", type=Path, default=DEFAULT_FIXTURE)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--select", default="oracle_gt", choices=("oracle_gt", "all_valid", "predicted"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = json.loads((args.fixture / "config.json").read_text())
    model = CoFFModel(**{**coff_model_config(config), "select": args.select})
    load_official_checkpoint(model, load_recipe_state_dict(args.fixture, fixture_seed(args.fixture, config)), layout="coff")
    model.eval()
    with np.load(args.fixture / "pyramid.npz") as arrays:
        pyramid = PointPyramid.from_arrays(arrays)
        gt = torch.from_numpy(arrays["transform"])
    with np.load(args.fixture / "inputs.npz") as inputs:
        pixel = torch.from_numpy(np.concatenate([inputs["ref_img_feats"], inputs["src_img_feats"]]))
        patches = ImagePatches(torch.from_numpy(inputs["img_patch_uint8"].astype(np.float32) / np.float32(255)),
                               torch.from_numpy(inputs["img_patch_idx"]), torch.from_numpy(inputs["img_patch_length"]))
    runs = []
    with torch.no_grad():
        for i in range(args.repeats + 1):
            start = time.perf_counter()
            model(pyramid, pixel, patches, ground_truth=gt)
            if i:
                runs.append(time.perf_counter() - start)
    print(f"CoFF forward ({args.select}, {args.threads} threads): runs [{', '.join(f'{r:.2f}' for r in runs)}] s; "
          f"median {statistics.median(runs):.2f} s; peak RSS {peak_rss_mib():.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
