"""Rigid KPConv (SPEC 4.1-4.2) and the stacked-batch blocks KPConv-FPN is made of (SPEC 4.3)."""

from __future__ import annotations

import math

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

    def __init__(self, in_channels: int, out_channels: int, radius: float, sigma: float, kernel_size: int = 15):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.radius, self.sigma = float(radius), float(sigma)
        self.weight = nn.Parameter(torch.empty(kernel_size, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels))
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
        return output + self.bias

    def _gather(self, padded_feats, padded_points, query_points, neighbor_indices):
        """Influence-weighted neighbour features (M,K,C) and the positive-feature neighbour counts (M,)."""
        neighbors = padded_points[neighbor_indices] - query_points.unsqueeze(1)  # (M,H,3)
        differences = neighbors.unsqueeze(2) - self.kernel_points  # (M,H,K,3)
        distances = torch.sqrt(torch.sum(differences**2, dim=3))
        influence = torch.clamp(1.0 - distances / self.sigma, min=0.0).transpose(1, 2)  # (M,K,H)
        neighbor_feats = padded_feats[neighbor_indices]  # (M,H,C)
        counts = torch.gt(torch.sum(neighbor_feats, dim=-1), 0.0).sum(dim=-1)
        return torch.matmul(influence, neighbor_feats), counts


class StackedGroupNorm(nn.GroupNorm):
    """GroupNorm over a stacked ``(N_ref + N_src, C)`` matrix seen as one ``(1, C, N)`` sample, so the
    statistics span both clouds together (SPEC 4.3, 18.5)."""

    def forward(self, x):
        return super().forward(x.transpose(0, 1).unsqueeze(0)).squeeze(0).transpose(0, 1)


class UnaryBlock(nn.Module):
    """Linear -> GroupNorm -> LeakyReLU (optional); ``norm=False`` gives the bare Linear (LastUnaryBlock)."""

    def __init__(self, in_channels: int, out_channels: int, groups: int, relu: bool = True, norm: bool = True):
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels)
        self.norm = StackedGroupNorm(groups, out_channels) if norm else None
        self.relu = relu

    def forward(self, x):
        x = self.linear(x)
        if self.norm is not None:
            x = self.norm(x)
        return nn.functional.leaky_relu(x, LEAKY_SLOPE) if self.relu else x


class ConvBlock(nn.Module):
    """KPConv -> GroupNorm -> LeakyReLU."""

    def __init__(self, in_channels, out_channels, radius, sigma, groups, kernel_size=15):
        super().__init__()
        self.conv = KPConv(in_channels, out_channels, radius, sigma, kernel_size)
        self.norm = StackedGroupNorm(groups, out_channels)

    def forward(self, feats, query_points, support_points, neighbor_indices):
        x = self.conv(feats, query_points, support_points, neighbor_indices)
        return nn.functional.leaky_relu(self.norm(x), LEAKY_SLOPE)


def neighbor_max_pool(feats: torch.Tensor, neighbor_indices: torch.Tensor) -> torch.Tensor:
    """Max over each row's neighbours; padding slots read a zero row (so a padded row's max is >= 0).
    Rows are pooled in chunks: the gathered (M, H, C) block would be a GB for CoFF's widths."""
    padded = torch.cat([feats, torch.zeros_like(feats[:1])], 0)
    rows = max(1, _CHUNK_ELEMENTS // max(1, neighbor_indices.shape[1] * feats.shape[1]))
    return torch.cat([padded[neighbor_indices[start:start + rows]].max(dim=1)[0]
                      for start in range(0, neighbor_indices.shape[0], rows)], 0)


class ResidualBlock(nn.Module):
    """Bottleneck KPConv residual block (SPEC 4.3); ``strided`` max-pools the shortcut to the query level."""

    def __init__(self, in_channels, out_channels, radius, sigma, groups, strided=False, kernel_size=15):
        super().__init__()
        mid = out_channels // 4
        self.strided = strided
        self.unary1 = UnaryBlock(in_channels, mid, groups) if in_channels != mid else nn.Identity()
        self.conv = KPConv(mid, mid, radius, sigma, kernel_size)
        self.conv_norm = StackedGroupNorm(groups, mid)
        self.unary2 = UnaryBlock(mid, out_channels, groups, relu=False)
        self.shortcut = UnaryBlock(in_channels, out_channels, groups, relu=False) if in_channels != out_channels else nn.Identity()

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
