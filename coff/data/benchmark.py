"""3DMatch-style benchmark files (SPEC 2.1): ``gt.log`` (Redwood trajectory format), ``gt.info``
(6x6 information matrices) and ``gt_overlap.log`` (``i,j,overlap``), plus the quantities they hold.

A ``gt.log`` block ``i j n`` holds the 4x4 transform mapping fragment j (src) into fragment i (ref).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from coff.utils.atomic import atomic_write_text


class BenchmarkFileError(ValueError):
    """A benchmark file that cannot be read; the message names the file, the line and the problem."""


@dataclass
class LogEntry:
    """One block of ``gt.log`` / ``gt.info``: fragments ``i`` (ref) and ``j`` (src), the header's third
    field ``n`` (fragment count, or a running counter in the planar subsets) and its matrix (4x4
    transform j -> i, or 6x6 information matrix)."""

    i: int
    j: int
    n: int
    matrix: np.ndarray


def _read_blocks(path: str | Path, rows: int) -> list[LogEntry]:
    path = Path(path)
    if not path.is_file():
        raise BenchmarkFileError(f"{path}: benchmark file not found")
    lines = [(no, line.split()) for no, line in enumerate(path.read_text().splitlines(), 1) if line.strip()]
    if len(lines) % (rows + 1):
        raise BenchmarkFileError(f"{path}: {len(lines)} non-empty lines is not a multiple of {rows + 1} "
                                 f"(a header and {rows} matrix rows per pair)")
    entries = []
    for b in range(0, len(lines), rows + 1):
        no, header = lines[b]
        try:
            i, j, n = (int(x) for x in header[:3])
            if len(header) != 3:
                raise ValueError
        except ValueError:
            raise BenchmarkFileError(f"{path}:{no}: expected a header 'i j n' of three integers, got {' '.join(header)!r}") from None
        try:
            matrix = np.array([[float(x) for x in fields] for _, fields in lines[b + 1:b + 1 + rows]])
        except ValueError:
            raise BenchmarkFileError(f"{path}:{lines[b + 1][0]}: matrix rows of pair {i} {j} are not numeric") from None
        if matrix.shape != (rows, rows):
            raise BenchmarkFileError(f"{path}:{lines[b + 1][0]}: pair {i} {j} needs a {rows}x{rows} matrix, got shape {matrix.shape}")
        entries.append(LogEntry(i, j, n, matrix))
    return entries


def _write_blocks(path: str | Path, entries: Iterable[LogEntry], rows: int) -> None:
    out = []
    for e in entries:
        matrix = np.asarray(e.matrix, dtype=np.float64)
        if matrix.shape != (rows, rows):
            raise ValueError(f"pair {e.i} {e.j}: expected a {rows}x{rows} matrix, got {matrix.shape}")
        out.append(f"{e.i}\t {e.j}\t {e.n}\t")
        out += ["\t ".join(f"{v: .8e}" for v in row) + "\t" for row in matrix]
    atomic_write_text(path, "\n".join(out) + "\n")


def read_gt_log(path: str | Path) -> list[LogEntry]:
    return _read_blocks(path, 4)


def write_gt_log(path: str | Path, entries: Iterable[LogEntry]) -> None:
    _write_blocks(path, entries, 4)


def read_gt_info(path: str | Path) -> list[LogEntry]:
    return _read_blocks(path, 6)


def write_gt_info(path: str | Path, entries: Iterable[LogEntry]) -> None:
    _write_blocks(path, entries, 6)


def read_overlap_log(path: str | Path) -> dict[tuple[int, int], float]:
    """``gt_overlap.log`` as {(i, j): overlap}."""
    path = Path(path)
    if not path.is_file():
        raise BenchmarkFileError(f"{path}: overlap file not found")
    out = {}
    for no, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            i, j, overlap = line.split(",")
            out[(int(i), int(j))] = float(overlap)
        except ValueError:
            raise BenchmarkFileError(f"{path}:{no}: expected 'i,j,overlap', got {line!r}") from None
    return out


def write_overlap_log(path: str | Path, overlaps: dict[tuple[int, int], float] | Sequence[tuple[int, int, float]]) -> None:
    items = overlaps.items() if isinstance(overlaps, dict) else (((i, j), o) for i, j, o in overlaps)
    atomic_write_text(path, "".join(f"{i},{j},{o:.4f}\n" for (i, j), o in items))


def overlap_ratio(ref_points: np.ndarray, src_points: np.ndarray, transform: np.ndarray, radius: float = 0.0375) -> float:
    """Fraction of **ref** points with a GT-aligned src point within ``radius`` (3.75 cm): what the
    official ``gt_overlap.log`` holds (checked on the real redkitchen pairs)."""
    aligned = np.asarray(src_points, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]
    distances, _ = cKDTree(aligned).query(np.asarray(ref_points, dtype=np.float64), distance_upper_bound=radius)
    return float(np.isfinite(distances).mean()) if len(ref_points) else 0.0


def information_matrix(ref_points: np.ndarray, src_points: np.ndarray, transform: np.ndarray, radius: float = 0.05,
                       max_correspondences: int = 5000, seed: int = 0) -> np.ndarray:
    """The 6x6 ``gt.info`` matrix: ``sum G^T G`` with ``G = [I | -[p]x]`` over up to
    ``max_correspondences`` GT-aligned src points ``p`` (ref frame) with a ref point within
    ``radius``; ``[0, 0]`` is the number used. Rows: translation first, then rotation. (On the real
    redkitchen pairs this agrees with the official files to a few % after normalising by [0, 0];
    they were sampled from the full-resolution fragments.)"""
    aligned = np.asarray(src_points, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]
    distances, _ = cKDTree(np.asarray(ref_points, dtype=np.float64)).query(aligned, distance_upper_bound=radius)
    points = aligned[np.isfinite(distances)]
    if len(points) > max_correspondences:
        points = points[np.sort(np.random.default_rng(seed).choice(len(points), max_correspondences, replace=False))]
    x, y, z = points.T
    g = np.zeros((len(points), 3, 6))
    g[:, [0, 1, 2], [0, 1, 2]] = 1.0
    # -[p]x = [[0, z, -y], [-z, 0, x], [y, -x, 0]]
    g[:, 0, 4], g[:, 0, 5] = z, -y
    g[:, 1, 3], g[:, 1, 5] = -z, x
    g[:, 2, 3], g[:, 2, 4] = y, -x
    return np.einsum("nki,nkj->ij", g, g)
