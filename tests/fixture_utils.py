"""Loading the official parity fixtures (layout of shared/fixtures/geotransformer_3dmatch) once per session."""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from coff.checkpoints import load_official_checkpoint
from coff.containers import PointPyramid
from coff.models.geotransformer import GeoTransformerModel
from coff.models.official_config import geotransformer_model_config

MODEL_FIXTURE_FILES = ("config.json", "pyramid.npz", "outputs.npz")


def model_fixture_dirs(fixtures_root: Path) -> list[Path]:
    """Every model-parity fixture folder (GeoTransformer or CoFF layout) under ``fixtures_root``."""
    return sorted(p for p in fixtures_root.iterdir() if all((p / f).is_file() for f in MODEL_FIXTURE_FILES))


@dataclass
class LoadedFixture:
    folder: Path
    config: dict
    model: GeoTransformerModel
    pyramid: PointPyramid
    outputs: dict[str, np.ndarray]
    transform: torch.Tensor


@functools.lru_cache(maxsize=4)
def load_fixture(folder: Path) -> LoadedFixture:
    config = json.loads((folder / "config.json").read_text())
    model = GeoTransformerModel(**geotransformer_model_config(config))
    load_official_checkpoint(model, folder / "weights.pt")
    model.eval()
    with np.load(folder / "pyramid.npz") as arrays:
        pyramid = PointPyramid.from_arrays(arrays)
        transform = torch.from_numpy(arrays["transform"]).float()
    with np.load(folder / "outputs.npz") as arrays:
        outputs = {k: arrays[k] for k in arrays.files}
    return LoadedFixture(folder, config, model, pyramid, outputs, transform)


def relative_error(actual, expected) -> float:
    actual = np.asarray(actual, dtype=np.float64)
    expected = np.asarray(expected, dtype=np.float64)
    assert actual.shape == expected.shape, f"shape {actual.shape} != expected {expected.shape}"
    denom = np.linalg.norm(expected)
    return float(np.linalg.norm(actual - expected) / (denom if denom > 0 else 1.0))



@dataclass
class LoadedPredatorFixture:
    """The Predator fixture: the model with its recipe weights (eval mode), the pyramid in the project's
    [ref; src] order, the official outputs, the pyramid file's arrays (correspondences, GT) and config."""

    folder: Path
    config: dict
    model: torch.nn.Module
    pyramid: PointPyramid
    outputs: dict[str, np.ndarray]
    arrays: dict[str, np.ndarray]


@functools.lru_cache(maxsize=1)
def load_predator_fixture(folder: Path) -> LoadedPredatorFixture:
    from coff.models.official_config import predator_model_config
    from coff.models.predator import PredatorModel
    from coff.tools.recipe_weights import fixture_seed, load_recipe_state_dict

    config = json.loads((folder / "config.json").read_text())
    model = PredatorModel(**predator_model_config(config))
    load_official_checkpoint(model, load_recipe_state_dict(folder, fixture_seed(folder, config)), layout="predator")
    model.eval()
    with np.load(folder / "pyramid.npz") as arrays:
        loaded = {k: arrays[k] for k in arrays.files}
    with np.load(folder / "outputs.npz") as arrays:
        outputs = {k: arrays[k] for k in arrays.files}
    return LoadedPredatorFixture(folder, config, model, PointPyramid.from_arrays(loaded).swapped(), outputs, loaded)


@functools.lru_cache(maxsize=1)
def load_coff_inputs(folder: Path):
    """The coff_3dmatch fixture's model inputs: (pyramid [ref; src], pixel features (N0, 128), image
    patches, GT transform float32)."""
    from coff.containers import ImagePatches

    with np.load(folder / "pyramid.npz") as arrays:
        pyramid = PointPyramid.from_arrays(arrays)
        gt = torch.from_numpy(arrays["transform"]).float()
    with np.load(folder / "inputs.npz") as data:
        pixel = torch.from_numpy(np.concatenate([data["ref_img_feats"], data["src_img_feats"]]))
        patches = ImagePatches(torch.from_numpy(data["img_patch_uint8"].astype(np.float32) / np.float32(255)),
                               torch.from_numpy(data["img_patch_idx"]), torch.from_numpy(data["img_patch_length"]))
    return pyramid, pixel, patches, gt


def runs_without_and_with_ground_truth(model, coff_inputs):
    """A CoFF-style model's outputs on the CoFF fixture inputs, without and with the GT passed in
    (an ``all_valid`` model must ignore it)."""
    pyramid, pixel, patches, gt = coff_inputs
    with torch.no_grad():
        return model(pyramid, pixel, patches), model(pyramid, pixel, patches, ground_truth=gt)
