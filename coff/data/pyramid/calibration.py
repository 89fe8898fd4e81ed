"""Neighbour-limit calibration: the official ``calibrate_neighbors_stack_mode`` (:func:`calibrate_neighbor_limits`)
and its histogram size (:func:`neighbor_histogram_size`)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from coff.data.pyramid.build import build_pyramid
from coff.data.pyramid.validation import _as_int, _positive_float


def neighbor_histogram_size(voxel_size: float, base_radius: float) -> int:
    """``hist_n = ceil(4/3 * pi * (r0 / v0 + 1)**3)`` with ``r0 = base_radius * v0`` (180 for the 3DMatch config)."""
    v0 = _positive_float(voxel_size, "voxel_size")
    r0 = _positive_float(base_radius, "base_radius") * v0
    return int(np.ceil(4 / 3 * np.pi * (r0 / v0 + 1) ** 3))


def _pair_clouds(pair, i: int):
    if isinstance(pair, Mapping):
        if "ref_points" in pair and "src_points" in pair:
            return pair["ref_points"], pair["src_points"]
        raise ValueError(f"pair {i}: a mapping needs 'ref_points' and 'src_points', got keys {sorted(pair)}")
    if isinstance(pair, (tuple, list)) and len(pair) >= 2:
        return pair[0], pair[1]
    raise ValueError(f"pair {i} must be a (ref_points, src_points) tuple, got {type(pair).__name__}")


def calibrate_neighbor_limits(
    pairs: Iterable,
    *,
    num_stages: int,
    voxel_size: float,
    base_radius: float,
    keep_ratio: float = 0.8,
    sample_threshold: int = 2000,
    backend: str = "auto",
) -> list[int]:
    """The official ``calibrate_neighbors_stack_mode``: ~``keep_ratio`` quantile of each level's neighbourhood size.

    For each ``(ref, src)`` pair (tuples, or mappings with ``ref_points`` / ``src_points``), build the pyramid with
    limits ``[hist_n] * num_stages`` (:func:`neighbor_histogram_size`), add the number of valid entries per row of
    every ``neighbors[i]`` to a ``hist_n``-bin histogram per level (as the official ``bincount(...)[:hist_n]``, a
    row with exactly ``hist_n`` neighbours falls outside the histogram), and stop as soon as every level's
    histogram holds more than ``sample_threshold`` counts. ``nl[i]`` = the number of bins whose cumulative count is
    ``< keep_ratio * total``.
    """
    stages = _as_int(num_stages, "num_stages")
    if stages < 1:
        raise ValueError(f"num_stages must be >= 1, got {num_stages}")
    ratio = float(keep_ratio)
    if not 0 < ratio <= 1:
        raise ValueError(f"keep_ratio must be in (0, 1], got {keep_ratio!r}")
    threshold = _as_int(sample_threshold, "sample_threshold")
    hist_n = neighbor_histogram_size(voxel_size, base_radius)
    hists = np.zeros((stages, hist_n), dtype=np.int64)
    seen = 0
    for i, pair in enumerate(pairs):
        ref, src = _pair_clouds(pair, i)
        pyramid = build_pyramid(
            ref, src, num_stages=stages, voxel_size=voxel_size, base_radius=base_radius,
            neighbor_limits=[hist_n] * stages, backend=backend,
        )
        seen += 1
        for level, neighbors in enumerate(pyramid.neighbors):
            nb = neighbors.numpy()
            counts = (nb < nb.shape[0]).sum(axis=1)
            hists[level] += np.bincount(counts, minlength=hist_n)[:hist_n]
        if hists.sum(axis=1).min() > threshold:
            break
    if seen == 0:
        raise ValueError("calibrate_neighbor_limits needs at least one (ref, src) pair; got an empty iterable")
    cum = np.cumsum(hists, axis=1)
    return [int(n) for n in (cum < ratio * cum[:, -1:]).sum(axis=1)]
