"""GeoTransformer matcher stages: analytic checks and parity with the official fixture's intermediates."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from coff.matchers.fine_matching import LearnableSinkhorn, MutualTopKExtractor
from coff.matchers.geometric_transformer import SinusoidalEmbedding
from coff.matchers.partition import point_to_node_partition
from coff.matchers.superpoint_matching import SuperpointMatching
from coff.matchers.targets import NodeCorrespondences, SuperpointTargetSampler, ground_truth_node_correspondences
from tests.fixture_utils import load_fixture, relative_error


def t(array):
    return torch.from_numpy(np.asarray(array))


def test_sinusoidal_embedding_is_interleaved():
    emb = SinusoidalEmbedding(8)(torch.tensor([0.5]))
    omegas = [math.exp(-2 * i * math.log(10000.0) / 8) for i in range(4)]
    expected = [f(w * 0.5) for w in omegas for f in (math.sin, math.cos)]
    assert torch.allclose(emb[0], torch.tensor(expected))


def test_sinkhorn_marginals_and_masking():
    torch.manual_seed(0)
    ot = LearnableSinkhorn(num_iterations=200)
    scores = torch.randn(2, 4, 5)
    row_masks = torch.tensor([[1, 1, 1, 0], [1, 1, 1, 1]], dtype=torch.bool)
    col_masks = torch.tensor([[1, 1, 0, 1, 1], [1, 1, 1, 1, 1]], dtype=torch.bool)
    log_p = ot(scores, row_masks, col_masks)
    assert log_p.shape == (2, 5, 6)
    p = log_p.exp()
    # with the final -norm shift, each valid row sums to 1 and the dustbin row to the valid column count
    m, n = row_masks.sum(1), col_masks.sum(1)
    for b in range(2):
        valid_rows = torch.nonzero(row_masks[b]).flatten()
        valid_cols = torch.nonzero(col_masks[b]).flatten()
        assert torch.allclose(p[b, valid_rows].sum(1), torch.ones(len(valid_rows)), atol=1e-4)
        assert torch.allclose(p[b, :, valid_cols].sum(0), torch.ones(len(valid_cols)), atol=1e-4)
        assert torch.isclose(p[b, -1].sum(), n[b].float(), atol=1e-3)
        assert torch.isclose(p[b, :, -1].sum(), m[b].float(), atol=1e-3)
    assert p[0, 3, :].max() < 1e-30 and p[0, :, 2].max() < 1e-30  # masked rows / columns carry nothing


def test_mutual_topk_keeps_mutual_confident_matches():
    log_p = torch.full((1, 4, 4), -20.0)
    log_p[0, 0, 1] = math.log(0.9)   # mutual, confident
    log_p[0, 1, 0] = math.log(0.04)  # mutual but below 0.05
    log_p[0, 2, 2] = math.log(0.6)   # confident but its ref point is masked
    extractor = MutualTopKExtractor(topk=1, confidence_threshold=0.05)
    points = torch.arange(9.0).reshape(1, 3, 3)
    masks = torch.tensor([[True, True, False]])
    corr = extractor(log_p, points, points + 100, masks, torch.ones(1, 3, dtype=torch.bool))
    assert corr.patch_index.tolist() == [0]
    assert torch.equal(corr.ref_points, points[0, :1]) and torch.equal(corr.src_points, points[0, 1:2] + 100)
    assert torch.allclose(corr.scores, torch.tensor([0.9]))


def test_superpoint_matching_dual_normalisation():
    ref = torch.nn.functional.normalize(torch.randn(5, 8), dim=1)
    src = torch.cat([ref[[2, 0]], torch.nn.functional.normalize(torch.randn(3, 8), dim=1)])
    corr = SuperpointMatching(num_correspondences=2)(ref, src, torch.ones(5, dtype=torch.bool), torch.ones(5, dtype=torch.bool))
    assert sorted(map(tuple, corr.indices.tolist())) == [(0, 1), (2, 0)]
    s = torch.exp(-(2 - 2 * ref @ src.T).clamp(min=0))
    dual = s / s.sum(1, keepdim=True) * (s / s.sum(0, keepdim=True))
    assert torch.allclose(corr.scores, dual.flatten().topk(2).values)


def test_target_sampler_filters_and_caps():
    gt = NodeCorrespondences(torch.arange(20).reshape(10, 2), torch.linspace(0.0, 0.9, 10))
    targets = SuperpointTargetSampler(num_targets=4, overlap_threshold=0.1, seed=0)(gt)
    assert len(targets) == 4 and bool((targets.scores > 0.1).all())


@pytest.fixture(scope="module")
def fixture(shared_path):
    return load_fixture(shared_path("fixtures", "geotransformer_3dmatch"))


def test_partition_matches_the_fixture(fixture):
    out = fixture.outputs
    for side in ("ref", "src"):
        part = point_to_node_partition(t(out[f"{side}_points_f"]), t(out[f"{side}_points_c"]), 64)
        assert torch.equal(part.point_to_node, t(out[f"{side}_point_to_node"]))
        assert torch.equal(part.node_masks, t(out[f"{side}_node_masks"]))
        assert torch.equal(part.knn_masks, t(out[f"{side}_node_knn_masks"]))
        assert torch.equal(part.knn_indices, t(out[f"{side}_node_knn_indices"]))


def test_too_few_points_for_a_patch_is_a_clear_error():
    with pytest.raises(ValueError, match="has 10 level-1 points but a superpoint patch takes 64"):
        point_to_node_partition(torch.randn(10, 3), torch.randn(2, 3), 64)


def test_geometric_transformer_matches_the_fixture(fixture):
    transformer, out = fixture.model.matcher.transformer, fixture.outputs
    captured: dict[str, list] = {}
    hooks = [module.register_forward_hook(lambda m, i, o, key=key: captured.setdefault(key, []).append(o))
             for key, module in (("in_proj", transformer.in_proj), ("layer0", transformer.layers[0]),
                                 ("layer5", transformer.layers[-1]))]
    ref_points, src_points = t(out["ref_points_c"]), t(out["src_points_c"])
    try:
        with torch.no_grad():
            embeddings = {"ref": transformer.embedding(ref_points), "src": transformer.embedding(src_points)}
            ref, src = transformer(ref_points, src_points, t(out["ref_feats_c_backbone"]), t(out["src_feats_c_backbone"]))
    finally:
        for h in hooks:
            h.remove()
    for side in ("ref", "src"):
        emb = embeddings[side]
        assert relative_error(emb[:4].numpy(), out[f"dbg_{side}_gse_embedding_rows0to3"]) <= 1e-5
        assert relative_error(emb.double().sum(1).numpy(), out[f"dbg_{side}_gse_embedding_sum_over_j"]) <= 1e-5
    for i, side in enumerate(("ref", "src")):
        assert relative_error(captured["in_proj"][i].numpy(), out[f"dbg_transformer_in_proj_{side}"]) <= 1e-5
        assert relative_error(captured["layer0"][i].numpy(), out[f"dbg_transformer_layer0_{side}"]) <= 1e-5
        assert relative_error(captured["layer5"][i].numpy(), out[f"dbg_transformer_layer5_{side}"]) <= 1e-5
    assert relative_error(ref.numpy(), out["ref_feats_c_transformer"]) <= 1e-5
    assert relative_error(src.numpy(), out["src_feats_c_transformer"]) <= 1e-5


def test_superpoint_matching_matches_the_fixture(fixture):
    out = fixture.outputs
    corr = fixture.model.matcher.superpoint_matching(t(out["ref_feats_c"]), t(out["src_feats_c"]),
                                                     t(out["ref_node_masks"]), t(out["src_node_masks"]))
    assert torch.equal(corr.indices[:, 0], t(out["ref_node_corr_indices"]))
    assert torch.equal(corr.indices[:, 1], t(out["src_node_corr_indices"]))
    assert relative_error(corr.scores.numpy(), out["node_corr_scores"]) <= 1e-5


def test_fine_correspondence_extraction_matches_the_fixture(fixture):
    out = fixture.outputs
    corr = fixture.model.matcher.extractor(t(out["matching_scores"]), t(out["ref_node_corr_knn_points"]),
                                           t(out["src_node_corr_knn_points"]), t(out["ref_node_corr_knn_masks"]),
                                           t(out["src_node_corr_knn_masks"]), t(out["node_corr_scores"]))
    assert torch.equal(corr.ref_points, t(out["ref_corr_points"]))
    assert torch.equal(corr.src_points, t(out["src_corr_points"]))
    assert relative_error(corr.scores.numpy(), out["corr_scores"]) <= 1e-5
    estimate = fixture.model.estimator(corr)
    assert np.abs(estimate.transform.numpy() - out["estimated_transform"]).max() <= 1e-5


def test_ground_truth_node_correspondences_match_the_fixture(fixture):
    out = fixture.outputs
    parts = {side: point_to_node_partition(t(out[f"{side}_points_f"]), t(out[f"{side}_points_c"]), 64) for side in ("ref", "src")}
    gt = ground_truth_node_correspondences(t(out["ref_points_c"]), t(out["src_points_c"]), parts["ref"], parts["src"],
                                           fixture.transform, 0.05)
    assert torch.equal(gt.indices, t(out["gt_node_corr_indices"]))
    assert relative_error(gt.scores.numpy(), out["gt_node_corr_overlaps"]) <= 1e-6


def test_first_maximum_has_the_values_and_gradients_of_the_stacked_max():
    """The angle embedding's max over the k neighbours: the official ``stack(...).max`` gives a tie's
    whole gradient to the first input; FirstMaximum must too (the diagonal i = j ties every time)."""
    from coff.matchers.geometric_transformer import FirstMaximum

    generator = torch.Generator().manual_seed(0)
    inputs = [torch.randn(50, 40, generator=generator) for _ in range(3)]
    inputs[1][:10] = inputs[0][:10]  # ties between the first two
    inputs[2][5:15] = torch.maximum(inputs[0][5:15], inputs[1][5:15])  # and with the third
    upstream = torch.randn(50, 40, generator=generator)
    ours, official = ([x.clone().requires_grad_() for x in inputs] for _ in range(2))
    value = FirstMaximum.apply(*ours)
    expected = torch.stack(official).max(dim=0)[0]
    assert torch.equal(value, expected)
    (value * upstream).sum().backward()
    (expected * upstream).sum().backward()
    for mine, theirs in zip(ours, official):
        assert torch.equal(mine.grad, theirs.grad)


def test_centred_superpoint_features_have_zero_mean_per_cloud():
    """``center_features`` (docs/results.md 3.2): no vector shared by a whole cloud survives."""
    from coff.matchers.geotransformer import GeoTransformerMatcher

    torch.manual_seed(0)
    matcher = GeoTransformerMatcher(input_dim=16, hidden_dim=8, output_dim=8, num_heads=2, blocks=["self", "cross"],
                                    center_features=True)
    ref, src = matcher.superpoint_features(torch.rand(12, 3), torch.rand(10, 3), torch.randn(12, 16), torch.randn(10, 16))
    assert ref.abs().max() > 0.01
    assert torch.allclose(ref.mean(0), torch.zeros(8), atol=1e-6) and torch.allclose(src.mean(0), torch.zeros(8), atol=1e-6)
