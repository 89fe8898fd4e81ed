"""Model ``coff_predator`` (CoFF inside Predator, SPEC_PREDATOR 8) on the coff_3dmatch fixture inputs
with a small seeded model: the geometry-only configuration is Predator exactly, the three selections
behave as in model ``coff``, both fusion placements, the training targets, and registering raw RGB-D
fragments with ``coff register``."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import torch

from coff.checkpoints import save_checkpoint
from coff.containers import ModelInputs
from coff.registry import build
from tests.cli.test_register import run_cli
from tests.conftest import REPO_ROOT
from tests.fixture_utils import runs_without_and_with_ground_truth

SYNTHETIC = REPO_ROOT / "examples" / "synthetic_pair"
SMALL = {"backbone": {"name": "predator", "input_dim": 129, "init_dim": 16, "gnn_dim": 32},
         "fusion": {"name": "linear_concat"},  # its widths follow the node features (gnn_dim 32)
         "matcher": {"name": "predator_sampling", "num_points": 500},
         "estimator": {"name": "ransac", "max_iterations": 2000, "confidence": 1.0, "refine_iterations": 0, "seed": 0}}


def small(**kwargs):
    torch.manual_seed(0)
    return build("model", {"name": "coff_predator", **SMALL, **kwargs}).eval()


@pytest.fixture(scope="module")
def all_valid_runs(coff_inputs):
    return runs_without_and_with_ground_truth(small(), coff_inputs)


def test_geometry_only_coff_predator_is_predator(coff_inputs):
    pyramid, _, _, _ = coff_inputs
    geometry = {**SMALL, "backbone": {**SMALL["backbone"], "input_dim": 1}}
    torch.manual_seed(0)
    predator = build("model", {"name": "predator", **{k: geometry[k] for k in ("backbone", "matcher", "estimator")}}).eval()
    coff = build("model", {"name": "coff_predator", **geometry, "pixel_features": False, "fusion": "none"}).eval()
    coff.load_state_dict(predator.state_dict())
    with torch.no_grad():
        a, b = predator(pyramid, estimate=False), coff(pyramid, estimate=False)
    for name in ("feats", "overlap", "saliency", "node_feats"):
        assert torch.equal(getattr(a.features, name), getattr(b.features, name)), name
    assert b.fused_ref_nodes.numel() == 0 and b.uses_ground_truth is False


def test_all_valid_fuses_every_node_with_a_patch_and_ignores_a_ground_truth(coff_inputs, all_valid_runs):
    _, _, patches, _ = coff_inputs
    out, with_gt = all_valid_runs
    for key, value in out.tensors().items():
        assert torch.equal(value, with_gt.tensors()[key]), key
    n_ref_c, n_ref_p = out.ref_points_c.shape[0], int(patches.lengths[0])
    assert torch.equal(out.fused_ref_nodes, patches.superpoint_index[:n_ref_p])
    assert torch.equal(out.fused_src_nodes, patches.superpoint_index[n_ref_p:] - n_ref_c)
    assert out.selection == "all_valid" and out.uses_ground_truth is False
    assert out.ref_mlp_input.shape == (n_ref_p, 32 + 256)  # [normalised node feature, patch feature]
    assert out.estimated_transform.shape == (4, 4)


def test_oracle_gt_needs_the_ground_truth_fuses_its_pairs_and_says_so(coff_inputs, caplog):
    pyramid, pixel, patches, gt = coff_inputs
    model = small(select="oracle_gt")
    with pytest.raises(ValueError, match="oracle_gt .* needs the GT transform"):
        model(pyramid, pixel, patches)
    with caplog.at_level(logging.WARNING), torch.no_grad():
        out = model(pyramid, pixel, patches, ground_truth=gt)
    assert out.uses_ground_truth is True and "uses the ground truth" in caplog.text
    truth = model.ground_truth_node_pairs(pyramid, gt)
    pairs = {tuple(p) for p in truth.indices.tolist()}
    assert len(out.fusion_pairs) > 0 and all(tuple(p) in pairs for p in out.fusion_pairs.tolist())


def test_predicted_fuses_matched_node_pairs_that_have_patches(coff_inputs):
    pyramid, pixel, patches, _ = coff_inputs
    with torch.no_grad():
        out = small(select="predicted")(pyramid, pixel, patches)
    assert out.selection == "predicted" and not out.uses_ground_truth and 0 < len(out.fusion_pairs) <= 256
    has = torch.zeros(pyramid.points[-1].shape[0], dtype=torch.bool)
    has[patches.superpoint_index] = True
    n_ref = out.ref_points_c.shape[0]
    assert has[out.fusion_pairs[:, 0]].all() and has[out.fusion_pairs[:, 1] + n_ref].all()


def test_fusion_before_the_gnn_feeds_image_features_to_the_attention(coff_inputs, all_valid_runs):
    pyramid, pixel, patches, _ = coff_inputs
    after, _ = all_valid_runs
    with torch.no_grad():
        before = small(fusion_placement="before_gnn")(pyramid, pixel, patches)
    assert torch.equal(before.features.bottleneck, after.features.bottleneck)
    assert not torch.allclose(before.features.gnn_layers[0], after.features.gnn_layers[0])
    with pytest.raises(ValueError, match="fusion_placement must be one of after_projection, before_gnn"):
        small(fusion_placement="inside")


def test_training_targets_and_the_patch_loss_on_the_bottleneck_nodes(coff_inputs):
    pyramid, pixel, patches, gt = coff_inputs
    model = small()
    model.train()
    data = ModelInputs(pyramid, pixel, patches, gt)
    options = {"overlap_radius": 0.0375, "num_patch_pairs": 16, "fusion_selection": "all_valid"}
    targets = model.training_targets(data, options, [7351, 0])
    assert len(targets.gt_node_corr) > 0 and 0 < len(targets.patch_pairs) <= 16 and targets.point_corr.shape[1] == 2
    out = model.training_forward(data, targets, options, training=True)
    parts = build("loss", {"name": "predator_total"})(out, targets)
    assert {"circle", "overlap", "saliency", "img"} <= set(parts) and torch.isfinite(parts["loss"])
    parts["loss"].backward()
    assert model.patch_encoder.encoder.conv1.weight.grad.abs().sum() > 0  # the patch loss trains PatchNet
    assert model.fusion.linear.weight.grad.abs().sum() > 0


def test_register_raw_rgbd_fragments_with_their_views(tmp_path):
    config = {"name": "coff_predator", **SMALL, "pixel_encoder": {"name": "small_unet", "widths": [8, 8, 16, 16]}}
    torch.manual_seed(0)
    checkpoint = tmp_path / "coff_predator.pth"
    save_checkpoint(build("model", config), checkpoint, config=config)
    out = tmp_path / "r.json"
    proc = run_cli("register", SYNTHETIC / "ref.npz", SYNTHETIC / "src.npz", "--ref-views", SYNTHETIC / "ref_views.json",
                   "--src-views", SYNTHETIC / "src_views.json", "--checkpoint", checkpoint, "--out", out)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(out.read_text())
    assert result["pipeline"] == "coff_predator" and result["num_correspondences"] == 500
    assert result["info"]["ref_pixel_coverage"] > 0.5 and result["info"]["src_patch_coverage"] > 0.5
    assert np.array(result["transform"]).shape == (4, 4)
