"""Predator's losses: parity with the official MetricLoss on the fixture pair (losses.json), the GT
correspondences, the class balancing and the epoch-wise saliency switch."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from coff.losses.predator import (PredatorTargets, PredatorTotalLoss, balanced_bce, ground_truth_point_correspondences,
                                  predator_targets)
from coff.containers import ModelInputs
from coff.registry import build
from tests.fixture_utils import load_predator_fixture


@pytest.fixture(scope="module")
def fixture_losses(shared_path):
    """The train-mode forward of the fixture pair, its targets with the official circle-loss draw, and
    the losses of ``predator_total`` (the official weights: w_s = 0 at the start)."""
    fixture = load_predator_fixture(shared_path("fixtures", "predator_3dmatch"))
    model = fixture.model
    model.train()
    try:
        with torch.enable_grad():
            out = model(fixture.pyramid, estimate=False)
            corr = torch.from_numpy(fixture.arrays["correspondences"]).long()[:, [1, 0]]  # (i_src, j_tgt) -> (ref, src)
            targets = PredatorTargets(torch.from_numpy(fixture.arrays["transform_src_to_tgt"]).float(), corr,
                                      circle_choice=torch.from_numpy(fixture.outputs["loss_circle_corr_choice"]))
            parts = PredatorTotalLoss()(out, targets)
            model.zero_grad()
            parts["loss"].backward()
            grad_norm = float(torch.sqrt(sum((p.grad.double() ** 2).sum() for p in model.parameters() if p.grad is not None)))
    finally:
        model.eval()
        model.zero_grad()
    reference = json.loads((fixture.folder / "losses.json").read_text())
    return fixture, parts, grad_norm, reference


@pytest.mark.parametrize("ours, official", [
    ("circle", "circle_loss"), ("overlap", "overlap_loss"), ("saliency", "saliency_loss"), ("loss", "total_loss_weighted"),
    ("recall", "recall"), ("overlap_precision", "overlap_precision"), ("overlap_recall", "overlap_recall"),
    ("saliency_precision", "saliency_precision"), ("saliency_recall", "saliency_recall")])
def test_losses_match_the_official(fixture_losses, ours, official):
    _, parts, _, reference = fixture_losses
    assert float(parts[ours].detach()) == pytest.approx(reference[official], rel=1e-6, abs=1e-12)


def test_gradient_norm_matches_the_official(fixture_losses):
    _, _, grad_norm, reference = fixture_losses
    assert grad_norm == pytest.approx(reference["grad_global_l2_norm_of_total"], rel=1e-5)


def test_ground_truth_correspondences_are_the_official_ones(shared_path):
    fixture = load_predator_fixture(shared_path("fixtures", "predator_3dmatch"))
    pyramid = fixture.pyramid
    inputs = ModelInputs(pyramid, transform=torch.from_numpy(fixture.arrays["transform_src_to_tgt"]).float())
    ours = predator_targets(inputs, 0.0375).point_corr.numpy()
    official = fixture.arrays["correspondences"][:, [1, 0]]
    assert ours.shape == official.shape
    assert set(map(tuple, ours.tolist())) == set(map(tuple, official.tolist()))
    assert np.array_equal(ours[:, 1], np.sort(ours[:, 1], kind="stable"))  # src order, as the official list


def test_correspondences_of_a_translated_copy_pair_every_point_with_itself():
    points = np.random.default_rng(0).uniform(0, 1, (200, 3)) * [4, 4, 1]
    shift = np.eye(4)
    shift[:3, 3] = [0.3, -0.2, 0.1]
    corr = ground_truth_point_correspondences(points, points - shift[:3, 3], shift, radius=1e-6)
    assert np.array_equal(corr, np.stack([np.arange(200), np.arange(200)], axis=1))


def test_balanced_bce_weights_each_class_by_the_other_ones_share():
    prediction = torch.tensor([0.9, 0.2, 0.3, 0.4])
    labels = torch.tensor([1.0, 0.0, 0.0, 0.0])
    loss, precision, recall = balanced_bce(prediction, labels)
    bce = torch.nn.functional.binary_cross_entropy(prediction, labels, reduction="none")
    assert float(loss) == pytest.approx(float((0.75 * bce[0] + 0.25 * bce[1:].sum()) / 4))
    assert (precision, recall) == (1.0, 1.0)


def test_saliency_weight_switches_with_validation_recall_every_epoch():
    loss = build("loss", {"name": "predator_total"})
    assert float(loss.weight_saliency) == 0.0  # official: off until the recall is high enough
    loss.on_validation_end({"val/recall": 0.31})
    assert float(loss.weight_saliency) == 1.0
    loss.on_validation_end({"val/recall": 0.2})
    assert float(loss.weight_saliency) == 0.0  # re-decided each epoch
    assert "weight_saliency" in loss.state_dict()  # checkpointed with the run
    always = build("loss", {"name": "predator_total", "saliency_switch": False, "weight_saliency": 0.5})
    always.on_validation_end({"val/recall": 0.0})
    assert float(always.weight_saliency) == 0.5


def test_circle_log_scale_is_configurable(fixture_losses):
    fixture, parts, _, _ = fixture_losses
    model = fixture.model
    with torch.no_grad():
        out = model(fixture.pyramid, estimate=False)
    corr = torch.from_numpy(fixture.arrays["correspondences"]).long()[:, [1, 0]]
    targets = PredatorTargets(torch.from_numpy(fixture.arrays["transform_src_to_tgt"]).float(), corr,
                              circle_choice=torch.from_numpy(fixture.outputs["loss_circle_corr_choice"]))
    official = build("loss", {"name": "predator_circle"})(out, targets)["circle"]
    configured = build("loss", {"name": "predator_circle", "log_scale": 24.0})(out, targets)["circle"]
    assert float(official) == pytest.approx(float(parts["circle"].detach()), rel=1e-6)
    assert abs(float(configured) - float(official)) > 1e-3
