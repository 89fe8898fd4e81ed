"""Official GeoTransformer checkpoints: key map, totals (SPEC 15.6), round trip and clear errors."""

from __future__ import annotations

import json

import pytest
import torch

from coff.checkpoints import CheckpointError, export_official_state_dict, load_official_checkpoint, read_state_dict
from coff.checkpoints.official import geotransformer_key_map
from coff.models.geotransformer import GeoTransformerModel


@pytest.fixture(scope="module")
def official(shared_path):
    folder = shared_path("fixtures", "geotransformer_3dmatch")
    return read_state_dict(folder / "weights.pt"), json.loads((folder / "keys.json").read_text())


def test_every_official_key_has_a_mapping_and_back(official):
    state, keys = official
    key_map = geotransformer_key_map()
    assert len(state) == len(keys) == 269  # SPEC 15.6
    for entry in keys:
        ours = key_map.to_ours(entry["key"])
        assert ours is not None, entry["key"]
        assert key_map.to_official(ours) == entry["key"]


def test_totals_match_the_spec():
    model = GeoTransformerModel()
    state = model.state_dict()
    params = sum(p.numel() for p in model.parameters())
    buffers = sum(b.numel() for b in model.buffers())
    assert len(state) == 269 and params == 9_829_377 and buffers == 623
    assert sum(p.numel() for p in model.backbone.parameters()) == 6_009_600
    assert sum(p.numel() for p in model.matcher.transformer.parameters()) == 3_819_776


def test_load_and_export_round_trip(official, tmp_path):
    state, _ = official
    model = GeoTransformerModel()
    wrapped = tmp_path / "geotransformer-3dmatch.pth.tar"
    torch.save({"model": state, "epoch": 40}, wrapped)  # the official file wraps the state dict
    load_official_checkpoint(model, wrapped)
    # kernel points come from the checkpoint, not regenerated
    assert torch.equal(model.backbone.encoder1_1.conv.kernel_points, state["backbone.encoder1_1.KPConv.kernel_points"])
    exported = export_official_state_dict(model)
    assert exported.keys() == state.keys()
    assert all(torch.equal(exported[k], state[k]) for k in state)


def test_wrong_architecture_lists_the_differences(official):
    state, _ = official
    wide = GeoTransformerModel(backbone={"name": "kpconv_fpn", "init_dim": 128}, matcher={"name": "geotransformer", "input_dim": 2048})
    with pytest.raises(CheckpointError, match=r"shape mismatches: backbone.encoder1_1.KPConv.weights: checkpoint \(15, 1, 64\) vs model \(15, 1, 128\)"):
        load_official_checkpoint(wide, state)


def test_missing_and_unexpected_keys_are_named(official):
    state, _ = official
    broken = dict(state)
    del broken["optimal_transport.alpha"]
    broken["patchnet.encoder.conv1.weight"] = torch.zeros(32, 3, 4, 4)
    with pytest.raises(CheckpointError) as info:
        load_official_checkpoint(GeoTransformerModel(), broken)
    message = str(info.value)
    assert "missing from the checkpoint: optimal_transport.alpha" in message
    assert "unexpected checkpoint keys: patchnet.encoder.conv1.weight" in message
    assert "official CoFF checkpoint" in message


def test_unreadable_files_are_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no such file"):
        read_state_dict(tmp_path / "absent.pth")
    bad = tmp_path / "bad.pth"
    bad.write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot be read as a torch state dict"):
        read_state_dict(bad)
    torch.save({"model": [1, 2]}, tmp_path / "list.pth")
    with pytest.raises(CheckpointError, match="expected a state dict of tensors"):
        read_state_dict(tmp_path / "list.pth")
