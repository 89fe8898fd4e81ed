"""Packaging a trained model: the pixel encoder its features came from is written in, float16 storage."""

from __future__ import annotations

import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf

from coff.checkpoints import CheckpointError, embedded_config, load_checkpoint, save_checkpoint
from coff.registry import build
from coff.tools.package_model import package


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A (seeded, untrained) tiny CoFF model.pth as coff train writes it, and a pre-trained encoder."""
    folder = tmp_path_factory.mktemp("package")
    with initialize_config_module(version_base=None, config_module="coff.conf"):
        cfg = compose("train", overrides=["experiment=tiny_synthetic", "data.train.root=/unused",
                                          "model.pyramid.neighbor_limits=[20,20,20,20]"])
    config = OmegaConf.to_container(cfg.model, resolve=True)
    torch.manual_seed(0)
    model = build("model", config)
    save_checkpoint(model, folder / "model.pth", config=config)
    torch.manual_seed(1)
    encoder = build("image_encoder", config["pixel_encoder"])
    save_checkpoint(encoder, folder / "encoder.pth", config=config["pixel_encoder"])
    return folder, encoder


def test_the_package_carries_the_pre_trained_pixel_encoder(trained, tmp_path):
    folder, encoder = trained
    config = package(folder / "model.pth", tmp_path / "p.pth", pixel_encoder=folder / "encoder.pth")
    assert config["pixel_encoder"]["checkpoint"] is None and embedded_config(tmp_path / "p.pth") == config
    model = build("model", config)
    load_checkpoint(model, tmp_path / "p.pth")
    assert all(torch.equal(a, b) for a, b in zip(model.pixel_encoder.state_dict().values(), encoder.state_dict().values()))


def test_half_storage_halves_the_file_and_loads_into_float32(trained, tmp_path):
    folder, _ = trained
    package(folder / "model.pth", tmp_path / "full.pth")
    config = package(folder / "model.pth", tmp_path / "half.pth", half=True)
    assert (tmp_path / "half.pth").stat().st_size < 0.6 * (tmp_path / "full.pth").stat().st_size
    model = build("model", config)
    load_checkpoint(model, tmp_path / "half.pth")
    assert all(p.dtype == torch.float32 for p in model.parameters())


def test_an_encoder_of_another_shape_is_refused(trained, tmp_path):
    folder, _ = trained
    save_checkpoint(build("image_encoder", {"name": "small_unet", "widths": [8, 8, 8, 8]}), tmp_path / "other.pth")
    with pytest.raises(CheckpointError, match=r"shape mismatches: pixel_encoder\.stages"):
        package(folder / "model.pth", tmp_path / "p.pth", pixel_encoder=tmp_path / "other.pth")
    assert not (tmp_path / "p.pth").exists()  # nothing written


def test_a_lightning_checkpoint_of_the_run_packages_with_the_run_config(trained, tmp_path):
    folder, _ = trained
    model_state = torch.load(folder / "model.pth", weights_only=True)
    torch.save({"state_dict": {f"model.{k}": v for k, v in model_state["model"].items()}, "epoch": 0},
               tmp_path / "step.ckpt")
    (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml({"model": model_state["config"], "seed": 1}))
    with pytest.raises(CheckpointError, match="pass the run's config.yaml"):
        package(tmp_path / "step.ckpt", tmp_path / "p.pth")
    config = package(tmp_path / "step.ckpt", tmp_path / "p.pth", run_config=tmp_path / "config.yaml")
    assert config == model_state["config"]
    packaged = torch.load(tmp_path / "p.pth", weights_only=True)["model"]
    assert all(torch.equal(packaged[k], v) for k, v in model_state["model"].items())


def _extracting_encoder(checkpoint, tmp_path, monkeypatch):
    """The encoder `coff extract-pixel-features --checkpoint CHECKPOINT` would extract with."""
    import argparse

    from coff.cli.extract_pixel_features import add_parser

    used = {}
    monkeypatch.setattr("coff.cross_modal.pixel_features.extract_folder", lambda *a, **k: used.update(encoder=a[4]) or [])
    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["extract-pixel-features", "--fragments", str(tmp_path), "--frames", str(tmp_path),
                              "--out", str(tmp_path / "out"), "--checkpoint", str(checkpoint)])
    assert args.func(args) == 0
    return used["encoder"]


def test_a_packaged_models_pixel_encoder_serves_wherever_an_encoder_checkpoint_does(trained, tmp_path, monkeypatch):
    folder, encoder = trained
    package(folder / "model.pth", tmp_path / "p.pth", pixel_encoder=folder / "encoder.pth", half=True)
    assert torch.load(tmp_path / "p.pth", weights_only=True)["package"]["pixel_encoder"] == "encoder.pth"
    expected = {k: v.half().float() for k, v in encoder.state_dict().items()}  # stored as float16, loaded as float32
    extracting = _extracting_encoder(tmp_path / "p.pth", tmp_path, monkeypatch)
    configured = build("image_encoder", {**embedded_config(folder / "model.pth")["pixel_encoder"], "checkpoint": str(tmp_path / "p.pth")})
    for built in (extracting, configured):  # the extractor's --checkpoint, a model config's pixel_encoder.checkpoint
        assert all(torch.equal(built.state_dict()[k], v) for k, v in expected.items())


def test_a_model_whose_encoder_may_be_random_does_not_serve_as_one(trained, tmp_path, monkeypatch):
    folder, _ = trained  # model.pth as coff train writes it: its encoder copy was never loaded from anywhere
    with pytest.raises(CheckpointError, match="pixel encoder may be a random copy .*package_model --pixel-encoder"):
        _extracting_encoder(folder / "model.pth", tmp_path, monkeypatch)


def test_the_shipped_model_carries_its_pixel_encoder():
    from tests.conftest import REPO_ROOT

    shipped = REPO_ROOT / "coff" / "weights" / "coff_mini_synthetic.pth"
    config = embedded_config(shipped)["pixel_encoder"]
    encoder = build("image_encoder", {**config, "checkpoint": str(shipped)})
    state = torch.load(shipped, weights_only=True)["model"]
    assert all(torch.equal(v, state[f"pixel_encoder.{k}"].float()) for k, v in encoder.state_dict().items())
