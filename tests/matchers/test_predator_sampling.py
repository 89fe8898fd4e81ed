"""Predator's probabilistic sampling matcher: the official draws on the fixture pair, small clouds,
and the nearest-descriptor correspondences it hands to RANSAC."""

from __future__ import annotations

import numpy as np
import torch

from coff.matchers.predator_sampling import ProbabilisticSamplingMatcher
from tests.fixture_utils import load_predator_fixture


def test_draws_are_the_official_ones_on_the_fixture_pair(shared_path):
    fixture = load_predator_fixture(shared_path("fixtures", "predator_3dmatch"))
    scores = torch.from_numpy(fixture.outputs["scores_overlap"] * fixture.outputs["scores_saliency"])
    n_src = int(fixture.outputs["stack_lengths_src"][0])
    ref_index, src_index = ProbabilisticSamplingMatcher(num_points=5000, seed=0).sample_pair(scores[n_src:], scores[:n_src])
    assert np.array_equal(src_index, fixture.outputs["ransac_src_sample_idx"])
    assert np.array_equal(ref_index, fixture.outputs["ransac_tgt_sample_idx"])


def test_a_small_cloud_is_drawn_uniformly_with_replacement():
    matcher = ProbabilisticSamplingMatcher(num_points=50, seed=3)
    ref_index, src_index = matcher.sample_pair(torch.rand(20), torch.zeros(200))
    assert ref_index.shape == (50,) and ref_index.max() < 20 and len(set(ref_index.tolist())) < 50
    assert src_index.shape == (50,) and len(set(src_index.tolist())) == 50  # all-zero scores: uniform, no repeats


def test_each_sampled_src_point_gets_the_ref_sample_with_the_nearest_descriptor():
    generator = torch.Generator().manual_seed(0)
    feats = torch.nn.functional.normalize(torch.randn(30, 8, generator=generator), dim=1)
    points = torch.rand(30, 3, generator=generator)
    matcher = ProbabilisticSamplingMatcher(num_points=10, seed=0)
    corr = matcher(points, points + 1.0, feats, feats, torch.ones(30), torch.ones(30))
    assert len(corr) == 10 and corr.ref_cloud.shape == (10, 3) and corr.src_cloud.shape == (10, 3)
    ref_rows, src_rows = corr.cloud_index[:, 0], corr.cloud_index[:, 1]
    assert torch.equal(corr.src_points, corr.src_cloud[src_rows]) and torch.equal(corr.ref_points, corr.ref_cloud[ref_rows])
    # a src sample whose point was also drawn on the ref side finds itself (identical descriptor)
    src_feats = feats[torch.from_numpy(matcher.sample_pair(torch.ones(30), torch.ones(30))[1])]
    ref_feats = feats[torch.from_numpy(matcher.sample_pair(torch.ones(30), torch.ones(30))[0])]
    distances = torch.cdist(src_feats, ref_feats)
    assert torch.equal(ref_rows, distances.argmin(dim=1))
