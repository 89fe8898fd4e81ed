"""The Predator network (Huang et al. 2021; SPEC_PREDATOR 3): the shared KPConv encoder, the
overlap-attention bottleneck, and a nearest-upsampling decoder to per-point descriptors with overlap
and saliency scores.

Where Predator differs from KPConv-FPN it is handled here, with the shared blocks: InstanceNorm over
the stacked pair and no biases (``StackedInstanceNorm``, ``bias=False``), and the stacking order.
The official network stacks **[src; tgt]** and updates src first in its cross layers, so the pyramid
(project order [ref; src], ref = Predator's tgt) is swapped on the way in and the outputs on the way
out: inputs and outputs are in the project's order, the arithmetic in the official one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from coff.backbones.kpconv import StackedInstanceNorm, UnaryBlock, add_encoder, nearest_upsample, run_encoder
from coff.backbones.predator.overlap_attention import OverlapGNN, cross_overlap_scores
from coff.containers import PointPyramid
from coff.registry import register

FUSION_PLACEMENTS = ("after_projection", "before_gnn")

#: ``fuse(ref_node_feats, src_node_feats) -> (ref, src, extras)`` on the ``(n, C)`` node features
#: (CoFF stage 2); it returns the features to continue with and a dict for the output.
NodeFusion = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor, dict[str, Any]]]


@dataclass
class PredatorFeatures:
    """What the network computes, stacked [ref; src] at each level (the project's order).

    Level 0: ``feats`` (N0, D) L2-normalised descriptors, ``overlap`` and ``saliency`` (N0,) scores in
    [0, 1]. Bottleneck nodes (the coarsest level): ``node_feats`` (the projection output the decoder
    and the cross-overlap score read; with fusion, the fused features), ``node_feats_normalized``,
    ``node_overlap_logits`` (raw) and ``node_cross_scores``; ``bottleneck`` (the 1x1 projection of the
    encoder output, before the GNN), ``gnn_layers`` (features after each GNN layer), ``temperature``
    of the cross-overlap softmax; ``fusion``: what a fusion callback returned."""

    feats: torch.Tensor
    overlap: torch.Tensor
    saliency: torch.Tensor
    node_feats: torch.Tensor
    node_feats_normalized: torch.Tensor
    node_overlap_logits: torch.Tensor
    node_cross_scores: torch.Tensor
    bottleneck: torch.Tensor
    gnn_layers: list[torch.Tensor]
    temperature: torch.Tensor
    fusion: dict[str, Any] = field(default_factory=dict)


def _rows(channel_first: torch.Tensor) -> torch.Tensor:
    """``(1, C, n)`` -> ``(n, C)`` (a view, as the official code takes it)."""
    return channel_first.squeeze(0).transpose(0, 1)


def _finite(scores: torch.Tensor) -> torch.Tensor:
    """NaN and +-inf scores replaced by 0 (the official safeguard)."""
    scores = torch.where(torch.isnan(scores), torch.zeros_like(scores), scores)
    return torch.where(torch.isinf(scores), torch.zeros_like(scores), scores)


@register("backbone", "predator")
class PredatorBackbone(nn.Module):
    """Predator's KPFCNN for 3DMatch by default (``architectures["indoor"]``, SPEC_PREDATOR 3).

    ``input_dim``: 1 (ones) or 129 (CoFF: [pixel feature | 1]); ``init_dim``: the width of the first
    KPConv (official ``first_feats_dim / 2`` = 64), doubled per block as in KPConv-FPN; KPConv radius
    and sigma at level l are ``base_radius * voxel_size * 2**l`` and ``base_sigma * voxel_size * 2**l``
    (official ``conv_radius`` 2.5 and ``KP_extent`` 2.0 at 2.5 cm); ``gnn_dim`` / ``gnn_layers`` /
    ``num_heads`` / ``edge_k``: the overlap-attention module; ``output_dim``: descriptor width (32).
    """

    def __init__(self, input_dim: int = 1, init_dim: int = 64, num_stages: int = 4, voxel_size: float = 0.025,
                 base_radius: float = 2.5, base_sigma: float = 2.0, kernel_size: int = 15, gnn_dim: int = 256,
                 gnn_layers: Sequence[str] = ("self", "cross", "self"), num_heads: int = 4, edge_k: int = 10,
                 output_dim: int = 32):
        super().__init__()
        if num_stages < 2:
            raise ValueError(f"Predator needs at least 2 stages, got {num_stages}")
        self.input_dim, self.init_dim, self.num_stages = int(input_dim), int(init_dim), int(num_stages)
        self.output_dim, self.gnn_dim = int(output_dim), int(gnn_dim)

        def radius_sigma(level: int) -> tuple[float, float]:
            return base_radius * voxel_size * 2**level, base_sigma * voxel_size * 2**level

        self.encoder_names = add_encoder(self, input_dim, init_dim, num_stages, radius_sigma, StackedInstanceNorm,
                                         bias=False, kernel_size=kernel_size)
        skip_widths = [2 * init_dim * 2**stage for stage in range(num_stages)]
        self.bottleneck = nn.Conv1d(skip_widths[-1], gnn_dim, kernel_size=1)
        self.gnn = OverlapGNN(gnn_dim, gnn_layers, num_heads, edge_k)
        self.node_projection = nn.Conv1d(gnn_dim, gnn_dim, kernel_size=1)
        self.node_overlap = nn.Conv1d(gnn_dim, 1, kernel_size=1)
        # tau = exp(log_temperature) + 0.03 (official "epsilon", initialised to -5)
        self.log_temperature = nn.Parameter(torch.tensor(-5.0))

        # decoder{l} works on level l: [upsampled coarser features, level-l skip] -> width; the input
        # is [overlap logit, cross score, node features] at the coarsest level, halved per level
        self.decoder_names: list[str] = []
        width = gnn_dim + 2
        for level in range(num_stages - 2, -1, -1):
            cin = width + skip_widths[level]
            if level > 0:
                width //= 2
                block = UnaryBlock(cin, width, StackedInstanceNorm, bias=False)
            else:
                block = UnaryBlock(cin, output_dim + 2, None, relu=False, bias=False)
            name = f"decoder{level + 1}"
            self.add_module(name, block)
            self.decoder_names.append(name)

    def forward(self, feats: torch.Tensor, pyramid: PointPyramid, fuse: NodeFusion | None = None,
                fuse_at: str = "after_projection") -> PredatorFeatures:
        """``feats`` (N0, input_dim) and ``pyramid`` stacked [ref; src]; ``fuse`` (CoFF stage 2) replaces
        the bottleneck node features at ``fuse_at``, one of ``FUSION_PLACEMENTS``: after the 1x1
        projection of the encoder output (``before_gnn``) or after the GNN's projection
        (``after_projection``, before the overlap head)."""
        if pyramid.num_levels != self.num_stages:
            raise ValueError(f"backbone has {self.num_stages} stages but the pyramid has {pyramid.num_levels} levels")
        if feats.shape != (pyramid.points[0].shape[0], self.input_dim):
            raise ValueError(f"backbone expects input features of shape ({pyramid.points[0].shape[0]}, "
                             f"{self.input_dim}), got {tuple(feats.shape)}")
        if fuse_at not in FUSION_PLACEMENTS:
            raise ValueError(f"fuse_at must be one of {', '.join(FUSION_PLACEMENTS)}, got {fuse_at!r}")
        # official order from here on: [src; tgt]
        official = pyramid.swapped()
        n_ref0 = pyramid.num_ref(0)
        x = torch.cat([feats[n_ref0:], feats[:n_ref0]])
        skips = run_encoder(self, self.encoder_names, x, official.points, official.neighbors, official.subsampling)

        last = self.num_stages - 1
        n_src = official.num_ref(last)  # the swapped pyramid's first block is src
        src_coords, tgt_coords = (p.unsqueeze(0).transpose(1, 2) for p in official.split(last, official.points[last]))
        nodes = self.bottleneck(skips[-1].transpose(0, 1).unsqueeze(0))  # (1, C, n)
        bottleneck = nodes
        fusion: dict[str, Any] = {}
        if fuse is not None and fuse_at == "before_gnn":
            nodes, fusion = self._fuse(fuse, nodes, n_src)
        src_nodes, tgt_nodes, gnn_layers = self.gnn(src_coords, tgt_coords, nodes[:, :, :n_src], nodes[:, :, n_src:])
        nodes = self.node_projection(torch.cat([src_nodes, tgt_nodes], dim=-1))
        if fuse is not None and fuse_at == "after_projection":
            nodes, fusion = self._fuse(fuse, nodes, n_src)
        logits = _rows(self.node_overlap(nodes))
        normalized = _rows(F.normalize(nodes, p=2, dim=1))
        raw = _rows(nodes)
        temperature = torch.exp(self.log_temperature) + 0.03
        cross = cross_overlap_scores(normalized[:n_src], normalized[n_src:], logits[:n_src], logits[n_src:], temperature)

        x = torch.cat([logits, cross, raw], dim=1)
        for name, level in zip(self.decoder_names, range(self.num_stages - 2, -1, -1)):
            x = nearest_upsample(x, official.upsampling[level])
            x = getattr(self, name)(torch.cat([x, skips[level]], dim=1))
        descriptors = F.normalize(x[:, :self.output_dim], p=2, dim=1)
        overlap = _finite(torch.clamp(torch.sigmoid(x[:, self.output_dim].view(-1)), min=0, max=1))
        saliency = _finite(torch.clamp(torch.sigmoid(x[:, self.output_dim + 1].view(-1)), min=0, max=1))

        def ours(level: int, t: torch.Tensor) -> torch.Tensor:  # [src; tgt] rows -> [ref; src]
            first = official.num_ref(level)
            return torch.cat([t[first:], t[:first]])

        return PredatorFeatures(
            feats=ours(0, descriptors), overlap=ours(0, overlap), saliency=ours(0, saliency),
            node_feats=ours(last, raw), node_feats_normalized=ours(last, normalized),
            node_overlap_logits=ours(last, logits[:, 0]), node_cross_scores=ours(last, cross[:, 0]),
            bottleneck=ours(last, _rows(bottleneck)), gnn_layers=[ours(last, _rows(t)) for t in gnn_layers],
            temperature=temperature, fusion=fusion,
        )

    @staticmethod
    def _fuse(fuse: NodeFusion, nodes: torch.Tensor, n_src: int) -> tuple[torch.Tensor, dict[str, Any]]:
        """Run ``fuse`` on the node rows (project order) and return channel-first features."""
        rows = _rows(nodes)
        ref, src, extras = fuse(rows[n_src:], rows[:n_src])
        return torch.cat([src, ref]).transpose(0, 1).unsqueeze(0).contiguous(), extras  # the layout of a conv output
