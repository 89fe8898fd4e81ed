"""The superpoint-collapse diagnostic: swapping a pair's clouds, and the report on a seeded model."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf

from coff.checkpoints import save_checkpoint
from coff.containers import PairItem
from coff.registry import build
from coff.tools.feature_collapse import main, swapped


def test_swapping_exchanges_the_clouds_and_inverts_the_transform():
    rng = np.random.default_rng(0)
    transform = np.eye(4)
    transform[:3, 3] = [1.0, 2.0, 3.0]
    item = PairItem("s", 3, 7, rng.random((10, 3)), rng.random((12, 3)), transform,
                    ref_pixel_feats=np.zeros((10, 128), np.float32), src_pixel_feats=np.ones((12, 128), np.float32))
    flipped = swapped(item)
    assert (flipped.ref_id, flipped.src_id) == (7, 3)
    assert flipped.ref_points is item.src_points and flipped.src_pixel_feats is item.ref_pixel_feats
    np.testing.assert_allclose(flipped.transform @ item.transform, np.eye(4), atol=1e-12)


def test_report_on_a_seeded_coff_model(synthetic_tiny, tmp_path, capsys):
    root, _ = synthetic_tiny
    with initialize_config_module(version_base=None, config_module="coff.conf"):
        cfg = compose("train", overrides=["experiment=tiny_synthetic", f"data.train.root={root}",
                                          "model.pyramid.neighbor_limits=[20,20,20,20]"])
    config = OmegaConf.to_container(cfg.model, resolve=True)
    torch.manual_seed(0)
    save_checkpoint(build("model", config), tmp_path / "model.pth", config=config)
    data = [f"dataset.root={root}", "dataset.benchmark=train", "dataset.split=train", "dataset.pixel_features=false"]
    assert main(["--checkpoint", str(tmp_path / "model.pth"), "--dataset", "threedmatch", "--pairs", "0", *data]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("pair 0 (") and "geo_spread" in lines[0] and lines[1].startswith("pair 0 swapped")
    assert "backbone_spread" in lines[0]  # the transformer's input, to tell where a collapse starts
    spreads = [float(v) for v in re.findall(r"spread ref ([0-9.]+) src ([0-9.]+)", lines[0])[0]]
    assert all(0.001 < v < 1 for v in spreads)  # untrained: the superpoints differ
    cosines = [float(v) for v in lines[-1].split()]
    assert len(cosines) == 2 and cosines[1] == pytest.approx(1.0) and cosines[0] < 0.9999
    with pytest.raises(SystemExit):
        main(["--checkpoint", str(tmp_path / "model.pth"), "--dataset", "threedmatch", "--pairs", "99999", *data])
    assert "the dataset has" in capsys.readouterr().err
