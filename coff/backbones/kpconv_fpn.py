"""KPConv-FPN backbone (SPEC 4.4): a KPConv encoder over the pyramid levels and a nearest-upsampling
decoder with skips back to level 1."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from coff.backbones.kpconv import UnaryBlock, add_encoder, nearest_upsample, run_encoder
from coff.backbones.kpconv import group_norm as stacked_group_norm
from coff.containers import PointPyramid
from coff.registry import register


@dataclass
class BackboneOutput:
    """Stacked features: ``feats_c`` at the coarsest level (superpoints), ``feats_f`` at level 1."""

    feats_c: torch.Tensor
    feats_f: torch.Tensor


@register("backbone", "kpconv_fpn")
class KPConvFPN(nn.Module):
    """Encoder blocks ``encoder{s}_{b}`` and decoder blocks ``decoder{s}`` as in the official layer
    table, generalised to ``num_stages`` stages.

    The encoder is ``coff.backbones.kpconv.add_encoder`` (shared with Predator). KPConv radius and sigma at
    level l are ``base_radius * voxel_size * 2**l`` and ``base_sigma * voxel_size * 2**l``.
    ``input_dim`` is 1 for GeoTransformer (ones) and 129 for CoFF ([image features | 1]).
    """

    def __init__(
        self,
        input_dim: int = 1,
        output_dim: int = 256,
        init_dim: int = 64,
        num_stages: int = 4,
        voxel_size: float = 0.025,
        base_radius: float = 2.5,
        base_sigma: float = 2.0,
        kernel_size: int = 15,
        group_norm: int = 32,
    ):
        super().__init__()
        if num_stages < 2:
            raise ValueError(f"KPConv-FPN needs at least 2 stages (fine features live on level 1), got {num_stages}")
        self.num_stages = num_stages
        self.input_dim, self.output_dim, self.init_dim = input_dim, output_dim, init_dim

        def radius_sigma(level: int) -> tuple[float, float]:
            return base_radius * voxel_size * 2**level, base_sigma * voxel_size * 2**level

        norm = stacked_group_norm(group_norm)
        d = init_dim
        self.encoder_names = add_encoder(self, input_dim, d, num_stages, radius_sigma, norm, kernel_size=kernel_size)

        # decoder{s} works on level s-1 and consumes [upsampled coarser features, stage-s features].
        self.decoder_names: list[str] = []
        coarse_width = d * 2**num_stages
        for stage in range(num_stages - 1, 1, -1):
            skip_width = d * 2**stage
            name = f"decoder{stage}"
            if stage > 2:
                block = UnaryBlock(coarse_width + skip_width, skip_width, norm)
                coarse_width = skip_width
            else:
                block = UnaryBlock(coarse_width + skip_width, output_dim, None, relu=False)
            self.add_module(name, block)
            self.decoder_names.append(name)

    @property
    def coarse_dim(self) -> int:
        return self.init_dim * 2**self.num_stages

    def forward(self, feats: torch.Tensor, pyramid: PointPyramid) -> BackboneOutput:
        if pyramid.num_levels != self.num_stages:
            raise ValueError(f"backbone has {self.num_stages} stages but the pyramid has {pyramid.num_levels} levels")
        if feats.shape != (pyramid.points[0].shape[0], self.input_dim):
            raise ValueError(
                f"backbone expects input features of shape ({pyramid.points[0].shape[0]}, {self.input_dim}), "
                f"got {tuple(feats.shape)}"
            )
        skips = run_encoder(self, self.encoder_names, feats, pyramid.points, pyramid.neighbors, pyramid.subsampling)
        feats_c = skips[-1]
        x = feats_c
        for name, level in zip(self.decoder_names, range(self.num_stages - 2, 0, -1)):
            x = nearest_upsample(x, pyramid.upsampling[level])
            x = getattr(self, name)(torch.cat([x, skips[level]], dim=1))
        return BackboneOutput(feats_c=feats_c, feats_f=x)
