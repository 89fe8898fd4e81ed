"""Run the project's model on an official parity fixture and write its outputs.

    python -m coff.tools.run_fixture FIXTURE_DIR OUT.npz [--device cpu|cuda]

FIXTURE_DIR has the layout of ``shared/fixtures/geotransformer_3dmatch``: ``config.json`` (official
hyper-parameters), ``weights.pt`` (official state dict) and ``pyramid.npz`` (the official data
pipeline's output, so the official neighbour order is used). The model is built from config.json,
loaded through the checkpoint converter, run in eval mode, and every output is written to OUT.npz
under the official key names. When the fixture has an ``outputs.npz`` whose keys are thinned as
``<name>_rows_step<k>``, that thinned copy is written too.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np
import torch

from coff.checkpoints import load_official_checkpoint
from coff.containers import PointPyramid
from coff.matchers.targets import ground_truth_node_correspondences
from coff.models.geotransformer import GeoTransformerModel
from coff.models.official_config import geotransformer_model_config, matching_radius
from coff.utils.atomic import atomic_savez

_THINNED = re.compile(r"(?P<name>.+)_rows_step(?P<step>\d+)")


def _require(folder: Path, name: str) -> Path:
    path = folder / name
    if not path.is_file():
        raise FileNotFoundError(f"fixture {folder}: missing {name}")
    return path


def run_fixture(folder: str | Path, device: str = "cpu") -> dict[str, np.ndarray]:
    folder = Path(folder)
    config = json.loads(_require(folder, "config.json").read_text())
    model = GeoTransformerModel(**geotransformer_model_config(config, source=str(folder / "config.json")))
    load_official_checkpoint(model, _require(folder, "weights.pt"))
    model.to(device).eval()

    with np.load(_require(folder, "pyramid.npz")) as arrays:
        pyramid = PointPyramid.from_arrays(arrays, source=str(folder / "pyramid.npz")).to(device)
        feats = torch.from_numpy(arrays["features"]).float().to(device) if "features" in arrays.files else None
        transform = arrays["transform"] if "transform" in arrays.files else None
    if transform is None:
        transform = np.load(_require(folder, "gt.npy"))
    transform = torch.from_numpy(np.asarray(transform, dtype=np.float32)).to(device)

    with torch.no_grad():
        out = model(pyramid, feats)
        # Ground-truth superpoint pairs are evaluation data, computed outside the model from the GT.
        gt = ground_truth_node_correspondences(out.ref_points_c, out.src_points_c, out.partition("ref"),
                                               out.partition("src"), transform, matching_radius(config))
    results = {k: v.detach().cpu().numpy() for k, v in out.tensors().items()}
    results["gt_node_corr_indices"] = gt.indices.cpu().numpy()
    results["gt_node_corr_overlaps"] = gt.scores.cpu().numpy()

    reference = folder / "outputs.npz"
    if reference.is_file():
        with np.load(reference) as ref:
            for key in ref.files:
                m = _THINNED.fullmatch(key)
                if m and m["name"] in results:
                    results[key] = results[m["name"]][:: int(m["step"])]
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m coff.tools.run_fixture", description=__doc__.split("\n\n")[0])
    parser.add_argument("fixture_dir")
    parser.add_argument("out", help="output .npz")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    try:
        results = run_fixture(args.fixture_dir, args.device)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    atomic_savez(args.out, **results)
    print(f"wrote {len(results)} arrays to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
