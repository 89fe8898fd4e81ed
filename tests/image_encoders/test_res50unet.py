"""The Pri3D Res50-UNet (SPEC 5.1): state-dict layout, the official per-image BatchNorm mode, the eval-mode
switch and the checkpoint key rule, against the fixture coff_pixel_features_3dmatch."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from coff.checkpoints.official import CheckpointError
from coff.image_encoders.res50unet import Res50UNet, load_pri3d_checkpoint
from coff.registry import build
from tests.cross_modal.test_pixel_features import FIXTURE, fixture_results
from tests.fixture_utils import relative_error


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return Res50UNet()


def test_state_dict_layout_matches_the_official_keys(shared_path, model):
    entries = json.loads(shared_path(*FIXTURE, "keys.json").read_text())
    state = model.state_dict()
    assert len(state) == 392
    assert [(k, list(v.shape)) for k, v in state.items()] == [(e["key"], e["shape"]) for e in entries]
    assert sum(p.numel() for p in model.parameters()) == 175_333_824
    assert sum(b.numel() for b in model.buffers()) == 64_705


def test_registered_and_configurable():
    from omegaconf import OmegaConf

    from tests.conftest import REPO_ROOT

    conf = OmegaConf.load(REPO_ROOT / "coff" / "conf" / "image_encoder" / "pri3d_res50unet.yaml")
    assert conf.bn_mode == "batch_stats" and conf.checkpoint is None
    with pytest.raises(ValueError, match="bn_mode must be one of"):
        build("image_encoder", {"name": "pri3d_res50unet", "bn_mode": "frozen"})


@pytest.mark.parametrize("key, sub", [("ref_featmap_view0_f32_sub2", 2), ("ref_featmap_view0_evalmode_f32_sub4", 4)])
def test_feature_maps_match_the_fixture(shared_path, key, sub):
    """Official mode (per-image batch statistics) and the eval-mode switch (recipe running statistics,
    untouched by the training-mode forwards before it): bit-exact on 2 threads, ~2e-5 on 1."""
    folder = shared_path(*FIXTURE)
    ours = fixture_results(folder)[key]
    with np.load(folder / "intermediates.npz") as z:
        expected = z[key]
    assert ours.shape == expected.shape == (128, 120 // sub, 160 // sub)
    assert relative_error(ours, expected) < 1e-4
    assert np.abs(ours - expected).max() < 5e-4


def test_stage_statistics_match_the_fixture(shared_path):
    folder = shared_path(*FIXTURE)
    ours = fixture_results(folder)
    with np.load(folder / "intermediates.npz") as z:
        for key in (k for k in z.files if k.startswith("stage_")):
            assert relative_error(ours[key], z[key]) < 1e-4, key


def test_batch_stats_encode_each_image_alone_and_never_touch_running_stats(model):
    images = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(1))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    model.set_bn_mode("batch_stats")
    with torch.no_grad():
        both = model(images)
        alone = torch.cat([model(images[:1]), model(images[1:])])
        assert both.shape == (2, 128, 32, 48)
        assert torch.equal(both, alone)
        # per-image statistics: the first BN undoes a brightness scale (conv1 is linear, no bias);
        # running statistics do not
        brighter = model(images[:1] * 2)
        model.set_bn_mode("running_stats")
        eval_mode, eval_brighter = model(images[:1]), model(images[:1] * 2)
        model.set_bn_mode("batch_stats")
    assert relative_error(brighter, alone[:1]) < 1e-2  # only BN's eps sees the scale
    assert relative_error(eval_brighter, eval_mode) > 0.1
    assert relative_error(eval_mode, alone[:1]) > 0.1
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # running stats and counters unchanged
    model.train()  # train() / eval() do not change the BN mode
    with torch.no_grad():
        assert torch.equal(model(images[:1]), alone[:1])
    model.eval()


def test_checkpoint_key_rule_and_report(tmp_path, model, capsys):
    conv1 = torch.randn(64, 3, 7, 7)
    head = torch.randn(128, 128, 1, 1)
    path = tmp_path / "resnet_50_pri3d.pth"
    torch.save({"model": {"backbone.encoder.conv1.weight": conv1,
                          "features.decoder.conv0.weight": head,  # any 9-character prefix is stripped
                          "backbone.decoder.conv0.bias": torch.zeros(3),  # wrong shape
                          "backbone.encoder.fc.weight": torch.zeros(10, 2048)}, "epoch": 3}, path)
    report = load_pri3d_checkpoint(model, path)
    assert report.loaded == ["encoder.conv1.weight", "decoder.conv0.weight"]
    assert set(report.skipped) == {"backbone.decoder.conv0.bias", "backbone.encoder.fc.weight"}
    assert "shape (3,) != model (128,)" in report.skipped["backbone.decoder.conv0.bias"]
    assert len(report.missing) == 390
    assert torch.equal(model.encoder.conv1.weight, conv1) and torch.equal(model.decoder.conv0.weight, head)
    assert "loaded 2 tensors, skipped 2 checkpoint keys" in report.summary()

    # the CLI prints the report (then fails here on the empty fragments folder)
    import argparse

    from coff.cli.extract_pixel_features import add_parser

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["extract-pixel-features", "--fragments", str(tmp_path), "--frames", str(tmp_path),
                              "--out", str(tmp_path / "out"), "--checkpoint", str(path)])
    with pytest.raises(FileNotFoundError, match="no cloud_bin"):
        args.func(args)
    assert "loaded 2 tensors" in capsys.readouterr().out


def test_bad_checkpoints_are_clear_errors(tmp_path, model):
    with pytest.raises(CheckpointError, match=r"Pri3D checkpoint .*missing.pth: no such file"):
        load_pri3d_checkpoint(model, tmp_path / "missing.pth")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=r"junk.pth: cannot be read as a torch state dict"):
        load_pri3d_checkpoint(model, junk)
    bare = tmp_path / "bare.pth"
    torch.save({"encoder.conv1.weight": torch.zeros(1)}, bare)
    with pytest.raises(CheckpointError, match="state dict under 'model'"):
        load_pri3d_checkpoint(model, bare)


def test_small_unet_has_the_same_contract(tmp_path):
    from omegaconf import OmegaConf

    from coff.image_encoders.small_unet import SmallUNet
    from tests.conftest import REPO_ROOT

    conf = OmegaConf.load(REPO_ROOT / "coff" / "conf" / "image_encoder" / "small_unet.yaml")
    torch.manual_seed(0)
    net = build("image_encoder", conf)
    assert type(net) is SmallUNet and sum(p.numel() for p in net.parameters()) < 5_000_000
    images = torch.rand(2, 3, 240, 320, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        out = net(images)
        assert out.shape == (2, 128, 120, 160)
        assert torch.allclose(out[1:], net(images[1:]), atol=1e-5)  # GroupNorm: images are independent
    assert SmallUNet(out_channels=32)(images[:1]).shape == (1, 32, 120, 160)
    path = tmp_path / "small.pth"
    torch.save({"model": net.state_dict()}, path)
    loaded = build("image_encoder", {"name": "small_unet", "checkpoint": str(path)})
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), net.state_dict().values()))
    with pytest.raises(CheckpointError, match=r"none.pth: no such file"):
        SmallUNet(checkpoint=str(tmp_path / "none.pth"))
