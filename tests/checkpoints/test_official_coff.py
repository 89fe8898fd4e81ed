"""Official CoFF checkpoints (SPEC 15): key map, totals, round trip, wrong-architecture errors."""

from __future__ import annotations

import json

import pytest
import torch

from coff.checkpoints import CheckpointError, export_official_state_dict, load_official_checkpoint
from coff.checkpoints.official import coff_key_map
from coff.models.coff import CoFFModel
from coff.tools.recipe_weights import fixture_seed, load_recipe_state_dict

COFF_ARCH = dict(backbone={"name": "kpconv_fpn", "input_dim": 129, "init_dim": 256},
                 matcher={"name": "geotransformer", "input_dim": 4096})


@pytest.fixture(scope="module")
def official(shared_path):
    folder = shared_path("fixtures", "coff_3dmatch")
    config = json.loads((folder / "config.json").read_text())
    return load_recipe_state_dict(folder, fixture_seed(folder, config)), json.loads((folder / "keys.json").read_text())


@pytest.fixture(scope="module")
def model():
    return CoFFModel(**COFF_ARCH)


def test_every_official_coff_key_maps_and_back(official):
    state, keys = official
    key_map = coff_key_map()
    assert len(state) == len(keys) == 331  # SPEC 15.6
    for entry in keys:
        ours = key_map.to_ours(entry["key"])
        assert ours is not None, entry["key"]
        assert key_map.to_official(ours) == entry["key"]


def test_coff_totals_match_the_spec(model):
    params = sum(p.numel() for p in model.parameters())
    buffers = sum(b.numel() for b in model.buffers())
    assert len(model.state_dict()) == 331
    assert params == 102_148_932 and buffers == 2_551
    assert sum(p.numel() for p in model.patch_encoder.parameters()) == 3_479_619
    assert sum(p.numel() for p in model.fusion.parameters()) == 131_328


def test_coff_load_and_export_round_trip(official, model):
    state, _ = official
    load_official_checkpoint(model, {"model": state}, layout="coff")
    exported = export_official_state_dict(model, layout="coff")
    assert exported.keys() == state.keys()
    assert all(torch.equal(exported[k], state[k]) for k in state)


def test_geotransformer_weights_do_not_fit_coff(shared_path, model):
    weights = shared_path("fixtures", "geotransformer_3dmatch") / "weights.pt"
    with pytest.raises(CheckpointError, match="official GeoTransformer checkpoint.*model=geotransformer"):
        load_official_checkpoint(model, weights, layout="coff")
