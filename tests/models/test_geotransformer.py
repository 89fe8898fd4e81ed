"""GeoTransformer's geometry-only input options (docs/results.md 3.2): the official constant 1 per
point, or each cloud's FPFH before it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf

from coff.backbones.fpfh import FPFHDescriptor
from coff.registry import build

SYNTHETIC = Path(__file__).resolve().parents[2] / "examples" / "synthetic_pair"


def _model(*overrides: str):
    with initialize_config_module(version_base=None, config_module="coff.conf"):
        cfg = compose("train", overrides=["experiment=mini_synthetic_geometry", "data.train.root=/unused",
                                          "model.pyramid.neighbor_limits=[29,28,31,30]", *overrides])
    torch.manual_seed(0)
    return build("model", OmegaConf.to_container(cfg.model, resolve=True)).eval()


@pytest.fixture(scope="module")
def pair():
    return tuple(np.load(SYNTHETIC / f"{side}.npz")["xyz"].astype(np.float64) for side in ("ref", "src"))


def test_fpfh_input_is_each_clouds_own_fpfh_over_100_then_a_one(pair):
    model = _model("model.input_features=fpfh", "backbone.input_dim=34")
    pyramid = model.build_pyramid(*pair)
    feats = model.input_features(pyramid)
    n_ref = int(pyramid.lengths[0][0])
    assert feats.shape == (pyramid.points[0].shape[0], 34) and torch.equal(feats[:, 33], torch.ones(len(feats)))
    describe = FPFHDescriptor(voxel_size=model.voxel_size)
    for rows, cloud in ((feats[:n_ref], pyramid.points[0][:n_ref]), (feats[n_ref:], pyramid.points[0][n_ref:])):
        # computed per cloud, not on the stacked pair (whose neighbourhoods would mix the two clouds)
        torch.testing.assert_close(rows[:, :33], torch.from_numpy(describe(cloud.numpy()) / 100.0).float())
    out = model(pyramid)
    assert out.ref_feats_c.shape[1] == out.src_feats_c.shape[1] and torch.isfinite(out.estimated_transform).all()


def test_the_official_input_stays_a_constant_one(pair):
    model = _model()
    feats = model.input_features(model.build_pyramid(*pair))
    assert model.geometric_input == "ones" and torch.equal(feats, torch.ones((len(feats), 1)))


def test_an_input_and_a_backbone_width_that_disagree_are_refused():
    with pytest.raises(ValueError, match="input_features=fpfh needs a backbone with input_dim 34, got 1"):
        _model("model.input_features=fpfh")
    with pytest.raises(ValueError, match=r"input_features must be one of \['fpfh', 'ones'\], got 'normals'"):
        _model("model.input_features=normals")
