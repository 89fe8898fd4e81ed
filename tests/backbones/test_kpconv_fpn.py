"""KPConv-FPN: analytic checks of its operators and parity of every intermediate with the official fixture."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from coff.backbones.kpconv import (
    KERNEL_DISPOSITION_15,
    KPConv,
    StackedGroupNorm,
    make_kernel_points,
    nearest_upsample,
    neighbor_max_pool,
)
from coff.backbones.kpconv_fpn import KPConvFPN
from tests.fixture_utils import load_fixture, relative_error


def test_kernel_points_follow_the_disposition():
    torch.manual_seed(0)
    k = make_kernel_points(radius=0.0625).double()
    assert k.shape == (15, 3) and k.dtype == torch.float64
    unit = torch.tensor(KERNEL_DISPOSITION_15, dtype=torch.float64)
    # a rotation about z keeps z and the xy radius; the noise is N(0, 0.01²) before scaling
    assert torch.allclose(k[:, 2] / 0.0625, unit[:, 2], atol=0.05)
    assert torch.allclose(torch.linalg.norm(k[:, :2], dim=1) / 0.0625, torch.linalg.norm(unit[:, :2], dim=1), atol=0.05)
    assert torch.linalg.norm(unit[1:], dim=1).sub(0.661).abs().max() < 0.01


def test_kpconv_matches_the_formula_on_a_small_case():
    conv = KPConv(2, 3, radius=1.0, sigma=0.8)
    with torch.no_grad():
        conv.kernel_points.copy_(torch.randn(15, 3) * 0.5)
        conv.bias.copy_(torch.randn(3))
    support = torch.randn(5, 3)
    feats = torch.tensor([[1.0, 2.0], [-3.0, 1.0], [0.5, 0.5], [2.0, -2.0], [-1.0, -1.0]])
    query = torch.randn(2, 3)
    neighbors = torch.tensor([[0, 1, 2, 5], [3, 4, 5, 5]])  # 5 = padding
    out = conv(feats, query, support, neighbors)
    expected = torch.zeros(2, 3)
    for i in range(2):
        counted = 0
        for j in neighbors[i].tolist():
            if j == 5:
                continue
            y = support[j] - query[i]
            w = torch.clamp(1 - torch.linalg.norm(y - conv.kernel_points, dim=1) / 0.8, min=0)
            expected[i] += torch.einsum("k,kco,c->o", w, conv.weight, feats[j])
            counted += int(feats[j].sum() > 0)  # SPEC 4.2: only positive feature sums count
        expected[i] = expected[i] / max(counted, 1) + conv.bias
    assert torch.allclose(out, expected, atol=1e-5)


def test_group_norm_spans_both_clouds():
    norm = StackedGroupNorm(2, 4)
    x = torch.randn(10, 4)
    joint = norm(x)
    assert not torch.allclose(norm(x[:6]), joint[:6])  # statistics depend on the other cloud's rows
    ref = torch.nn.functional.group_norm(x.T.unsqueeze(0), 2, norm.weight, norm.bias).squeeze(0).T
    assert torch.allclose(joint, ref)


def test_padding_rows_read_zeros():
    feats = -torch.ones(3, 2)
    assert torch.equal(neighbor_max_pool(feats, torch.tensor([[0, 3], [3, 3]])), torch.tensor([[0.0, 0.0], [0.0, 0.0]]))
    up = nearest_upsample(torch.arange(6.0).reshape(3, 2), torch.tensor([[2, 0], [3, 3]]))
    assert torch.equal(up, torch.tensor([[4.0, 5.0], [0.0, 0.0]]))


def test_fpn_widths_follow_the_layer_table():
    coff_like = KPConvFPN(input_dim=129, init_dim=256)
    shapes = {k: tuple(v.shape) for k, v in coff_like.state_dict().items()}
    assert shapes["encoder1_1.conv.weight"] == (15, 129, 256)
    assert shapes["encoder4_3.conv.weight"] == (15, 1024, 1024)
    assert shapes["decoder3.linear.weight"] == (2048, 6144)
    assert shapes["decoder2.linear.weight"] == (256, 3072)
    assert coff_like.coarse_dim == 4096
    assert sum(v.numel() for v in coff_like.parameters()) == 93_931_776  # SPEC 15.6


@pytest.fixture(scope="module")
def fixture(shared_path):
    return load_fixture(shared_path("fixtures", "geotransformer_3dmatch"))


def test_every_backbone_intermediate_matches_the_fixture(fixture):
    backbone, out = fixture.model.backbone, fixture.outputs
    captured = {}
    hooks = [getattr(backbone, name).register_forward_hook(lambda m, i, o, name=name: captured.__setitem__(name, o))
             for name in ("encoder1_1", "encoder1_2", "encoder2_1", "encoder2_3", "encoder3_3", "decoder3")]
    hooks.append(backbone.encoder1_1.conv.register_forward_hook(lambda m, i, o: captured.__setitem__("kpconv_raw", o)))
    try:
        with torch.no_grad():
            result = backbone(torch.ones(fixture.pyramid.points[0].shape[0], 1), fixture.pyramid)
    finally:
        for h in hooks:
            h.remove()
    checks = {
        "dbg_enc1_1_kpconv_raw": ("kpconv_raw", "dbg_rows_level0_step16"),
        "dbg_enc1_1_out": ("encoder1_1", "dbg_rows_level0_step16"),
        "dbg_enc1_2_out": ("encoder1_2", "dbg_rows_level0_step16"),
        "dbg_enc2_1_out": ("encoder2_1", "dbg_rows_level1_step8"),
        "dbg_enc2_3_out": ("encoder2_3", "dbg_rows_level1_step8"),
        "dbg_enc3_3_out": ("encoder3_3", "dbg_rows_level2_step4"),
        "dbg_decoder3_out": ("decoder3", "dbg_rows_level2_step4"),
    }
    for key, (name, rows) in checks.items():
        assert relative_error(captured[name].numpy()[out[rows]], out[key]) <= 1e-5, key
    ref_c, src_c = fixture.pyramid.split(3, result.feats_c)
    assert relative_error(ref_c.numpy(), out["ref_feats_c_backbone"]) <= 1e-5
    assert relative_error(src_c.numpy(), out["src_feats_c_backbone"]) <= 1e-5
    ref_f, _ = fixture.pyramid.split(1, result.feats_f)
    assert relative_error(ref_f.numpy()[::2], out["ref_feats_f_rows_step2"]) <= 1e-5


def test_input_features_of_the_wrong_width_are_rejected(fixture):
    with pytest.raises(ValueError, match=r"input features of shape \(34930, 1\)"):
        fixture.model.backbone(torch.ones(fixture.pyramid.points[0].shape[0], 129), fixture.pyramid)
