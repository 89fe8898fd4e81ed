"""Projection of camera-frame points onto the feature grid, with the depth gate (SPEC 5.4; fixture
coff_pixel_features_3dmatch, README step 6), reproducing the official float32 arithmetic bit for bit.

The official code multiplies a float32 4x4 ``K4`` (adjusted K in the upper-left block) with
``[x, y, z, 1]`` by ``torch.mm``; MKL's sgemm forms ``a = fma(cx, z, fx*x)`` and
``b = fma(cy, z, fy*y)``, and ``z`` passes through exactly. Here the fused multiply-add is emulated
exactly in float64 (``fma_float32``), so the bits do not depend on the BLAS or the CPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

def fma_float32(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Correctly rounded float32 ``a * b + c`` (one rounding), for float32 inputs.

    ``a * b`` is exact in float64 (24 + 24 bits); the float64 sum ``s`` and its exact error ``e``
    (TwoSum) give the exact value ``s + e``. Rounding ``s`` to float32 is correct except when ``s`` is
    exactly halfway between two float32 values and ``e != 0``: then ``e``'s sign picks the side.
    """
    a, b, c = (np.asarray(t, dtype=np.float32).astype(np.float64) for t in (a, b, c))
    p = a * b
    s = p + c
    bp = s - c
    e = (p - bp) + (c - (s - bp))
    r = s.astype(np.float32)
    rd = r.astype(np.float64)
    toward = np.nextafter(r, np.where(s > rd, np.inf, -np.inf).astype(np.float32))
    halfway = (s != rd) & (s == (rd + toward.astype(np.float64)) * 0.5) & (e != 0)
    # at a halfway s, e > 0 means the exact value lies above s
    fix = halfway & ((e > 0) == (toward.astype(np.float64) > rd))
    return np.where(fix, toward, r)


@dataclass
class Projection:
    """Per-point projection into one view (N points).

    ``uv`` (N, 2) float32 ``(u, v)`` = (column, row) before truncation; ``pixel_rc`` (N, 2) int64
    ``(row, col) = (trunc(v), trunc(u))`` for every point, out-of-image ones included; ``in_image``
    (N,) bool; ``valid`` (N,) bool = in image and depth-consistent; ``z`` (N,) float32.
    """

    uv: np.ndarray
    pixel_rc: np.ndarray
    in_image: np.ndarray
    valid: np.ndarray
    z: np.ndarray


def project_points(points_cam: np.ndarray, intrinsics: np.ndarray, depth: np.ndarray | None,
                   grid_size: tuple[int, int], depth_threshold: float = 0.1) -> Projection:
    """Project ``points_cam`` (N, 3) with ``intrinsics`` (3x3, already adjusted to ``grid_size`` =
    (rows, cols)) and gate with ``depth`` ((rows, cols) metres, 0 = invalid).

    Float32 throughout: ``u = fma(cx, z, fx*x) / z``; pixel indices truncate toward zero (u in (-1, 0)
    maps to column 0, SPEC 18 item 11); in image = ``0 <= row < rows and 0 <= col < cols`` (no z > 0
    test, as in OFF); valid = in image and ``|z - D[row, col]| < float32(depth_threshold)``, strictly.
    Without ``depth`` every in-image point is valid.
    """
    pts = np.asarray(points_cam, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"expected camera-frame points of shape (N, 3), got {pts.shape}")
    k = np.asarray(intrinsics, dtype=np.float64).astype(np.float32)
    rows, cols = grid_size
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    a = fma_float32(np.full_like(z, k[0, 2]), z, x * k[0, 0])
    b = fma_float32(np.full_like(z, k[1, 2]), z, y * k[1, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        u = a / z
        v = b / z
    uv = np.stack([u, v], axis=1)
    # .long() semantics: truncation toward zero; non-finite values (z = 0) are out of the image
    finite = np.isfinite(u) & np.isfinite(v)
    safe_u = np.where(finite, np.clip(u, -2.0**62, 2.0**62), -1.0)
    safe_v = np.where(finite, np.clip(v, -2.0**62, 2.0**62), -1.0)
    col = np.trunc(safe_u).astype(np.int64)
    row = np.trunc(safe_v).astype(np.int64)
    in_image = finite & (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
    valid = in_image.copy()
    if depth is not None:
        depth = np.asarray(depth, dtype=np.float32)
        if depth.shape != (rows, cols):
            raise ValueError(f"depth map has shape {depth.shape}, expected the grid size {(rows, cols)}")
        idx = np.flatnonzero(in_image)
        d = depth[row[idx], col[idx]]
        valid[idx] = np.abs(z[idx] - d) < np.float32(depth_threshold)
    return Projection(uv=uv, pixel_rc=np.stack([row, col], axis=1), in_image=in_image, valid=valid, z=z)
