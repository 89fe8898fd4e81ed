"""Barycentre grid subsampling of one cloud (the official ``grid_subsampling`` rule, in numpy, float32 throughout)."""

from __future__ import annotations

import numpy as np

from coff.data.pyramid.validation import _as_points, _positive_float


def grid_subsample(points, voxel_size: float, *, return_keys: bool = False):
    """Barycentre grid subsampling of one cloud (the official C++ rule, float32 throughout).

    ``origin = floor(min_xyz * float32(1/v)) * v``; voxel ``(iX, iY, iZ) = floor((p - origin) / v)``;
    ``nX = floor((max_x - origin_x) / v) + 1`` (same for y); ``key = iX + nX*iY + nX*nY*iZ``. Each non-empty voxel
    gives one point: the float32 running sum of its points *in input order* times ``float32(1.0/count)``.

    Keys are uint64 as in the C++ code (a voxel index of -1, possible when the origin rounds above the minimum,
    wraps around exactly as there). Output order: increasing (uint64) voxel key - deterministic; the official code
    emits libstdc++ ``unordered_map`` order, which is not reproduced. With ``return_keys=True`` returns
    ``(points (M,3) float32, keys (M,) uint64, counts (M,) int64)``; otherwise just the points.
    """
    pts = _as_points(points, "points")
    v_in = _positive_float(voxel_size, "voxel_size")
    v = np.float32(v_in)
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"voxel_size {voxel_size!r} is not representable as a positive float32")
    inv_v = np.float32(1.0 / float(v))  # C++: (1. / voxel_size) in double, passed on as float
    min_corner = pts.min(axis=0)
    max_corner = pts.max(axis=0)
    origin = np.floor(min_corner * inv_v) * v
    dims = (np.floor((max_corner - origin) / v) + np.float32(1)).astype(np.int64)
    cell = np.floor((pts - origin) / v).astype(np.int64)
    nx, ny = int(dims[0]), int(dims[1])
    nz = int(cell[:, 2].max()) + 1
    if nx * ny * nz >= 2**62:
        raise ValueError(
            f"grid_subsample: a {nx} x {ny} x {nz} voxel grid (voxel {v_in}) is too large for 64-bit keys; "
            "is voxel_size in the same unit as the points?"
        )
    # floor(min * 1/v) * v can round to just above the minimum (e.g. min z = 0.65, v = 0.05 gives origin 0.65000004),
    # and the minimum point then gets voxel index -1. The C++ code casts -1.0f to size_t (x86-64: 2**64 - 1) and
    # the uint64 key arithmetic wraps; int64 arithmetic reinterpreted as uint64 gives the same keys, so such a point
    # becomes its own voxel exactly as in the official output (it happens in the 3DMatch fixture's src level 1).
    keys = (cell[:, 0] + nx * cell[:, 1] + (nx * ny) * cell[:, 2]).view(np.uint64)
    uniq, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.zeros((uniq.size, 3), dtype=np.float32)
    np.add.at(sums, inverse, pts)  # unbuffered, in index order: a sequential float32 running sum per voxel
    out = sums * (1.0 / counts).astype(np.float32)[:, None]
    if return_keys:
        return out, uniq, counts.astype(np.int64)
    return out
