"""Stacked, strict radius search with the official truncation/padding layout (:func:`radius_neighbors`): the
library backends (Open3D, SciPy), one index per support cloud (``_Searcher``), the float32 re-check of the library
results on up to two threads, and the stacking of per-cloud blocks."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from coff.data.pyramid.validation import _as_int, _as_lengths, _as_points, _positive_float

# Relative slack between float32 squared distances and the library's (or exact) ones. The rounding error of
# ((dx*dx + dy*dy) + dz*dz) in float32 is below ~5 ulp (3e-7 relative); 1e-6 is a safe bound.
_REL_TOL = 1e-6
# The library searches a slightly larger radius, so that no float32-inside point is lost to its own arithmetic.
_RADIUS_INFLATION = 4e-6
_LOW32 = np.int64(0xFFFFFFFF)
_BACKENDS = ("auto", "open3d", "scipy")


def _resolve_backend(backend: str) -> str:
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    if backend == "auto":
        try:
            import open3d.core  # noqa: F401
        except Exception:  # pragma: no cover - depends on the platform
            return "scipy"
        return "open3d"
    return backend


class _Searcher:
    """k-nearest-within-radius queries on one support cloud (one library index, reused by every query set)."""

    def __init__(self, support: np.ndarray, backend: str):
        self.support = support
        self.n = support.shape[0]
        self.backend = backend
        self._index = None
        self._index_radius = None
        # per-axis copies make the float32 distance gathers cheap; the extra last entry is a far dummy point that
        # the libraries' padding index (-1 for Open3D, n for SciPy) lands on
        far = np.float32(3e38)
        self.columns = [np.append(support[:, a], far) for a in range(3)]

    def query(self, queries: np.ndarray, radius: float, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Up to ``k`` nearest supports within ``radius`` (library arithmetic): ``(indices (Q, k), counts)``, padded
        with -1 (Open3D) or ``n`` (SciPy)."""
        if self.backend == "open3d":
            import open3d.core as o3c

            if self._index is None:
                self._index = o3c.nns.NearestNeighborSearch(o3c.Tensor.from_numpy(self.support))
            if self._index_radius != radius:
                self._index.hybrid_index(radius)
                self._index_radius = radius
            idx, _, counts = self._index.hybrid_search(o3c.Tensor.from_numpy(queries), radius, int(k))
            return idx.numpy(), counts.numpy()
        from scipy.spatial import cKDTree

        if self._index is None:
            self._index = cKDTree(self.support)
        dist, idx = self._index.query(queries, k=int(k), distance_upper_bound=radius, workers=-1)
        if idx.ndim == 1:
            idx = idx[:, None]
            dist = dist[:, None]
        return idx.astype(np.int64, copy=False), np.isfinite(dist).sum(axis=1)  # padding index: n


_PARALLEL_MIN_ROWS = 8192
_POOL: tuple[int, ThreadPoolExecutor] | None = None  # (owning pid, one helper thread)


def _thread_pool() -> ThreadPoolExecutor | None:
    """One helper thread (the caller is the other) when torch allows >= 2 threads and there are >= 2 CPUs, else None.

    Created lazily per process: a forked child (e.g. a DataLoader worker) gets its own, never the parent's dead one.
    """
    global _POOL
    if min(torch.get_num_threads(), os.cpu_count() or 1) < 2:
        return None
    if _POOL is None or _POOL[0] != os.getpid():
        _POOL = (os.getpid(), ThreadPoolExecutor(max_workers=1, thread_name_prefix="coff-pyramid"))
    return _POOL[1]


def _pack_keys(d2: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """int64 keys ``(float32 bits of d2) << 32 | (idx mod 2**32)``, ordered like (d2, idx) for d2 >= 0 (``idx`` is
    reduced mod 2**32 in place)."""
    key = d2.view(np.int32).astype(np.int64)
    key <<= 32
    np.bitwise_and(idx, _LOW32, out=idx)
    key |= idx
    return key


def _key_distance(key: np.ndarray) -> np.ndarray:
    """The float32 distance packed in the high word of ``_pack_keys`` keys."""
    return (key >> 32).astype(np.int32).view(np.float32)


def _search_round(
    searcher: _Searcher, queries: np.ndarray, search_radius: float, r2: np.float32, k: int, limit: int,
    offset: int, sentinel: int,
):
    """One library query + the float32 re-check (see ``_check_rows``); large query sets are re-checked in two
    row halves on two threads (numpy releases the GIL inside its loops)."""
    lib_idx, lib_counts = searcher.query(queries, search_radius, k)
    args = (searcher.columns, r2, k, limit, offset, sentinel)
    num_q = queries.shape[0]
    pool = _thread_pool() if num_q >= _PARALLEL_MIN_ROWS else None
    if pool is None:
        return _check_rows(queries, lib_idx, lib_counts, *args)
    half = num_q // 2
    first = pool.submit(_check_rows, queries[:half], lib_idx[:half], lib_counts[:half], *args)
    second = _check_rows(queries[half:], lib_idx[half:], lib_counts[half:], *args)
    first = first.result()
    return tuple(np.concatenate([a, b]) for a, b in zip(first, second))


def _check_rows(queries, lib_idx, lib_counts, columns, r2: np.float32, k: int, limit: int, offset: int, sentinel: int):
    """The float32 re-check of library results.

    Returns ``(idx, kept, decided)``: GLOBAL support indices (local + ``offset``) sorted by (float32 distance,
    index) and padded with ``sentinel``, ``(Q, k)``; the number of neighbours each row keeps; and whether the row is
    decided (no point the library did not return can change it).
    """
    sx, sy, sz = columns
    # ((dx*dx + dy*dy) + dz*dz) in float32, the official nanoflann metric. The library's padding index (-1 or n)
    # gathers the far dummy point at the end of the columns, whose squared distance overflows to inf.
    with np.errstate(over="ignore", invalid="ignore"):
        d2 = sx[lib_idx]
        d2 -= queries[:, 0:1]
        d2 *= d2
        tmp = sy[lib_idx]
        tmp -= queries[:, 1:2]
        tmp *= tmp
        d2 += tmp
        tmp = sz[lib_idx]
        tmp -= queries[:, 2:3]
        tmp *= tmp
        d2 += tmp
    # Sort every row by (float32 distance, index). The library's order follows its own distances, but exact ties come
    # in traversal order (and a library could differ from our float32 value in the last bit). The bits of a
    # non-negative float32 are monotonic as an integer, so (distance, index) packs into one int64 key; the padding
    # (inf, index -1 -> low word 0xFFFFFFFF) and anything at or beyond the radius sort last.
    key = _pack_keys(d2, lib_idx)
    key.sort(axis=1)
    outside = key >= (np.int64(r2.view(np.int32)) << 32)  # not d2 < r2 (strict)
    n_valid = k - np.count_nonzero(outside, axis=1)
    kept = np.minimum(n_valid, limit) if limit > 0 else n_valid
    # Rows the library filled completely may miss points. An unreturned point's float32 distance is at least
    # (largest returned) * (1 - tol); the row is decided if that is beyond what it needs: the distance of its last
    # kept neighbour when truncated to ``limit``, else the radius.
    decided = lib_counts < k
    undecided = ~decided
    if undecided.any():
        far = _key_distance(key[undecided, -1])  # no padding in these rows
        need = np.full(far.shape, r2, dtype=np.float32)
        if limit > 0:
            cut = undecided.copy()
            cut[undecided] = ~outside[undecided, limit - 1]
            need[cut[undecided]] = _key_distance(key[cut, limit - 1])
        decided[undecided] = far.astype(np.float64) * (1.0 - _REL_TOL) > need.astype(np.float64)
    idx = key
    idx &= _LOW32
    if offset:
        idx += offset
    np.copyto(idx, sentinel, where=outside)
    return idx, kept, decided


def _search_cloud(searcher: _Searcher, queries: np.ndarray, radius: float, limit: int, offset: int, sentinel: int):
    """All rows of one query set against one support cloud.

    Returns ``(indices (Q, w), counts (Q,))``: global indices (local + ``offset``) padded with ``sentinel``,
    ``w`` = the largest count (possibly a view of a wider array).
    """
    num_q = queries.shape[0]
    if num_q == 0 or searcher.n == 0:
        return np.full((num_q, 0), sentinel, dtype=np.int64), np.zeros(num_q, dtype=np.int64)
    if offset + searcher.n >= 2**31 or sentinel >= 2**31:
        raise ValueError(f"point cloud too large ({sentinel} stacked points)")
    r32 = np.float32(radius)
    r2 = r32 * r32
    search_radius = float(r32) * (1.0 + _RADIUS_INFLATION)
    k = limit + 1 if limit > 0 else 32
    idx, counts, decided = _search_round(searcher, queries, search_radius, r2, k, limit, offset, sentinel)
    rows = np.flatnonzero(~decided)
    extra = []  # (rows, idx) pieces wider than ``idx`` (only without a limit)
    while rows.size:
        if k > searcher.n:  # cannot happen: a search with k > n returns everything
            raise RuntimeError("radius search did not converge")
        k = min(4 * k, searcher.n + 1)
        sub_idx, sub_counts, sub_decided = _search_round(
            searcher, queries[rows], search_radius, r2, k, limit, offset, sentinel
        )
        done = rows[sub_decided]
        counts[done] = sub_counts[sub_decided]
        if limit > 0:  # kept <= limit < idx.shape[1]: overwrite the undecided rows in place
            idx[done] = sub_idx[sub_decided, : idx.shape[1]]
        else:
            extra.append((done, sub_idx[sub_decided]))
        rows = rows[~sub_decided]
    width = int(counts.max())
    if extra and width > idx.shape[1]:
        wide = np.full((num_q, width), sentinel, dtype=np.int64)
        wide[:, : idx.shape[1]] = idx
        idx = wide
    for done, sub_idx in extra:
        w = min(width, sub_idx.shape[1])
        idx[done, :w] = sub_idx[:, :w]
        idx[done, w:] = sentinel
    return idx[:, :width], counts


def _stack(parts, sentinel: int) -> np.ndarray:
    """Stack per-cloud (global idx, counts) blocks into one ``(sum Q, max count)`` array padded with ``sentinel``."""
    width = max((int(c.max()) if c.size else 0) for _, c in parts)
    blocks = []
    for idx, _ in parts:
        if idx.shape[1] >= width:
            blocks.append(idx[:, :width])
        else:
            block = np.full((idx.shape[0], width), sentinel, dtype=np.int64)
            block[:, : idx.shape[1]] = idx
            blocks.append(block)
    return np.concatenate(blocks) if len(blocks) > 1 else np.ascontiguousarray(blocks[0])


def radius_neighbors(
    queries,
    supports,
    query_lengths,
    support_lengths,
    radius: float,
    limit: int,
    *,
    backend: str = "auto",
) -> np.ndarray:
    """Stacked radius neighbours (the official ``radius_search`` layout).

    ``queries`` / ``supports`` stack B clouds (ref then src for a pair) with sizes ``query_lengths`` /
    ``support_lengths``; each cloud's queries are searched among the same cloud's supports only. Returns an
    ``(M, W)`` int64 array of GLOBAL indices into ``supports``: support ``j`` is kept for query ``q`` iff
    ``((dx*dx + dy*dy) + dz*dz) < r*r`` in float32 (``r`` cast to float32; strict), sorted by that value (exact ties
    by increasing index), padded with ``len(supports)``; ``W = min(limit, max neighbour count over the batch)``
    (``limit <= 0``: no truncation), truncation keeps the nearest.
    """
    q = _as_points(queries, "queries", allow_empty=True)
    s = _as_points(supports, "supports", allow_empty=True)
    q_len = _as_lengths(query_lengths, q.shape[0], "query_lengths")
    s_len = _as_lengths(support_lengths, s.shape[0], "support_lengths")
    if len(q_len) != len(s_len):
        raise ValueError(f"query_lengths has {len(q_len)} clouds but support_lengths has {len(s_len)}")
    r = _positive_float(radius, "radius")
    lim = _as_int(limit, "limit")
    backend = _resolve_backend(backend)
    q_off = np.concatenate([[0], np.cumsum(q_len)])
    s_off = np.concatenate([[0], np.cumsum(s_len)])
    sentinel = s.shape[0]
    parts = []
    for b in range(len(q_len)):
        searcher = _Searcher(s[s_off[b] : s_off[b + 1]], backend)
        parts.append(_search_cloud(searcher, q[q_off[b] : q_off[b + 1]], r, lim, int(s_off[b]), sentinel))
    return _stack(parts, sentinel)
