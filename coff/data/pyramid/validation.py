"""Input checks shared by every stage of the pyramid: point arrays, positive floats, integers and cloud sizes,
each giving a clear ``ValueError``."""

from __future__ import annotations

import math
import operator

import numpy as np
import torch


def _as_points(points, name: str, *, allow_empty: bool = False) -> np.ndarray:
    """``points`` as a C-contiguous ``(N, 3)`` float32 array with finite values, or a clear ``ValueError``."""
    if isinstance(points, torch.Tensor):
        points = points.detach().cpu().numpy()
    try:
        arr = np.asarray(points)
    except Exception as exc:  # ragged lists etc.
        raise ValueError(f"{name} must be an (N, 3) array of coordinates: {exc}") from exc
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{name} must hold real numbers, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {tuple(arr.shape)}")
    if arr.shape[0] == 0 and not allow_empty:
        raise ValueError(f"{name} is empty (0 points); every cloud needs at least one point")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise ValueError(
            f"{name} has {bad.size} point(s) with NaN/inf coordinates (after the cast to float32), "
            f"first at row {int(bad[0])}: {arr[bad[0]].tolist()}"
        )
    return arr


def _positive_float(value, name: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a positive number, got {value!r}") from exc
    if not (math.isfinite(out) and out > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return out


def _as_int(value, name: str) -> int:
    if isinstance(value, bool):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    try:
        return operator.index(value)
    except TypeError:
        pass
    if isinstance(value, float) and value.is_integer():
        return int(value)
    raise ValueError(f"{name} must be an integer, got {value!r}")


def _as_lengths(lengths, total: int, name: str) -> list[int]:
    if isinstance(lengths, torch.Tensor):
        lengths = lengths.detach().cpu().tolist()
    elif isinstance(lengths, np.ndarray):
        lengths = lengths.tolist()
    try:
        out = [_as_int(n, name) for n in lengths]
    except TypeError as exc:
        raise ValueError(f"{name} must be a sequence of cloud sizes, got {lengths!r}") from exc
    if not out or any(n < 0 for n in out):
        raise ValueError(f"{name} must be a non-empty sequence of non-negative sizes, got {out}")
    if sum(out) != total:
        raise ValueError(f"{name} = {out} sums to {sum(out)}, but the stacked array has {total} points")
    return out
