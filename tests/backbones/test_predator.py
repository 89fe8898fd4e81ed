"""The Predator backbone: its layer table and parameter inventory (SPEC_PREDATOR 3.5), the shared
blocks in Predator's configuration, the fusion hook of CoFF-in-Predator, and clear errors. Parity of
every intermediate with the official code: tests/tools/test_run_fixture.py."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from coff.backbones.kpconv import StackedInstanceNorm
from coff.backbones.predator import PredatorBackbone
from coff.backbones.predator.overlap_attention import knn_graph
from coff.data.pyramid import build_pyramid


def _room(n: int, seed: int) -> np.ndarray:
    """A few walls of a 3 m room, 2.5 cm apart."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(0, 3, n), rng.uniform(0, 2.5, n)
    wall = rng.integers(0, 3, n)
    return np.stack([np.where(wall == 0, 0.0, u), np.where(wall == 1, 0.0, np.where(wall == 0, u, v)),
                     np.where(wall == 2, 0.0, v)], axis=1) + rng.normal(0, 0.003, (n, 3))


def test_parameter_inventory_is_the_official_one():
    state = PredatorBackbone().state_dict()
    assert len(state) == 74
    assert sum(v.numel() for v in state.values()) == 7_425_395  # SPEC_PREDATOR 3.5
    assert state["encoder1_1.conv.weight"].shape == (15, 1, 64)
    assert state["decoder3.linear.weight"].shape == (129, 770)  # 258 + 512 skip -> 129
    assert state["decoder1.linear.weight"].shape == (34, 192)  # 32 descriptor + overlap + saliency logits
    assert not any(k.endswith("bias") for k in state if k.startswith(("encoder", "decoder")))  # no biases
    assert PredatorBackbone(input_dim=129).state_dict()["encoder1_1.conv.weight"].shape == (15, 129, 64)  # CoFF


def test_every_parameter_maps_to_an_official_key_of_the_same_shape(shared_path):
    from coff.checkpoints.official import predator_key_map
    from coff.models.predator import PredatorModel

    official = json.loads((shared_path("fixtures", "predator_3dmatch") / "keys.json").read_text())
    model = PredatorModel()
    key_map = predator_key_map(model)
    ours = model.state_dict()
    mapped = {key_map.to_official(k): tuple(v.shape) for k, v in ours.items()}
    assert mapped == {k: tuple(entry["shape"]) for k, entry in official.items()}
    assert all(key_map.to_ours(key_map.to_official(k)) == k for k in ours)


def test_instance_norm_normalises_each_channel_over_both_clouds():
    x = torch.randn(50, 4) * 3 + 1
    y = StackedInstanceNorm(4)(x)
    assert y.shape == (50, 4)
    assert torch.allclose(y.mean(dim=0), torch.zeros(4), atol=1e-5)
    assert torch.allclose(y.var(dim=0, unbiased=False), torch.ones(4), atol=1e-3)
    assert not torch.allclose(StackedInstanceNorm(4)(x[:20]), y[:20])  # the statistics span every row


def test_knn_graph_drops_the_node_itself():
    coords = torch.tensor([[0.0, 0, 0], [1, 0, 0], [3, 0, 0], [6, 0, 0]]).T.unsqueeze(0)
    assert knn_graph(coords, 2)[0].tolist() == [[1, 2], [0, 2], [1, 0], [2, 1]]
    with pytest.raises(ValueError, match="more than k = 4 nodes"):
        knn_graph(coords, 4)


@pytest.fixture(scope="module")
def small_pair():
    torch.manual_seed(0)
    backbone = PredatorBackbone(init_dim=16, gnn_dim=32, voxel_size=0.05).eval()
    pyramid = build_pyramid(_room(3000, 0), _room(2500, 1), voxel_size=0.05, neighbor_limits=[30, 30, 30, 30])
    return backbone, pyramid


def test_outputs_are_per_point_in_the_project_order(small_pair):
    backbone, pyramid = small_pair
    with torch.no_grad():
        out = backbone(torch.ones(pyramid.points[0].shape[0], 1), pyramid)
    n0, n3 = pyramid.points[0].shape[0], pyramid.points[-1].shape[0]
    assert out.feats.shape == (n0, 32) and out.overlap.shape == (n0,) and out.saliency.shape == (n0,)
    assert torch.allclose(out.feats.norm(dim=1), torch.ones(n0), atol=1e-5)
    assert ((out.overlap >= 0) & (out.overlap <= 1)).all()
    assert out.node_feats.shape == (n3, 32) and len(out.gnn_layers) == 3
    # the network computes [src; tgt] (src first in the cross layers): exchanging the clouds is not a relabelling
    with torch.no_grad():
        swapped = backbone(torch.ones(n0, 1), pyramid.swapped())
    n_ref = pyramid.num_ref(0)
    assert not torch.allclose(swapped.feats[-n_ref:], out.feats[:n_ref], atol=1e-6)


@pytest.mark.parametrize("placement, features", [("after_projection", "node_feats"), ("before_gnn", "bottleneck")])
def test_the_fusion_hook_replaces_each_clouds_node_features(small_pair, placement, features):
    backbone, pyramid = small_pair
    seen = {}

    def fuse(ref, src):
        seen["rows"] = torch.cat([ref, src])
        return ref * 0, src * 0, {"marker": 1}

    with torch.no_grad():
        plain = backbone(torch.ones(pyramid.points[0].shape[0], 1), pyramid)
        fused = backbone(torch.ones(pyramid.points[0].shape[0], 1), pyramid, fuse=fuse, fuse_at=placement)
    assert torch.equal(seen["rows"], getattr(plain, features))  # the node features there, [ref; src]
    assert fused.fusion == {"marker": 1} and not torch.allclose(fused.feats, plain.feats)
    with pytest.raises(ValueError, match="fuse_at must be one of"):
        backbone(torch.ones(pyramid.points[0].shape[0], 1), pyramid, fuse=fuse, fuse_at="nowhere")


def test_wrong_input_width_is_a_clear_error(small_pair):
    backbone, pyramid = small_pair
    with pytest.raises(ValueError, match=r"input features of shape \(\d+, 1\), got \(\d+, 129\)"):
        backbone(torch.ones(pyramid.points[0].shape[0], 129), pyramid)
