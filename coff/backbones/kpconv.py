"""Rigid KPConv (SPEC 4.1-4.2) and the stacked-batch blocks the KPConv backbones are made of (SPEC 4.3).

The blocks take their normalisation as a factory (``channels -> module``) and a ``bias`` switch, so
that one set of blocks serves GeoTransformer's KPConv-FPN (GroupNorm, biases) and Predator's
network (InstanceNorm over the stacked pair, no biases; SPEC_PREDATOR 3.1).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn

# Unit-scale disposition of 15 kernel points with a fixed centre (`k_015_center_3D.ply`, SPEC 4.1).
KERNEL_DISPOSITION_15 = (
    (0.0, 0.0, 0.0),
    (-0.4982061244651975, 0.4182679671551277, 0.1173671831925196),
    (-0.24123564899318725, -0.3421404836489065, -0.5115480969173494),
    (-0.2828808007398322, -0.5861426591615737, 0.11553227719987667),
    (0.29054036421745955, -0.10093209154426704, -0.5850910017747533),
    (0.428200390449578, 0.39929883025634566, -0.3068181339821517),
    (-0.635864927863347, -0.08196440772765984, -0.16090402983021967),
    (-0.4318108191655937, -0.14729416644105348, 0.4783095747872299),
    (-0.0446660016247351, 0.2797321413633876, 0.5972330819203726),
    (0.22552417024986607, -0.344625435411299, 0.5079465901181037),
    (0.6388921231157457, -0.16914905918114065, -0.011901081494663384),
    (-0.22552414870165857, 0.3446254511305206, -0.5079465890257602),
    (0.4905466554531465, 0.26880703235056747, 0.35219206363799427),
    (0.25233083792271604, -0.5970665260439326, -0.12951142127628598),
    (0.03415393794300986, 0.6585834126638934, 0.04513958377027336),
)

# Coordinate given to the padding ("shadow") support point: far from every kernel point.
SHADOW_COORDINATE = 1e6
LEAKY_SLOPE = 0.1
# Elements of the (queries, neighbours, kernel points) influence tensor per KPConv chunk.
_CHUNK_ELEMENTS = 1 << 18


def make_kernel_points(radius: float, kernel_size: int = 15, generator: torch.Generator | None = None) -> torch.Tensor:
    """Kernel points for a fresh layer: disposition + N(0, 0.01²) noise, scaled by ``radius``, rotated
    about z by a uniform angle (SPEC 4.1). Layers loaded from a checkpoint keep the stored points."""
    if kernel_size != 15:
        raise ValueError(f"only the 15-point kernel disposition is available, got kernel_size={kernel_size}")
    points = torch.tensor(KERNEL_DISPOSITION_15, dtype=torch.float64)
    points = (points + 0.01 * torch.randn(points.shape, dtype=torch.float64, generator=generator)) * radius
    theta = 2.0 * math.pi * torch.rand((), dtype=torch.float64, generator=generator)
    c, s = torch.cos(theta), torch.sin(theta)
    rotation = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return (points @ rotation).float()  # row-vector points: k <- k R


class KPConv(nn.Module):
    """Rigid kernel point convolution with linear influence and sum aggregation (SPEC 4.2).

    ``radius`` and ``sigma`` are constructor arguments (they come from the run config; SPEC 15.7),
    the kernel points are a buffer so that checkpoints carry them.
    """

    def __init__(self, in_channels: int, out_channels: int, radius: float, sigma: float, kernel_size: int = 15,
                 bias: bool = True):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.radius, self.sigma = float(radius), float(sigma)
        self.weight = nn.Parameter(torch.empty(kernel_size, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.register_buffer("kernel_points", make_kernel_points(radius, kernel_size))
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, radius={self.radius:g}, sigma={self.sigma:g}"

    def forward(self, support_feats, query_points, support_points, neighbor_indices):
        padded_points = torch.cat([support_points, torch.full_like(support_points[:1], SHADOW_COORDINATE)], 0)
        padded_feats = torch.cat([support_feats, torch.zeros_like(support_feats[:1])], 0)
        # The kernel-point influences are independent per query: computing them in chunks bounds the
        # (M, H, K, 3) temporaries to a few tens of MB (faster; the same values bit for bit). The
        # kernel-weight product below runs on all queries at once, as its rounding depends on M.
        rows = max(1, _CHUNK_ELEMENTS // max(1, neighbor_indices.shape[1] * self.kernel_points.shape[0]))
        chunks = [self._gather(padded_feats, padded_points, query_points[start:start + rows], neighbor_indices[start:start + rows])
                  for start in range(0, neighbor_indices.shape[0], rows)]
        weighted = torch.cat([w for w, _ in chunks], 0) if len(chunks) > 1 else chunks[0][0]  # (M,K,C)
        counts = torch.cat([c for _, c in chunks], 0) if len(chunks) > 1 else chunks[0][1]
        output = torch.sum(torch.matmul(weighted.permute(1, 0, 2), self.weight), dim=0)  # (M,O)
        # SPEC 4.2 step 5: normalise by the neighbours whose *feature sum* is positive, not by the
        # valid indices (with LeakyReLU inputs some real neighbours are not counted).
        output = output / torch.clamp(counts, min=1).unsqueeze(1)
        return output if self.bias is None else output + self.bias

    def _gather(self, padded_feats, padded_points, query_points, neighbor_indices):
        """Influence-weighted neighbour features (M,K,C) and the positive-feature neighbour counts (M,)."""
        m, h = neighbor_indices.shape
        flat = neighbor_indices.reshape(-1)
        offsets = (padded_points.index_select(0, flat).view(m, h, 3) - query_points.unsqueeze(1)).view(m * h, 3).T
        # Squared distance to each kernel point, ((dx*dx + dy*dy) + dz*dz) as the official sum over the
        # coordinates adds it, computed on (K, M*H) rows: the same values as the official (M, H, K, 3)
        # broadcast, whose 3-wide inner loop made it ~5x slower.
        squared = None
        for axis in range(3):
            d = offsets[axis].unsqueeze(0) - self.kernel_points[:, axis:axis + 1]
            d = d * d
            squared = d if squared is None else squared.add_(d)
        influence = torch.clamp(1.0 - torch.sqrt_(squared) / self.sigma, min=0.0)  # (K, M*H)
        influence = influence.T.contiguous().view(m, h, -1).transpose(1, 2)  # (M,K,H), the official layout
        neighbor_feats = padded_feats.index_select(0, flat).view(m, h, -1)  # (M,H,C)
        counts = torch.gt(torch.sum(neighbor_feats, dim=-1), 0.0).sum(dim=-1)
        return torch.matmul(influence, neighbor_feats), counts


class StackedGroupNorm(nn.GroupNorm):
    """GroupNorm over a stacked ``(N_ref + N_src, C)`` matrix seen as one ``(1, C, N)`` sample, so the
    statistics span both clouds together (SPEC 4.3, 18.5)."""

    def forward(self, x):
        return super().forward(x.transpose(0, 1).unsqueeze(0)).squeeze(0).transpose(0, 1)


class StackedInstanceNorm(nn.Module):
    """Predator's "BatchNormBlock": InstanceNorm1d without affine parameters or running statistics
    over a stacked ``(N, C)`` matrix seen as one ``(1, C, N)`` instance, i.e. each channel normalised
    over the points of both clouds (SPEC_PREDATOR 3.1). Train and eval mode compute the same."""

    def __init__(self, channels: int, eps: float = 1e-5):
        super().__init__()
        self.channels, self.eps = int(channels), float(eps)

    def extra_repr(self) -> str:
        return f"{self.channels}, eps={self.eps:g}"

    def forward(self, x):
        # the official op sequence (and so the memory layout the next Linear sees)
        y = nn.functional.instance_norm(x.unsqueeze(2).transpose(0, 2), eps=self.eps)
        return y.transpose(0, 2).squeeze(2)


#: Builds the normalisation of a block from its channel count.
NormFactory = Callable[[int], nn.Module]


def group_norm(groups: int) -> NormFactory:
    """GeoTransformer's normalisation: GroupNorm with ``groups`` groups over the stacked pair."""
    return lambda channels: StackedGroupNorm(groups, channels)


class UnaryBlock(nn.Module):
    """Linear -> norm -> LeakyReLU (optional); ``norm=None`` and ``relu=False`` give the bare Linear
    (LastUnaryBlock)."""

    def __init__(self, in_channels: int, out_channels: int, norm: NormFactory | None, relu: bool = True,
                 bias: bool = True):
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels, bias=bias)
        self.norm = norm(out_channels) if norm is not None else None
        self.relu = relu

    def forward(self, x):
        x = self.linear(x)
        if self.norm is not None:
            x = self.norm(x)
        return nn.functional.leaky_relu(x, LEAKY_SLOPE) if self.relu else x


class ConvBlock(nn.Module):
    """KPConv -> norm -> LeakyReLU."""

    def __init__(self, in_channels, out_channels, radius, sigma, norm: NormFactory, kernel_size=15, bias=True):
        super().__init__()
        self.conv = KPConv(in_channels, out_channels, radius, sigma, kernel_size, bias=bias)
        self.norm = norm(out_channels)

    def forward(self, feats, query_points, support_points, neighbor_indices):
        x = self.conv(feats, query_points, support_points, neighbor_indices)
        return nn.functional.leaky_relu(self.norm(x), LEAKY_SLOPE)


def neighbor_max_pool(feats: torch.Tensor, neighbor_indices: torch.Tensor) -> torch.Tensor:
    """Max over each row's neighbours; padding slots read a zero row (so a padded row's max is >= 0).
    Rows are pooled in chunks: the gathered (M, H, C) block would be a GB for CoFF's widths."""
    padded = torch.cat([feats, torch.zeros_like(feats[:1])], 0)
    h = neighbor_indices.shape[1]
    rows = max(1, _CHUNK_ELEMENTS // max(1, h * feats.shape[1]))
    return torch.cat([padded.index_select(0, block.reshape(-1)).view(block.shape[0], h, -1).max(dim=1)[0]
                      for block in neighbor_indices.split(rows)], 0)


class ResidualBlock(nn.Module):
    """Bottleneck KPConv residual block (SPEC 4.3); ``strided`` max-pools the shortcut to the query level."""

    def __init__(self, in_channels, out_channels, radius, sigma, norm: NormFactory, strided=False, kernel_size=15,
                 bias=True):
        super().__init__()
        mid = out_channels // 4
        self.strided = strided
        self.unary1 = UnaryBlock(in_channels, mid, norm, bias=bias) if in_channels != mid else nn.Identity()
        self.conv = KPConv(mid, mid, radius, sigma, kernel_size, bias=bias)
        self.conv_norm = norm(mid)
        self.unary2 = UnaryBlock(mid, out_channels, norm, relu=False, bias=bias)
        self.shortcut = (UnaryBlock(in_channels, out_channels, norm, relu=False, bias=bias)
                         if in_channels != out_channels else nn.Identity())

    def forward(self, feats, query_points, support_points, neighbor_indices):
        x = self.unary1(feats)
        x = self.conv(x, query_points, support_points, neighbor_indices)
        x = nn.functional.leaky_relu(self.conv_norm(x), LEAKY_SLOPE)
        x = self.unary2(x)
        shortcut = neighbor_max_pool(feats, neighbor_indices) if self.strided else feats
        return nn.functional.leaky_relu(x + self.shortcut(shortcut), LEAKY_SLOPE)


def nearest_upsample(feats: torch.Tensor, upsampling_indices: torch.Tensor) -> torch.Tensor:
    """Row i <- the nearest coarse point's row (column 0); zeros if no coarse point was in range."""
    padded = torch.cat([feats, torch.zeros_like(feats[:1])], 0)
    return padded[upsampling_indices[:, 0]]


def add_encoder(parent: nn.Module, input_dim: int, init_dim: int, num_stages: int,
                radius_sigma: Callable[[int], tuple[float, float]], norm: NormFactory, bias: bool = True,
                kernel_size: int = 15) -> list[list[str]]:
    """Add the KPConv encoder shared by KPConv-FPN and Predator (the same layer table, SPEC 4.4 and
    SPEC_PREDATOR 3.2) to ``parent`` as ``encoder{s}_{b}``; returns the block names per stage.

    Stage 1 works on level 0 (ConvBlock to width D, ResidualBlock to 2D); stage s >= 2 first pools
    level s-2 -> s-1 (strided ResidualBlock) and then doubles the width twice over. ``radius_sigma(l)``
    gives the KPConv radius and sigma at level l."""
    d = init_dim
    names = [["encoder1_1", "encoder1_2"]]
    parent.add_module("encoder1_1", ConvBlock(input_dim, d, *radius_sigma(0), norm, kernel_size, bias=bias))
    parent.add_module("encoder1_2", ResidualBlock(d, 2 * d, *radius_sigma(0), norm, kernel_size=kernel_size, bias=bias))
    for stage in range(2, num_stages + 1):
        width = d * 2 ** (stage - 1)
        stage_names = [f"encoder{stage}_{b}" for b in (1, 2, 3)]
        for name, (cin, cout, level, strided) in zip(stage_names, ((width, width, stage - 2, True),
                                                                   (width, 2 * width, stage - 1, False),
                                                                   (2 * width, 2 * width, stage - 1, False))):
            parent.add_module(name, ResidualBlock(cin, cout, *radius_sigma(level), norm, strided=strided,
                                                  kernel_size=kernel_size, bias=bias))
        names.append(stage_names)
    return names


def run_encoder(parent: nn.Module, names: list[list[str]], feats: torch.Tensor, points: list[torch.Tensor],
                neighbors: list[torch.Tensor], subsampling: list[torch.Tensor]) -> list[torch.Tensor]:
    """The encoder of ``add_encoder`` on a stacked pyramid; returns the output of every stage (level)."""
    outputs = []
    x = feats
    for stage, stage_names in enumerate(names):
        for b, name in enumerate(stage_names):
            if stage > 0 and b == 0:  # strided: level stage-1 -> stage
                x = getattr(parent, name)(x, points[stage], points[stage - 1], subsampling[stage - 1])
            else:
                x = getattr(parent, name)(x, points[stage], points[stage], neighbors[stage])
        outputs.append(x)
    return outputs
