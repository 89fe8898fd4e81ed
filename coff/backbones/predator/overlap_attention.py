"""Predator's overlap-attention module at the bottleneck nodes (SPEC_PREDATOR 3.3): a graph network of
DGCNN edge convolutions ("self") and SuperGlue-style cross attention ("cross"), then per-node overlap
logits and the cross-overlap score of the softmax-matched other cloud.

Tensors are channel-first ``(1, C, n)`` per cloud, as the official layers compute them: the 1x1
convolutions, instance norms and einsums below follow the official operation order and layouts,
which is what keeps the float32 results bit-identical to it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from coff.matchers.partition import pairwise_sq_distance

EDGE_SLOPE = 0.2  # LeakyReLU of the edge convolutions (the KPConv blocks use 0.1)


def knn_graph(coords: torch.Tensor, k: int) -> torch.Tensor:
    """``(1, n, k)`` indices of each node's k nearest other nodes, from ``(1, 3, n)`` coordinates: the
    k + 1 nearest, nearest first, without the first (taken to be the node itself, as the official)."""
    points = coords.transpose(1, 2)
    if points.shape[1] <= k:
        raise ValueError(f"the edge convolution needs more than k = {k} nodes per cloud, got {points.shape[1]}; "
                         f"the cloud is too small for this model")
    return pairwise_sq_distance(points, points, min_value=1e-12).topk(k=k + 1, dim=-1, largest=False, sorted=True)[1][:, :, 1:]


def edge_features(feats: torch.Tensor, graph: torch.Tensor) -> torch.Tensor:
    """``[f_i, f_j - f_i]`` for every node i and graph neighbour j: ``(1, 2C, n, k)``."""
    k = graph.shape[-1]
    neighbours = feats[:, :, graph[0]]  # (1, C, n, k)
    centres = feats.unsqueeze(-1).repeat(1, 1, 1, k)
    return torch.cat((centres, neighbours - centres), dim=1)


class EdgeConvLayer(nn.Module):
    """The GNN's "self" layer (official name ``SelfAttention``, but not attention; SPEC_PREDATOR 3.3,
    discrepancy 3): two edge convolutions on the coordinate kNN graph, max over the neighbours, and a
    1x1 convolution of ``[x0, x1, x2]``. No residual: its output replaces the features."""

    def __init__(self, channels: int, k: int = 10):
        super().__init__()
        self.k = int(k)
        self.edge1 = nn.Conv2d(2 * channels, channels, kernel_size=1, bias=False)
        self.edge2 = nn.Conv2d(2 * channels, 2 * channels, kernel_size=1, bias=False)
        self.merge = nn.Conv2d(4 * channels, channels, kernel_size=1, bias=False)

    @staticmethod
    def _activate(x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(F.instance_norm(x, eps=1e-5), negative_slope=EDGE_SLOPE)

    def forward(self, coords: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        graph = knn_graph(coords, self.k)  # the same graph serves both edge convolutions
        x0 = feats.unsqueeze(-1)
        x1 = self._activate(self.edge1(edge_features(feats, graph))).max(dim=-1, keepdim=True)[0]
        x2 = self._activate(self.edge2(edge_features(x1.squeeze(-1), graph))).max(dim=-1, keepdim=True)[0]
        x3 = self._activate(self.merge(torch.cat((x0, x1, x2), dim=1)))
        return x3.view(feats.shape[0], -1, feats.shape[-1])


class CrossAttentionLayer(nn.Module):
    """The GNN's "cross" layer (SuperGlue's attentional propagation, SPEC_PREDATOR 3.3): multi-head
    attention of ``x`` over ``source`` and an MLP on ``[x, message]``; the caller adds the residual.

    Heads are interleaved: the projected channel c belongs to head ``c mod num_heads``, dimension
    ``c div num_heads`` (discrepancy 4)."""

    def __init__(self, channels: int, num_heads: int = 4):
        super().__init__()
        if channels % num_heads:
            raise ValueError(f"cross attention: {channels} channels do not split into {num_heads} heads")
        self.num_heads = int(num_heads)
        self.query = nn.Conv1d(channels, channels, kernel_size=1)
        self.key = nn.Conv1d(channels, channels, kernel_size=1)
        self.value = nn.Conv1d(channels, channels, kernel_size=1)
        self.message = nn.Conv1d(channels, channels, kernel_size=1)
        self.mlp_expand = nn.Conv1d(2 * channels, 2 * channels, kernel_size=1)
        self.mlp_squeeze = nn.Conv1d(2 * channels, channels, kernel_size=1)
        nn.init.zeros_(self.mlp_squeeze.bias)

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        batch, channels = x.shape[0], x.shape[1]
        head_dim = channels // self.num_heads
        query = self.query(x).view(batch, head_dim, self.num_heads, -1)
        key = self.key(source).view(batch, head_dim, self.num_heads, -1)
        value = self.value(source).view(batch, head_dim, self.num_heads, -1)
        scores = torch.einsum("bdhn,bdhm->bhnm", query, key) / head_dim**0.5
        attended = torch.einsum("bhnm,bdhm->bdhn", F.softmax(scores, dim=-1), value)
        message = self.message(attended.contiguous().view(batch, channels, -1))
        hidden = F.relu(F.instance_norm(self.mlp_expand(torch.cat([x, message], dim=1)), eps=1e-5))
        return self.mlp_squeeze(hidden)


class OverlapGNN(nn.Module):
    """The sequence of ``layers`` ("self" / "cross"), one module per entry, shared by both clouds.
    Cross layers update sequentially: ``src += layer(src, tgt)``, then ``tgt += layer(tgt, src)`` with
    the updated src (discrepancy 4)."""

    def __init__(self, channels: int, layers: Sequence[str] = ("self", "cross", "self"), num_heads: int = 4,
                 k: int = 10):
        super().__init__()
        unknown = [name for name in layers if name not in ("self", "cross")]
        if unknown:
            raise ValueError(f"GNN layers must be 'self' or 'cross', got {unknown}")
        self.kinds = tuple(layers)
        self.layers = nn.ModuleList(EdgeConvLayer(channels, k) if kind == "self" else CrossAttentionLayer(channels, num_heads)
                                    for kind in self.kinds)

    def forward(self, src_coords, tgt_coords, src_feats, tgt_feats):
        """Channel-first per cloud; returns the final features and the stacked ``(1, C, n_src + n_tgt)``
        features after every layer (for inspection)."""
        after = []
        for kind, layer in zip(self.kinds, self.layers):
            if kind == "cross":
                src_feats = src_feats + layer(src_feats, tgt_feats)
                tgt_feats = tgt_feats + layer(tgt_feats, src_feats)
            else:
                src_feats = layer(src_coords, src_feats)
                tgt_feats = layer(tgt_coords, tgt_feats)
            after.append(torch.cat([src_feats, tgt_feats], dim=-1))
        return src_feats, tgt_feats, after


def cross_overlap_scores(src_norm: torch.Tensor, tgt_norm: torch.Tensor, src_logits: torch.Tensor,
                         tgt_logits: torch.Tensor, temperature: torch.Tensor) -> torch.Tensor:
    """Each node's softmax-weighted mean of the other cloud's overlap logits, the weights from the
    feature similarity over ``temperature`` (SPEC_PREDATOR 3.3 step 4); ``(n_src + n_tgt, 1)``."""
    similarity = torch.matmul(src_norm, tgt_norm.transpose(0, 1))
    src_scores = torch.matmul(F.softmax(similarity / temperature, dim=1), tgt_logits)
    tgt_scores = torch.matmul(F.softmax(similarity.transpose(0, 1) / temperature, dim=1), src_logits)
    return torch.cat((src_scores, tgt_scores), dim=0)
