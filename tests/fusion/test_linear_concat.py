"""Stage-2 fusion: in-place replacement semantics (SPEC 7.2)."""

from __future__ import annotations

import torch

from coff.fusion import LinearConcatFusion, NoFusion


def test_fused_rows_replace_only_their_rows_and_the_last_repeat_wins():
    torch.manual_seed(0)
    fusion = LinearConcatFusion(geometric_dim=4, image_dim=3, output_dim=4)
    feats = torch.nn.functional.normalize(torch.randn(6, 4), dim=1)
    nodes = torch.tensor([1, 4, 1])
    image = torch.randn(3, 3)
    before = feats.clone()
    out = fusion(feats, nodes, image)
    expected_fused = fusion.linear(torch.cat([feats[nodes], image], dim=1))
    assert torch.allclose(out.fused, expected_fused)
    assert torch.equal(out.mlp_input[:, :4], feats[nodes])  # 3D first, then 2D
    assert torch.equal(out.feats[[0, 2, 3, 5]], feats[[0, 2, 3, 5]])
    assert torch.equal(out.feats[1], out.fused[2]) and torch.equal(out.feats[4], out.fused[1])
    assert not torch.equal(out.feats[1], out.fused[0])
    assert torch.equal(feats, before)  # the input is not modified


def test_rows_stay_unnormalised_unless_asked():
    torch.manual_seed(1)
    feats = torch.nn.functional.normalize(torch.randn(5, 4), dim=1)
    nodes, image = torch.tensor([0, 3]), torch.randn(2, 4) * 10
    raw = LinearConcatFusion(4, 4, 4)(feats, nodes, image)
    assert not torch.allclose(raw.feats[nodes].norm(dim=1), torch.ones(2))
    fusion = LinearConcatFusion(4, 4, 4, renormalize=True)
    assert torch.allclose(fusion(feats, nodes, image).feats[nodes].norm(dim=1), torch.ones(2))


def test_no_fusion_keeps_the_features():
    feats = torch.randn(3, 4)
    out = NoFusion()(feats, torch.tensor([0]), torch.randn(1, 8))
    assert out.feats is feats and NoFusion.uses_images is False
