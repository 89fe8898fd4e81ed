"""The superpoint-separability probe: pooled FPFH per patch, and how far above chance it matches."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf

from coff.backbones.fpfh import FPFHDescriptor
from coff.checkpoints import save_checkpoint
from coff.containers import PairItem
from coff.registry import build
from coff.tools.superpoint_separability import main, pooled_fpfh, separability
from coff.training.module import DEFAULT_TRAINING


@pytest.fixture(scope="module")
def seeded(synthetic_tiny, tmp_path_factory):
    root, _ = synthetic_tiny
    with initialize_config_module(version_base=None, config_module="coff.conf"):
        cfg = compose("train", overrides=["experiment=tiny_synthetic", f"data.train.root={root}", "model=geotransformer",
                                          "model.pyramid.neighbor_limits=[20,20,20,20]", "backbone.input_dim=1"])
    config = OmegaConf.to_container(cfg.model, resolve=True)
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("separability") / "model.pth"
    model = build("model", config).eval()
    save_checkpoint(model, path, config=config)
    data = [f"dataset.root={root}", "dataset.benchmark=train", "dataset.split=train"]
    return config, path, data


def _terrain() -> np.ndarray:
    """A 3 x 3 m height field of random bumps: no two places alike (unlike the synthetic rooms' repeats)."""
    rng = np.random.default_rng(0)
    x, y = np.meshgrid(np.arange(0, 3, 0.02), np.arange(0, 3, 0.02))
    bumps = zip(rng.uniform(-0.4, 0.4, 40), rng.uniform(0, 3, 40), rng.uniform(0, 3, 40), rng.uniform(0.1, 0.4, 40))
    z = sum(a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s**2)) for a, cx, cy, s in bumps)
    return np.stack([x.ravel(), y.ravel(), z.ravel()], 1)


def test_pooled_fpfh_is_the_normalised_mean_over_each_patchs_points():
    points = torch.from_numpy(_terrain()[::7]).float()
    patches = SimpleNamespace(knn_indices=torch.tensor([[0, 5, 9], [3, 3, len(points)]]),  # last: the padding index
                              knn_masks=torch.tensor([[True, True, False], [True, True, False]]))
    fpfh = torch.from_numpy(FPFHDescriptor(voxel_size=0.08)(points.numpy()))
    expected = torch.nn.functional.normalize(torch.stack([fpfh[[0, 5]].mean(0), fpfh[3]]), dim=1)
    torch.testing.assert_close(pooled_fpfh(points, patches, 0.08), expected)


def test_a_cloud_against_its_own_copy_is_told_apart_by_fpfh_far_above_chance(seeded):
    config, _, _ = seeded
    torch.manual_seed(0)  # few picks, so that all can be right (the preset's 256 outnumber the true pairs)
    model = build("model", {**config, "matcher": {**config["matcher"], "num_correspondences": 8}}).eval()
    terrain = _terrain()
    row = separability(model, PairItem("terrain", 0, 1, terrain, terrain.copy(), np.eye(4)), DEFAULT_TRAINING)
    # measured: fpfh 0.75 (6 of 8 picks; the other two are look-alike bumps), chance 0.008, untrained model 1.0
    assert row["chance"] < 0.02 and row["fpfh"] >= 0.5 and 0.0 <= row["model"] <= 1.0


def test_the_command_prints_a_row_per_pair_and_the_means(seeded, capsys):
    _, path, data = seeded
    assert main(["--checkpoint", str(path), "--dataset", "threedmatch", "--stride", "1000", *data]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[1].startswith("0 (") and lines[-1].startswith("mean over 1 pairs: model ")
    with pytest.raises(SystemExit):
        main(["--checkpoint", str(path), "--dataset", "threedmatch", "--stride", "0", *data])
    assert "--stride must be a positive integer, got 0" in capsys.readouterr().err
