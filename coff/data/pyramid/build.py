"""The stacked pyramid of one pair (:func:`build_pyramid`), as the official ``precompute_data_stack_mode`` builds it:
the grid-subsampled levels and, per level, one radius search per support cloud serving its three query sets."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
import torch

from coff.containers import PointPyramid
from coff.data.pyramid.grid import grid_subsample
from coff.data.pyramid.neighbors import _resolve_backend, _Searcher, _search_cloud, _stack
from coff.data.pyramid.validation import _as_int, _as_points, _positive_float


def _check_limits(neighbor_limits, num_stages: int) -> list[int]:
    if isinstance(neighbor_limits, (str, bytes)) or not isinstance(neighbor_limits, Iterable):
        raise ValueError(f"neighbor_limits must be a sequence of {num_stages} integers, got {neighbor_limits!r}")
    limits = [_as_int(n, "neighbor_limits entry") for n in neighbor_limits]
    if len(limits) != num_stages:
        raise ValueError(f"neighbor_limits needs one limit per stage ({num_stages}), got {len(limits)}: {limits}")
    return limits


def build_pyramid(
    ref_points,
    src_points,
    *,
    num_stages: int = 4,
    voxel_size: float = 0.025,
    base_radius: float = 2.5,
    neighbor_limits: Sequence[int] = (38, 36, 36, 38),
    backend: str = "auto",
) -> PointPyramid:
    """The stacked pyramid of one pair, as the official ``precompute_data_stack_mode`` builds it (SPEC 3.3).

    L0 = the input points (cast to float32, *not* voxelised); Li = ``grid_subsample(L(i-1), voxel_size * 2**i)``
    per cloud. With ``r_i = base_radius * voxel_size * 2**i``: ``neighbors[i]`` Li -> Li (``r_i``,
    ``neighbor_limits[i]``), ``subsampling[i]`` L(i+1) -> Li (``r_i``, ``neighbor_limits[i]``), ``upsampling[i]``
    Li -> L(i+1) (``2 r_i``, ``neighbor_limits[i+1]``); see :func:`radius_neighbors`. A limit <= 0 disables
    truncation for that level. Level i>0 points are in increasing voxel-key order per cloud (see the package docs).
    """
    ref = _as_points(ref_points, "ref_points (the ref cloud)")
    src = _as_points(src_points, "src_points (the src cloud)")
    stages = _as_int(num_stages, "num_stages")
    if stages < 1:
        raise ValueError(f"num_stages must be >= 1, got {num_stages}")
    v0 = _positive_float(voxel_size, "voxel_size")
    base = _positive_float(base_radius, "base_radius")
    limits = _check_limits(neighbor_limits, stages)
    backend = _resolve_backend(backend)

    levels = [[ref, src]]
    voxel = v0
    for _ in range(1, stages):
        voxel *= 2  # the official loop doubles the voxel before every subsampling (L1 uses 2 * v0)
        levels.append([grid_subsample(cloud, voxel) for cloud in levels[-1]])

    sizes = [[cloud.shape[0] for cloud in level] for level in levels]
    neighbors, subsampling, upsampling = [None] * stages, [None] * (stages - 1), [None] * (stages - 1)
    radius = base * v0
    for j in range(stages):
        # Every query set searched in level j shares radius r_j and limit nl[j]: neighbors[j] (Lj), subsampling[j]
        # (L(j+1)) and upsampling[j-1] (L(j-1), radius 2 r_(j-1) = r_j, limit nl[j]). One index per support cloud
        # and one library call per cloud serve all three.
        per_array = {"neighbors": [], "subsampling": [], "upsampling": []}
        sentinel = sum(sizes[j])
        for c in range(2):
            searcher = _Searcher(levels[j][c], backend)
            sets = [("neighbors", levels[j][c])]
            if j + 1 < stages:
                sets.append(("subsampling", levels[j + 1][c]))
            if j > 0:
                sets.append(("upsampling", levels[j - 1][c]))
            queries = np.concatenate([qs for _, qs in sets]) if len(sets) > 1 else sets[0][1]
            offset = sizes[j][0] if c else 0
            idx, counts = _search_cloud(searcher, queries, radius, limits[j], offset, sentinel)
            start = 0
            for name, qs in sets:
                stop = start + qs.shape[0]
                per_array[name].append((idx[start:stop], counts[start:stop]))
                start = stop
        neighbors[j] = _stack(per_array["neighbors"], sentinel)
        if j + 1 < stages:
            subsampling[j] = _stack(per_array["subsampling"], sentinel)
        if j > 0:
            upsampling[j - 1] = _stack(per_array["upsampling"], sentinel)
        radius *= 2

    return PointPyramid(
        points=[torch.from_numpy(np.concatenate(level)) for level in levels],
        lengths=[torch.tensor(s, dtype=torch.int64) for s in sizes],
        neighbors=[torch.from_numpy(a) for a in neighbors],
        subsampling=[torch.from_numpy(a) for a in subsampling],
        upsampling=[torch.from_numpy(a) for a in upsampling],
    )
