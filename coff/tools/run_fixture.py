"""Run the project's model on an official parity fixture and write its outputs.

    python -m coff.tools.run_fixture FIXTURE_DIR OUT.npz [--device cpu|cuda]

Four fixture layouts (as in ``shared/fixtures``), told apart by their files:

* GeoTransformer (``geotransformer_3dmatch``): ``config.json``, ``weights.pt`` (official state dict),
  ``pyramid.npz`` (the official data pipeline's output, so the official neighbour order is used).
* CoFF (``coff_3dmatch``): ``config.json``, ``keys.json`` + ``weights_partial.pt`` (seeded recipe
  weights), ``pyramid.npz``, ``inputs.npz`` (pixel features and image patches). Run, as the
  official test path did, with ``select=oracle_gt`` and the fixture's ground truth.
* pixel features (``coff_pixel_features_3dmatch``): ``features.npz``, ``inputs.npz``,
  ``cameras.json``; see ``coff.tools.pixel_fixture``.
* Predator (``predator_3dmatch``): ``config.json`` (the official flat config), ``keys.json`` +
  ``weights_partial.pt``, ``pyramid.npz`` in Predator's collate layout, stacked [src; tgt]. Every
  output and intermediate is written stacked [src; tgt] under the fixture's names (full arrays),
  with the sampled points, their correspondences and the RANSAC estimate (run twice, as the fixture).

The model is built from config.json, loaded through the checkpoint converter, run in eval mode,
and every output is written to OUT.npz under the official key names. Where the fixture's reference
outputs thin an array as ``<name>_rows_step<k>``, that thinned copy is written too.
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
from coff.containers import ImagePatches, PointPyramid
from coff.matchers.targets import ground_truth_node_correspondences
from coff.models.coff import CoFFModel
from coff.models.geotransformer import GeoTransformerModel
from coff.models.official_config import (coff_model_config, geotransformer_model_config, is_coff_config,
                                         is_predator_config, matching_radius, predator_model_config)
from coff.models.predator import PredatorModel
from coff.tools.recipe_weights import fixture_seed, load_recipe_state_dict
from coff.utils.atomic import atomic_savez

_THINNED = re.compile(r"(?P<name>.+)_rows_step(?P<step>\d+)")

# Official CoFF output names of our CoFFOutput fields, where they differ.
_COFF_NAMES = {
    "input_feats": "input_feats_129",
    "fusion_pairs": "selected_gt_pair",
    "fusion_pair_overlaps": "selected_overlaps",
    "ref_patch_rows": "img_patch_ref_sel",
    "src_patch_rows": "img_patch_src_sel",
    "ref_patch_feats": "img_patch_ref_feats",
    "src_patch_feats": "img_patch_src_feats",
}


def _require(folder: Path, name: str) -> Path:
    path = folder / name
    if not path.is_file():
        raise FileNotFoundError(f"fixture {folder}: missing {name}")
    return path


def run_fixture(folder: str | Path, device: str = "cpu") -> dict[str, np.ndarray]:
    folder = Path(folder)
    if (folder / "features.npz").is_file():
        from coff.tools.pixel_fixture import run_pixel_fixture

        return run_pixel_fixture(folder, device)
    config = json.loads(_require(folder, "config.json").read_text())
    if is_predator_config(config):
        return _thinned_like_reference(folder, run_predator_fixture(folder, config, device))
    with np.load(_require(folder, "pyramid.npz"), allow_pickle=False) as arrays:
        pyramid = PointPyramid.from_arrays(arrays, source=str(folder / "pyramid.npz")).to(device)
        feats = torch.from_numpy(arrays["features"]).float().to(device) if "features" in arrays.files else None
        transform = arrays["transform"] if "transform" in arrays.files else None
    if transform is None:
        transform = np.load(_require(folder, "gt.npy"), allow_pickle=False)
    transform = torch.from_numpy(np.asarray(transform, dtype=np.float32)).to(device)

    if is_coff_config(config):
        model = CoFFModel(**coff_model_config(config, source=str(folder / "config.json")))
        _require(folder, "keys.json")
        load_official_checkpoint(model, load_recipe_state_dict(folder, fixture_seed(folder, config)), layout="coff")
        model.to(device).eval()
        with np.load(_require(folder, "inputs.npz"), allow_pickle=False) as inputs:
            pixel_feats = torch.from_numpy(np.concatenate([inputs["ref_img_feats"], inputs["src_img_feats"]])).to(device)
            patches = ImagePatches(
                images=torch.from_numpy(inputs["img_patch_uint8"].astype(np.float32) / np.float32(255)),
                superpoint_index=torch.from_numpy(inputs["img_patch_idx"]).long(),
                lengths=torch.from_numpy(inputs["img_patch_length"]).long(),
            ).to(device)
        with torch.no_grad():
            out = model(pyramid, pixel_feats, patches, ground_truth=transform)
            n_ref = int(patches.lengths[0])
            ref_recon = model.patch_encoder(patches.images[:n_ref][out.ref_patch_rows[:4]])[1]
            src_recon = model.patch_encoder(patches.images[n_ref:][out.src_patch_rows[:4]])[1]
        # recorded in the output: these results used the ground truth (SPEC 17.1)
        extra = {"img_patch_ref_recon_first4": ref_recon, "img_patch_src_recon_first4": src_recon,
                 "uses_ground_truth": torch.tensor(out.uses_ground_truth)}
    else:
        model = GeoTransformerModel(**geotransformer_model_config(config, source=str(folder / "config.json")))
        load_official_checkpoint(model, _require(folder, "weights.pt"))
        model.to(device).eval()
        with torch.no_grad():
            out = model(pyramid, feats)
        extra = {}

    with torch.no_grad():
        # Ground-truth superpoint pairs are evaluation data, computed outside the model from the GT.
        gt = ground_truth_node_correspondences(out.ref_points_c, out.src_points_c, out.partition("ref"),
                                               out.partition("src"), transform, matching_radius(config))
    results = {_COFF_NAMES.get(k, k): v.detach().cpu().numpy() for k, v in {**out.tensors(), **extra}.items()}
    results["gt_node_corr_indices"] = gt.indices.cpu().numpy()
    results["gt_node_corr_overlaps"] = gt.scores.cpu().numpy()

    return _thinned_like_reference(folder, results)


def _thinned_like_reference(folder: Path, results: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Add the ``<name>_rows_step<k>`` copies the fixture's reference outputs thin arrays to."""
    reference = folder / "outputs.npz"
    if reference.is_file():
        with np.load(reference, allow_pickle=False) as ref:
            for key in ref.files:
                m = _THINNED.fullmatch(key)
                if m and m["name"] in results:
                    results[key] = results[m["name"]][:: int(m["step"])]
    return results


def run_predator_fixture(folder: Path, config: dict, device: str = "cpu") -> dict[str, np.ndarray]:
    """The Predator fixture layout: the model built from the official config, the recipe weights
    through the official key map, the fixture's [src; tgt] pyramid (swapped into the project's order
    for the model, whose network computes in the official one)."""
    model = PredatorModel(**predator_model_config(config, source=str(folder / "config.json")))
    _require(folder, "keys.json")
    load_official_checkpoint(model, load_recipe_state_dict(folder, fixture_seed(folder, config)), layout="predator")
    model.to(device).eval()
    with np.load(_require(folder, "pyramid.npz"), allow_pickle=False) as arrays:
        official = PointPyramid.from_arrays(arrays, source=str(folder / "pyramid.npz"))  # [src; tgt]
    backbone = model.backbone
    captured: dict[str, torch.Tensor] = {}

    def keep(name: str):
        return lambda module, inputs, output: captured.__setitem__(name, output.detach())

    blocks = [name for stage in backbone.encoder_names for name in stage]
    hooks = [backbone.encoder1_1.conv.register_forward_hook(keep("enc0_kpconv_raw_L0"))]
    for level, stage in enumerate(backbone.encoder_names):  # the last block of each stage
        hooks.append(getattr(backbone, stage[-1]).register_forward_hook(keep(f"enc{blocks.index(stage[-1])}_out_L{level}")))
    for j, (name, level) in enumerate(zip(backbone.decoder_names, range(backbone.num_stages - 2, -1, -1))):
        kind = "last_unary" if level == 0 else "unary"
        hooks.append(getattr(backbone, name).register_forward_hook(keep(f"dec{2 * j + 1}_{kind}_out_L{level}")))
    with torch.no_grad():
        out = model(official.swapped().to(device))
        run2 = model.estimator(out.correspondences()).transform
    for hook in hooks:
        hook.remove()

    features = out.features
    last = official.num_levels - 1
    n_tgt = [int(n[1]) for n in official.lengths]  # the project's order puts tgt (ref) first

    def official_order(level: int, t: torch.Tensor) -> torch.Tensor:
        return torch.cat([t[n_tgt[level]:], t[:n_tgt[level]]])

    results = {name: t for name, t in captured.items()}  # the network's own [src; tgt] tensors
    results.update(
        feats_f=official_order(0, features.feats), scores_overlap=official_order(0, features.overlap),
        scores_saliency=official_order(0, features.saliency), bottle_out=official_order(last, features.bottleneck),
        proj_gnn_out=official_order(last, features.node_feats),
        scores_c_raw=official_order(last, features.node_overlap_logits),
        scores_saliency_c_raw=official_order(last, features.node_cross_scores), temperature=features.temperature,
        stack_lengths_src=torch.stack([n[0] for n in official.lengths]),
        ransac_src_sample_idx=out.src_sample_index, ransac_tgt_sample_idx=out.ref_sample_index,
        ransac_corr_tgt_of_each_src_sample=out.corr.cloud_index[:, 0],
        ransac_transform=out.estimated_transform.double(), ransac_transform_run2=run2.double(),
    )
    for i, (kind, layer) in enumerate(zip(backbone.gnn.kinds, features.gnn_layers)):
        results[f"gnn_after_{kind}{i}"] = official_order(last, layer)
    return {k: v.detach().cpu().numpy() for k, v in results.items()}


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
