"""The losses of SPEC 9 on small cases computed by hand, their invariants (detached weights, the
neutral entries' exp(0), empty sets), and one training step of a tiny model on a real pair."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from coff.containers import PairItem
from coff.data.io import voxel_downsample
from coff.losses import (
    CoarseCircleLoss,
    PatchCircleLoss,
    PointNLLLoss,
    TotalLoss,
    TrainingTargets,
    point_nll_loss,
    training_targets,
    weighted_circle_loss,
)
from coff.matchers.targets import NodeCorrespondences, SuperpointTargetSampler
from coff.models.geotransformer import GeoTransformerModel
from coff.registry import build
from tests.conftest import REPO_ROOT


def softplus(x):
    return math.log1p(math.exp(x))


def lse(xs):
    return math.log(sum(math.exp(x) for x in xs))


# d (2 x 3); GT overlaps O: (0,0) 0.64 and (1,1) 0.25 positive, (1,2) 0.05 neutral (0 < O <= 0.1), rest 0.
D = [[0.5, 1.0, 1.2], [0.3, 0.2, 1.5]]
O = [[0.64, 0.0, 0.0], [0.0, 0.25, 0.05]]
# By hand: w+ = max(0, d - 0.1) sqrt(O): (0,0) 0.4 * 0.8 = 0.32, (1,1) 0.1 * 0.5 = 0.05;
# w- = max(0, 1.4 - d) on negatives: (0,1) 0.4, (0,2) 0.2, (1,0) 1.1; (1,2) is neither -> 0.
# Logits 24 (d - 0.1) w+: (0,0) 24 * 0.4 * 0.32 = 3.072, (1,1) 24 * 0.1 * 0.05 = 0.12;
# 24 (1.4 - d) w-: (0,1) 24 * 0.4 * 0.4 = 3.84, (0,2) 24 * 0.2 * 0.2 = 0.96, (1,0) 24 * 1.1 * 1.1 = 29.04;
# every other entry has logit 0 and still adds exp(0) = 1. Column 2 has no positive: not a valid column.
ROW0 = softplus(lse([3.072, 0, 0]) + lse([0, 3.84, 0.96])) / 24
ROW1 = softplus(lse([0, 0.12, 0]) + lse([29.04, 0, 0])) / 24
COL0 = softplus(lse([3.072, 0]) + lse([0, 29.04])) / 24
COL1 = softplus(lse([0, 0.12]) + lse([3.84, 0])) / 24
HAND_2X3 = ((ROW0 + ROW1) / 2 + (COL0 + COL1) / 2) / 2  # = 0.771247853829...


def masks(overlaps: torch.Tensor):
    pos = overlaps > 0.1
    return pos, overlaps == 0, torch.sqrt(overlaps * pos)


def test_weighted_circle_loss_matches_the_hand_computed_2x3_case():
    d = torch.tensor(D, dtype=torch.float64)
    loss = weighted_circle_loss(d, *masks(torch.tensor(O, dtype=torch.float64)))
    assert loss.item() == pytest.approx(HAND_2X3, rel=1e-12)
    assert HAND_2X3 == pytest.approx(0.7712478538, abs=1e-9)
    # without the neutral entries' exp(0) terms (e.g. row 0's LP = 3.072 alone) the value would differ
    assert softplus(3.072 + lse([3.84, 0.96])) / 24 != pytest.approx(ROW0, rel=1e-3)


def test_weights_are_detached_and_the_gradient_is_the_frozen_weight_formula():
    d = torch.tensor(D, dtype=torch.float64, requires_grad=True)
    overlaps = torch.tensor(O, dtype=torch.float64)
    pos, neg, scales = masks(overlaps)
    scales.requires_grad_(True)
    weighted_circle_loss(d, pos, neg, scales).backward()
    assert scales.grad is None or torch.count_nonzero(scales.grad) == 0  # no gradient reaches the weights

    # the same loss with the hand weights as constants: its gradient w.r.t. d is the loss's gradient
    w_pos = torch.tensor([[0.32, 0, 0], [0, 0.05, 0]], dtype=torch.float64)
    w_neg = torch.tensor([[0, 0.4, 0.2], [1.1, 0, 0]], dtype=torch.float64)
    d2 = torch.tensor(D, dtype=torch.float64, requires_grad=True)
    lp, ln = 24 * (d2 - 0.1) * w_pos, 24 * (1.4 - d2) * w_neg
    rows = torch.nn.functional.softplus(torch.logsumexp(lp, 1) + torch.logsumexp(ln, 1)) / 24
    cols = torch.nn.functional.softplus(torch.logsumexp(lp, 0) + torch.logsumexp(ln, 0)) / 24
    ((rows.mean() + cols[:2].mean()) / 2).backward()
    torch.testing.assert_close(d.grad, d2.grad, rtol=1e-12, atol=1e-14)


def test_empty_sets_give_an_attached_zero_instead_of_nan():
    d = torch.tensor(D, dtype=torch.float64, requires_grad=True)
    no_positive = torch.zeros(2, 3, dtype=torch.float64)
    loss = weighted_circle_loss(d, *masks(no_positive))  # OFF: mean over no valid row -> NaN
    assert loss.item() == 0.0 and loss.requires_grad
    loss.backward()
    assert torch.count_nonzero(d.grad) == 0
    empty = torch.zeros((0, 0), dtype=torch.float64, requires_grad=True)
    assert weighted_circle_loss(empty, *masks(empty.detach())).item() == 0.0


def unit(*xy):
    return torch.tensor(xy, dtype=torch.float64)


# Unit 2-D features: d(f, g) = sqrt(2 - 2 f.g): 0.8 -> sqrt(0.4), 0.6 -> sqrt(0.8), -1 -> 2, 0 -> sqrt(2).
REF = unit([1.0, 0.0], [0.0, 1.0])
SRC = unit([0.8, 0.6], [0.6, 0.8], [-1.0, 0.0])
A = 24 * 0.7 * (math.sqrt(0.4) - 0.1) ** 2  # positive (0,0): O = 0.49, scale 0.7, weight (d - 0.1) * 0.7
B = 24 * (1.4 - math.sqrt(0.8)) ** 2  # negatives at d = sqrt(0.8); d = 2 and sqrt(2) exceed 1.4: weight 0


def coarse_output(ref=REF, src=SRC, **extra):
    return SimpleNamespace(ref_feats_c=ref, src_feats_c=src, ref_points_c=torch.zeros(len(ref), 3),
                           src_points_c=torch.zeros(len(src), 3), **extra)


def gt(pairs, overlaps):
    return TrainingTargets(torch.eye(4), NodeCorrespondences(torch.tensor(pairs), torch.tensor(overlaps, dtype=torch.float64)))


def test_coarse_loss_by_hand():
    # GT: (0,0) 0.49 positive, (1,1) 0.05 neutral. Valid: row 0 (pos (0,0), neg (0,1)), column 0 (pos (0,0),
    # neg (1,0)). Row 0 logits: pos [A, 0, 0], neg [0, B, 0]; column 0: pos [A, 0], neg [0, B].
    loss = CoarseCircleLoss()(coarse_output(), gt([[0, 0], [1, 1]], [0.49, 0.05]))
    row0 = math.log1p((math.exp(A) + 2) * (math.exp(B) + 2)) / 24
    col0 = math.log1p((math.exp(A) + 1) * (math.exp(B) + 1)) / 24
    assert loss.item() == pytest.approx((row0 + col0) / 2, rel=1e-12)


def test_coarse_loss_on_fused_switch():
    out = coarse_output(ref_feats_c_prefusion=REF.flip(0), src_feats_c_prefusion=SRC)
    targets = gt([[0, 0], [1, 1]], [0.49, 0.05])
    fused, prefusion = CoarseCircleLoss()(out, targets), CoarseCircleLoss(on_fused=False)(out, targets)
    assert prefusion.item() == pytest.approx(CoarseCircleLoss()(coarse_output(ref=REF.flip(0)), targets).item())
    assert fused.item() != pytest.approx(prefusion.item())
    with pytest.raises(ValueError, match="pre-fusion features of a CoFF output"):
        CoarseCircleLoss(on_fused=False)(coarse_output(), targets)


def test_the_backbone_term_is_the_coarse_loss_on_the_normalised_backbone_features():
    """``on_backbone`` (deep supervision, docs/results.md 3.2): the circle loss of the backbone's
    superpoint features, scaled to unit length; ``total`` adds it only with ``weight_backbone`` > 0."""
    targets = gt([[0, 0], [1, 1]], [0.49, 0.05])
    out = coarse_output(ref=REF.flip(0), ref_feats_c_backbone=3.0 * REF, src_feats_c_backbone=0.5 * SRC)
    backbone = CoarseCircleLoss(on_backbone=True)(out, targets)
    assert backbone.item() == pytest.approx(CoarseCircleLoss()(coarse_output(), targets).item(), rel=1e-12)
    assert backbone.item() != pytest.approx(CoarseCircleLoss()(out, targets).item())
    class NoFineLoss(torch.nn.Module):  # the coarse fixture output has no fine matching
        def forward(self, output, targets):
            return torch.zeros((), dtype=torch.float64)

    total = build("loss", {"name": "total", "weight_backbone": 0.5})
    total.fine = NoFineLoss()
    parts = total(out, targets)
    assert parts["backbone"].item() == pytest.approx(backbone.item())
    assert parts["loss"].item() == pytest.approx(parts["coarse"].item() + 0.5 * backbone.item())
    default = build("loss", "total")
    default.fine = NoFineLoss()
    assert "backbone" not in default(out, targets)


def patch_output(pairs, ref_feats, src_feats):
    return SimpleNamespace(fusion_pairs=torch.tensor(pairs).reshape(-1, 2), ref_patch_feats=ref_feats,
                           src_patch_feats=src_feats, ref_points_c=torch.zeros(3, 3), src_points_c=torch.zeros(3, 3))


def test_patch_loss_by_hand_off_diagonal_entries_are_negatives():
    # Pairs (0,0) [GT 0.49] and (1,1) [GT 0.05: neutral diagonal]; the GT pair (0,1) (0.3) is off the diagonal of
    # the P x P matrix, so a negative. d = [[sqrt(.4), sqrt(.8)], [sqrt(.8), sqrt(.4)]]: valid are row 0 and
    # column 0 only, each with logits pos [A, 0], neg [0, B]  =>  L = log(1 + (e^A + 1)(e^B + 1)) / 24.
    out = patch_output([[0, 0], [1, 1]], REF, SRC[:2])
    loss = PatchCircleLoss()(out, gt([[0, 0], [0, 1], [1, 1]], [0.49, 0.3, 0.05]))
    assert loss.item() == pytest.approx(math.log1p((math.exp(A) + 1) * (math.exp(B) + 1)) / 24, rel=1e-12)
    assert loss.item() == pytest.approx(0.45450, abs=1e-4)


def test_patch_loss_is_a_zero_for_a_single_pair_and_for_unpaired_patches():
    ref = REF[:1].clone().requires_grad_(True)
    loss = PatchCircleLoss()(patch_output([[0, 0]], ref, SRC[:1]), gt([[0, 0]], [0.49]))  # OFF: NaN
    assert loss.item() == 0.0
    loss.backward()
    assert torch.count_nonzero(ref.grad) == 0
    unpaired = patch_output([], REF, SRC)  # select=all_valid: patches fused per cloud, no pairs
    assert PatchCircleLoss()(unpaired, gt([[0, 0]], [0.49])).item() == 0.0


def nll_case():
    """Two patch pairs of 2 x 2 points. GT moves src by +1 in z. Pair 0: ref (0,0,0) <-> src (0.01,0,-1)
    matches (1 cm); ref row 1 and src column 1 have no match -> dustbin labels (1,2) and (2,1).
    Pair 1: ref point 1 is padding (masked); ref 0 <-> src 1 (3 cm) matches; src 0 is unmatched -> (2,0)."""
    ref = torch.tensor([[[0, 0, 0], [1, 0, 0]], [[0, 0, 0], [0, 0, 0]]], dtype=torch.float32)
    src = torch.tensor([[[0.01, 0, -1], [5, 5, 5]], [[2, 0, -1], [0, 0, -0.97]]], dtype=torch.float32)
    ref_masks = torch.tensor([[True, True], [True, False]])
    src_masks = torch.ones(2, 2, dtype=torch.bool)
    transform = torch.eye(4)
    transform[2, 3] = 1.0
    scores = -torch.arange(1, 19, dtype=torch.float32).reshape(2, 3, 3) / 10  # A[p, j, l] = -(9p + 3j + l + 1)/10
    return SimpleNamespace(ref_node_corr_knn_points=ref, src_node_corr_knn_points=src, ref_node_corr_knn_masks=ref_masks,
                           src_node_corr_knn_masks=src_masks, matching_scores=scores), transform


def test_point_nll_by_hand_single_mean_over_all_labels():
    out, transform = nll_case()
    loss = PointNLLLoss()(out, TrainingTargets(transform, NodeCorrespondences(torch.zeros((0, 2)), torch.zeros(0))))
    labelled = [0.1, 0.6, 0.8, 1.1, 1.6]  # -A at (0,0,0), (0,1,2), (0,2,1), (1,0,1), (1,2,0)
    assert loss.item() == pytest.approx(sum(labelled) / 5, rel=1e-6)  # 0.84; per-pair means would give 0.925
    assert loss.item() != pytest.approx((sum(labelled[:3]) / 3 + sum(labelled[3:]) / 2) / 2, rel=1e-3)


def test_point_nll_without_patch_pairs_is_an_attached_zero():
    scores = torch.zeros((0, 65, 65), requires_grad=True)
    loss = point_nll_loss(scores, torch.zeros((0, 65, 65), dtype=torch.bool))
    assert loss.item() == 0.0 and loss.requires_grad


def test_registry_builds_every_loss_and_the_total_weights_its_parts():
    for name in ("weighted_circle", "patch_circle", "point_nll", "total"):
        build("loss", {"name": name})
    out, transform = nll_case()
    out.ref_feats_c, out.src_feats_c = REF, SRC
    targets = TrainingTargets(transform, NodeCorrespondences(torch.tensor([[0, 0]]), torch.tensor([0.49], dtype=torch.float64)))
    parts = TotalLoss(weight_coarse=2.0, weight_fine=0.5)(out, targets)
    assert set(parts) == {"loss", "coarse", "fine"}  # no patch features: no img part
    assert parts["loss"].item() == pytest.approx(2.0 * parts["coarse"].item() + 0.5 * parts["fine"].item(), rel=1e-6)


def test_one_training_step_of_a_tiny_model_on_a_real_pair():
    example = REPO_ROOT / "examples" / "redkitchen_0_6"
    ref = voxel_downsample(np.load(example / "ref.npy").astype(np.float32), 0.05)
    src = voxel_downsample(np.load(example / "src.npy").astype(np.float32), 0.05)
    torch.manual_seed(0)
    model = GeoTransformerModel(
        backbone={"name": "kpconv_fpn", "init_dim": 16, "group_norm": 8, "voxel_size": 0.05},
        matcher={"name": "geotransformer", "input_dim": 256, "hidden_dim": 64, "output_dim": 64, "num_heads": 2,
                 "blocks": ["self", "cross"]},
        pyramid={"voxel_size": 0.05})
    inputs = model.prepare(PairItem("redkitchen", 0, 6, ref, src, transform=np.load(example / "gt.npy")))
    targets = training_targets(model, inputs, SuperpointTargetSampler(seed=0))
    assert len(targets.gt_node_corr) > len(targets.node_targets) > 0
    assert bool((targets.node_targets.scores > 0.1).all()) and bool((targets.gt_node_corr.scores > 0).all())
    model.train()
    out = model.run(inputs, node_targets=targets.node_targets)
    assert torch.equal(out.ref_node_corr_indices, targets.node_targets.indices[:, 0])  # fine stage on the targets
    parts = TotalLoss()(out, targets)
    assert all(torch.isfinite(v) for v in parts.values()) and parts["coarse"].item() > 0 and parts["fine"].item() > 0
    parts["loss"].backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    with pytest.raises(ValueError, match="ground-truth transform"):
        inputs.transform = None
        training_targets(model, inputs)
