"""The CoFF model's fusion modes on the coff_3dmatch fixture inputs, with a small seeded model:
all_valid uses no ground truth, oracle_gt needs it and says so, predicted fuses matched pairs."""

from __future__ import annotations

import logging

import pytest
import torch

from coff.matchers.targets import ground_truth_node_correspondences
from coff.models.coff import CoFFModel
from coff.models.geotransformer import GeoTransformerModel
from tests.fixture_utils import runs_without_and_with_ground_truth


def small_coff(**kwargs):
    torch.manual_seed(0)
    return CoFFModel(backbone={"name": "kpconv_fpn", "input_dim": 129, "init_dim": 32, "group_norm": 8},
                     matcher={"name": "geotransformer", "input_dim": 512}, **kwargs).eval()


@pytest.fixture(scope="module")
def all_valid_runs(coff_inputs):
    return runs_without_and_with_ground_truth(small_coff(), coff_inputs)


def test_all_valid_needs_no_ground_truth_and_ignores_one(all_valid_runs):
    without, with_gt = all_valid_runs
    for key, value in without.tensors().items():
        assert torch.equal(value, with_gt.tensors()[key]), key
    assert without.uses_ground_truth is False and without.selection == "all_valid"


def test_all_valid_fuses_every_superpoint_with_a_patch(coff_inputs, all_valid_runs):
    _, _, patches, _ = coff_inputs
    out, _ = all_valid_runs
    n_ref_c, n_ref_p = out.ref_points_c.shape[0], int(patches.lengths[0])
    assert torch.equal(out.fused_ref_nodes, patches.superpoint_index[:n_ref_p])
    assert torch.equal(out.fused_src_nodes, patches.superpoint_index[n_ref_p:] - n_ref_c)
    untouched = torch.ones(n_ref_c, dtype=torch.bool)
    untouched[out.fused_ref_nodes] = False
    assert torch.equal(out.ref_feats_c[untouched], out.ref_feats_c_prefusion[untouched])
    assert torch.equal(out.ref_feats_c[out.fused_ref_nodes], out.ref_feats_c_fuse)


def test_oracle_gt_refuses_without_ground_truth(coff_inputs):
    pyramid, pixel, patches, _ = coff_inputs
    with pytest.raises(ValueError, match="oracle_gt .* needs the GT transform"):
        small_coff(select="oracle_gt")(pyramid, pixel, patches)


def test_oracle_gt_fuses_ground_truth_pairs_and_marks_it(coff_inputs, caplog):
    pyramid, pixel, patches, gt = coff_inputs
    with caplog.at_level(logging.WARNING), torch.no_grad():
        out = small_coff(select="oracle_gt")(pyramid, pixel, patches, ground_truth=gt)
    assert out.uses_ground_truth is True and "uses the ground truth" in caplog.text
    truth = ground_truth_node_correspondences(out.ref_points_c, out.src_points_c, out.partition("ref"),
                                              out.partition("src"), gt, 0.05)
    truth_pairs = {tuple(p) for p in truth.indices.tolist()}
    assert len(out.fusion_pairs) > 0 and {tuple(p) for p in out.fusion_pairs.tolist()} <= truth_pairs
    assert out.fusion_pair_overlaps.shape[0] == out.fusion_pairs.shape[0]


def test_predicted_fuses_matched_pairs_without_ground_truth(coff_inputs):
    pyramid, pixel, patches, _ = coff_inputs
    with torch.no_grad():
        out = small_coff(select="predicted")(pyramid, pixel, patches)
    assert out.uses_ground_truth is False and out.fusion_pairs.shape[1] == 2
    n_ref_c, n_ref_p = out.ref_points_c.shape[0], int(patches.lengths[0])
    ref_with_patch = set(patches.superpoint_index[:n_ref_p].tolist())
    src_with_patch = {i - n_ref_c for i in patches.superpoint_index[n_ref_p:].tolist()}
    assert all(a in ref_with_patch and b in src_with_patch for a, b in out.fusion_pairs.tolist())
    assert 0 < out.fusion_pairs.shape[0] <= 256


def test_stage_switches(coff_inputs):
    pyramid, pixel, patches, _ = coff_inputs
    geometry_only = CoFFModel(backbone={"name": "kpconv_fpn", "input_dim": 1, "init_dim": 32, "group_norm": 8},
                              matcher={"name": "geotransformer", "input_dim": 512}, pixel_features=False,
                              fusion="none").eval()
    assert geometry_only.patch_encoder is None
    with torch.no_grad():
        out = geometry_only(pyramid, None, patches)
    assert torch.equal(out.ref_feats_c, out.ref_feats_c_prefusion) and out.input_feats.shape[1] == 1
    with pytest.raises(ValueError, match="needs a backbone with input_dim 129"):
        CoFFModel(backbone={"name": "kpconv_fpn", "input_dim": 1})
    with pytest.raises(ValueError, match=r"pixel features of shape \(34930, 128\)"):
        small_coff()(pyramid, pixel[:10], patches)
    with pytest.raises(ValueError, match="select must be one of all_valid, predicted, oracle_gt"):
        small_coff(select="gt")


def test_fpfh_input_goes_between_the_pixel_features_and_the_one(coff_inputs):
    pyramid, pixel, patches, _ = coff_inputs
    model = CoFFModel(backbone={"name": "kpconv_fpn", "input_dim": 162, "init_dim": 32, "group_norm": 8},
                      matcher={"name": "geotransformer", "input_dim": 512}, input_features="fpfh").eval()
    feats = model.input_features(pyramid, pixel)
    geometric = GeoTransformerModel.input_features(model, pyramid)  # [FPFH / 100 | 1], tested with the twin
    assert geometric.shape[1] == 34
    assert torch.equal(feats, torch.cat([pixel.float(), geometric], dim=1))
    with pytest.raises(ValueError, match="input_features=fpfh needs a backbone with input_dim 162, got 129"):
        CoFFModel(backbone={"name": "kpconv_fpn", "input_dim": 129}, input_features="fpfh")


def test_training_path_fuses_the_given_pairs(coff_inputs):
    pyramid, pixel, patches, gt = coff_inputs
    model = small_coff()
    with torch.no_grad():
        first = model(pyramid, pixel, patches)
        truth = ground_truth_node_correspondences(first.ref_points_c, first.src_points_c, first.partition("ref"),
                                                  first.partition("src"), gt, 0.05)
        usable = CoFFModel.pairs_with_patches(truth, patches, tuple(pyramid.lengths[-1].tolist()))
        given = type(usable)(usable.indices[:7], usable.scores[:7])
        out = model(pyramid, pixel, patches, fusion_pairs=given)
    assert 0 < len(usable) <= len(truth)
    assert torch.equal(out.fusion_pairs, given.indices) and out.selection == "given_pairs"
    assert out.uses_ground_truth is True and torch.equal(out.fused_ref_nodes, given.indices[:, 0])
