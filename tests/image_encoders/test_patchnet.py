"""LCD PatchNet (SPEC 6.2) against the coff_3dmatch fixture's recipe weights and outputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from coff.checkpoints import CheckpointError
from coff.image_encoders.patchnet import PatchNet, load_lcd_checkpoint
from coff.registry import build
from coff.tools.recipe_weights import is_recipe, recipe_tensor
from tests.fixture_utils import relative_error

CONF = Path(__file__).resolve().parents[2] / "coff" / "conf"
PREFIX = "patchnet."


@pytest.fixture(scope="module")
def fixture_dir(shared_path) -> Path:
    return shared_path("fixtures", "coff_3dmatch")


@pytest.fixture(scope="module")
def official_patchnet(fixture_dir):
    """The fixture's ``patchnet.*`` entries (keys.json order), prefix stripped: recipe tensors (seed 0)
    plus the shipped BatchNorm constants."""
    entries = [e for e in json.loads((fixture_dir / "keys.json").read_text()) if e["key"].startswith(PREFIX)]
    partial = torch.load(fixture_dir / "weights_partial.pt", map_location="cpu", weights_only=True)
    return {e["key"][len(PREFIX):]: recipe_tensor(e, 0) if is_recipe(e) else partial[e["key"]]
            for e in sorted(entries, key=lambda e: e["index"])}


@pytest.fixture(scope="module")
def model(official_patchnet):
    net = PatchNet()
    net.load_state_dict(official_patchnet, strict=True)
    return net.eval()


def test_keys_and_parameter_counts_match_the_official_module(official_patchnet):
    net = PatchNet()
    state = net.state_dict()
    assert list(state) == list(official_patchnet)
    assert all(state[k].shape == v.shape for k, v in official_patchnet.items())
    assert sum(p.numel() for p in net.encoder.parameters()) == 1_739_936  # SPEC 15.6
    assert sum(p.numel() for p in net.decoder.parameters()) == 1_739_683


def test_features_and_reconstructions_match_the_fixture(model, fixture_dir):
    with np.load(fixture_dir / "inputs.npz") as arrays:
        codes, lengths = arrays["img_patch_uint8"], arrays["img_patch_length"]
    with np.load(fixture_dir / "outputs.npz") as arrays:
        outputs = {k: arrays[k] for k in arrays.files if k.startswith("img_patch_")}
    images = torch.from_numpy(codes.astype(np.float32) / np.float32(255))
    parts = {"ref": images[:lengths[0]], "src": images[lengths[0]:]}
    with torch.no_grad():
        for side, part in parts.items():
            batch = part[torch.from_numpy(outputs[f"img_patch_{side}_sel"])]
            feats = model.encode(batch)
            assert relative_error(feats, outputs[f"img_patch_{side}_feats"]) <= 1e-5
            torch.testing.assert_close(feats.norm(dim=1), torch.ones(len(batch)))
            first, recon = model(batch[:4])  # the decoder only for the rows the fixture keeps
            assert recon.shape == (4, 64, 64, 3)
            assert relative_error(recon, outputs[f"img_patch_{side}_recon_first4"]) <= 1e-5
            torch.testing.assert_close(first, feats[:4])


def test_lcd_checkpoint_round_trip(tmp_path, official_patchnet):
    path = tmp_path / "model.pth"
    torch.save({"pointnet": {}, "patchnet": official_patchnet}, path)
    net = PatchNet(checkpoint=str(path))
    assert all(torch.equal(net.state_dict()[k], v) for k, v in official_patchnet.items())


def test_lcd_checkpoint_errors_are_clear(tmp_path, official_patchnet):
    net = PatchNet()
    with pytest.raises(CheckpointError, match="no such file"):
        load_lcd_checkpoint(net, tmp_path / "absent.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_lcd_checkpoint(net, tmp_path / "junk.pth")
    torch.save({"model": {}}, tmp_path / "other.pth")
    with pytest.raises(CheckpointError, match=r"'patchnet' state dict, found \['model'\]"):
        load_lcd_checkpoint(net, tmp_path / "other.pth")
    state = dict(official_patchnet)
    del state["decoder.bn4.running_var"]
    state["encoder.conv6.weight"] = torch.zeros(1)
    state["encoder.conv5.weight"] = torch.zeros(128, 256, 4, 4)
    torch.save({"patchnet": state}, tmp_path / "bad.pth")
    with pytest.raises(CheckpointError) as info:
        load_lcd_checkpoint(net, tmp_path / "bad.pth")
    message = str(info.value)
    assert "missing from the checkpoint: decoder.bn4.running_var" in message
    assert "unexpected checkpoint keys: encoder.conv6.weight" in message
    assert "shape mismatches: encoder.conv5.weight: checkpoint (128, 256, 4, 4) vs model (256, 256, 4, 4)" in message


def test_config_builds_the_encoder():
    net = build("image_encoder", OmegaConf.load(CONF / "image_encoder" / "lcd_patchnet.yaml"))
    assert isinstance(net, PatchNet) and net.embedding_size == 256 and net.normalize
