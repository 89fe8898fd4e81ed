"""``point_circle`` (the unofficial point-level descriptor loss on the fine features): which pairs it
takes from the GT transform, that it rewards matching descriptors, its empty case, and its place in
``total``."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from coff.losses import PointCircleLoss, TrainingTargets
from coff.losses.circle import CircleSettings, correspondence_circle_loss
from coff.matchers.targets import NodeCorrespondences
from coff.registry import build


def rigid(angle: float, translation) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    transform = torch.eye(4, dtype=torch.float64)
    transform[:3, :3] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    transform[:3, 3] = torch.tensor(translation, dtype=torch.float64)
    return transform


def grid_pair(transform: torch.Tensor, feats_seed: int = 0):
    """ref: a 4x4x2 grid at 0.3 m; src: the same points in src's frame (``transform`` maps src to
    ref), listed in reverse so that the correspondences are not the identity of indices."""
    axis = torch.arange(4, dtype=torch.float64) * 0.3
    ref = torch.cartesian_prod(axis, axis, axis[:2])
    src = ((ref - transform[:3, 3]) @ transform[:3, :3]).flip(0)
    feats = torch.nn.functional.normalize(torch.randn(len(ref), 8, generator=torch.Generator().manual_seed(feats_seed)), dim=1)
    output = SimpleNamespace(ref_points_f=ref.float(), src_points_f=src.float(), ref_feats_f=feats.clone().float(),
                             src_feats_f=feats.flip(0).clone().float())
    targets = TrainingTargets(transform.float(), NodeCorrespondences(torch.zeros(0, 2, dtype=torch.long), torch.zeros(0)))
    return output, targets


def test_the_pairs_come_from_the_gt_transform_src_to_ref():
    transform = rigid(0.7, [2.0, -1.0, 0.5])
    output, targets = grid_pair(transform)
    loss = PointCircleLoss(positive_radius=0.05, safe_radius=0.2, max_points=1000)
    n = len(output.ref_points_f)
    src_index = torch.arange(n)
    ref_index = n - 1 - src_index  # src i is ref n-1-i
    moved = output.src_points_f @ targets.transform[:3, :3].T + targets.transform[:3, 3]
    expected, _ = correspondence_circle_loss(moved[src_index], output.ref_points_f[ref_index], output.src_feats_f[src_index],
                                             output.ref_feats_f[ref_index], 0.05, 0.2, CircleSettings(log_scale=16.0))
    assert loss(output, targets).item() == pytest.approx(expected.item(), rel=1e-6)
    inverse = TrainingTargets(torch.linalg.inv(targets.transform), targets.gt_node_corr)
    assert loss(output, inverse).item() == 0.0  # the wrong direction finds no pair: no silent stand-in


def test_matching_descriptors_score_lower_than_shuffled_ones_and_the_gradient_reaches_the_features():
    output, targets = grid_pair(rigid(-0.3, [0.1, 0.2, 0.3]))
    loss = PointCircleLoss(positive_radius=0.05, safe_radius=0.2)
    matched = loss(output, targets)
    output.src_feats_f = output.src_feats_f[torch.randperm(len(output.src_feats_f), generator=torch.Generator().manual_seed(1))]
    output.src_feats_f.requires_grad_(True)
    shuffled = loss(output, targets)
    assert shuffled.item() > matched.item() + 0.1
    shuffled.backward()
    assert output.src_feats_f.grad.abs().sum() > 0


def test_the_features_scale_does_not_matter():
    """The fine features are raw backbone outputs, not unit vectors: the loss compares directions
    (raw ones of norm 10 would clamp every distance to 0 and send no gradient)."""
    output, targets = grid_pair(rigid(0.3, [0.5, 0.0, 0.0]))
    loss = PointCircleLoss(positive_radius=0.05, safe_radius=0.2)
    torch.manual_seed(0)
    unit = loss(output, targets)
    output.src_feats_f = (10.0 * output.src_feats_f[torch.randperm(32, generator=torch.Generator().manual_seed(2))]).requires_grad_(True)
    output.ref_feats_f = 10.0 * output.ref_feats_f
    torch.manual_seed(0)
    shuffled = loss(output, targets)
    assert shuffled.item() > unit.item() + 0.1
    shuffled.backward()
    assert output.src_feats_f.grad.abs().sum() > 0
    output.src_feats_f = output.src_feats_f.detach() * 0 + 10.0 * grid_pair(rigid(0.3, [0.5, 0.0, 0.0]))[0].src_feats_f
    torch.manual_seed(0)
    assert loss(output, targets).item() == pytest.approx(unit.item(), rel=1e-5)


def test_a_pair_without_correspondences_is_an_attached_zero():
    output, targets = grid_pair(torch.eye(4, dtype=torch.float64))
    output.src_points_f = output.src_points_f + 100.0
    output.ref_feats_f.requires_grad_(True)
    value = PointCircleLoss()(output, targets)
    assert value.item() == 0.0
    value.backward()
    assert output.ref_feats_f.grad is not None


def test_the_draw_keeps_at_most_max_points_and_follows_the_global_seed():
    output, targets = grid_pair(rigid(0.2, [0.0, 0.0, 0.0]))
    loss = PointCircleLoss(positive_radius=0.05, safe_radius=0.2, max_points=5)
    torch.manual_seed(3)
    first = loss(output, targets).item()
    torch.manual_seed(3)
    assert loss(output, targets).item() == first


def test_radii_are_checked():
    with pytest.raises(ValueError, match="positive_radius < safe_radius"):
        PointCircleLoss(positive_radius=0.2, safe_radius=0.1)


def test_total_adds_the_point_term_only_with_a_weight():
    output, targets = grid_pair(rigid(0.4, [1.0, 0.0, 0.0]))

    class Zero(torch.nn.Module):  # the grid output has no superpoint or fine matching fields
        def forward(self, output, targets):
            return torch.zeros(())

    total = build("loss", {"name": "total", "weight_point": 0.5, "weight_coarse": 0.0,
                           "point": {"name": "point_circle", "positive_radius": 0.05, "safe_radius": 0.2}})
    total.coarse, total.fine = Zero(), Zero()
    torch.manual_seed(0)
    parts = total(output, targets)
    torch.manual_seed(0)
    alone = PointCircleLoss(positive_radius=0.05, safe_radius=0.2)(output, targets)
    assert parts["point"].item() == pytest.approx(alone.item())
    assert parts["loss"].item() == pytest.approx(0.5 * alone.item())
    default = build("loss", "total")
    default.coarse, default.fine = Zero(), Zero()
    assert "point" not in default(output, targets)
