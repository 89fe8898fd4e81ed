"""The stacked multi-level point pyramid of one ref/src pair (SPEC 3.3).

Three building blocks, all on CPU and all in float32 arithmetic where the official C++ extension uses it:

* :func:`grid_subsample` - barycentre grid subsampling (the official ``grid_subsampling`` rule, in numpy);
* :func:`radius_neighbors` - stacked, strict radius search with the official truncation/padding layout;
* :func:`build_pyramid` - the pyramid the KPConv-FPN backbone consumes, as a :class:`~coff.containers.PointPyramid`;

plus :func:`calibrate_neighbor_limits`, the official ``calibrate_neighbors_stack_mode`` procedure.

Parity with the official pipeline (checked against ``fixtures/geotransformer_3dmatch/pyramid.npz``)
------------------------------------------------------------------------------------------------------
* Grid subsampling uses the same float32 arithmetic (origin, voxel indices, uint64 keys incl. the wrap-around of a
  voxel index of -1, running float32 sum in input order, multiply by ``float32(1/count)``), so given the same input
  *order* it reproduces the official points, keys and counts bit-exactly (checked on both 3DMatch fixtures). The
  output *order* is deliberately different: voxels are emitted in increasing (uint64) key order
  (``key = iX + nX*iY + nX*nY*iZ``; i.e. z-major, then y, then x) instead of libstdc++ ``unordered_map``
  iteration order. L1 is built from the unchanged input, so it is bit-exact; but level ``i+1`` sums the points of
  level ``i`` in that level's order, so levels >= 2 can differ from the official ones by an ulp or so (the same
  floats summed in another order; 4.8e-7 m at most on the fixtures).
* Radius search is exact w.r.t. the float32 rule: support ``j`` is a neighbour of query ``q`` iff
  ``((dx*dx + dy*dy) + dz*dz) < r*r`` in float32 (``r`` cast to float32, strict), rows sorted by that float32
  value, **exact ties broken by increasing support index** (the official order of tied entries comes from the
  nanoflann traversal and is not reproduced), truncated to the nearest ``limit``. Only rows with an exact distance
  tie at the truncation cut (or in column 0) can therefore keep a different set / first column than the official.

Search library (measured on the 3DMatch demo pair, 2 vCPUs)
-----------------------------------------------------------
``open3d.core.nns.NearestNeighborSearch.hybrid_search`` (nanoflann inside, TBB-parallel, holds the GIL) is used when
Open3D is importable; ``scipy.spatial.cKDTree.query(k, distance_upper_bound, workers=-1)`` is the fallback
(``backend="scipy"``). Findings:

* Open3D hybrid search: strict ``<`` at the radius (a point at exactly ``r`` is excluded); returns the nearest
  ``max_knn`` sorted by distance (checked on all 2166 truncated level-0 ref rows against the full radius sets) and
  its float32 squared distances were bit-identical to ``((dx*dx + dy*dy) + dz*dz)``; ties come out in traversal
  order. 18977 level-0 ref queries, ``max_knn=39``: ~22-33 ms (+ ~5 ms index build).
* cKDTree ``query(k, distance_upper_bound)``: also strict ``<`` (but ``query_ball_point`` is inclusive ``<=``!);
  returns the ``k`` nearest sorted by float64 distance; ~55-60 ms for the same queries. Open3D is therefore the
  default.

Neither library is trusted for the float32 rule itself: the search runs with a radius inflated by a few ppm and
``limit + 1`` neighbours, the float32 squared distances are recomputed here and filtered/sorted, and every row whose
result could depend on points the library did not return (an exact or near tie at the cut, or a row the library
truncated before the radius) is searched again with a larger ``k`` until it is decided. The result is therefore the
same for both backends, bit for bit.

Performance: one library index per support cloud and level serves all three query sets that use it
(``neighbors[j]``, ``subsampling[j]`` and ``upsampling[j-1]`` share support, radius and limit), i.e. 8 searches per
pair; the float32 re-check is vectorised numpy, split over two threads for large query sets (when
``torch.get_num_threads() >= 2``). On the 3DMatch demo pair (2 vCPUs) ``build_pyramid`` takes ~0.21-0.25 s, about
60 % of it inside the library search.
"""

from __future__ import annotations

import math
import operator
import os
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from coff.containers import PointPyramid

__all__ = [
    "grid_subsample",
    "radius_neighbors",
    "build_pyramid",
    "calibrate_neighbor_limits",
    "neighbor_histogram_size",
]

# Relative slack between float32 squared distances and the library's (or exact) ones. The rounding error of
# ((dx*dx + dy*dy) + dz*dz) in float32 is below ~5 ulp (3e-7 relative); 1e-6 is a safe bound.
_REL_TOL = 1e-6
# The library searches a slightly larger radius, so that no float32-inside point is lost to its own arithmetic.
_RADIUS_INFLATION = 4e-6
_LOW32 = np.int64(0xFFFFFFFF)
_BACKENDS = ("auto", "open3d", "scipy")


# ----------------------------------------------------------------------------------------------------------
# input checking
# ----------------------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------------------
# grid subsampling
# ----------------------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------------------
# radius search
# ----------------------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------------------
# pyramid
# ----------------------------------------------------------------------------------------------------------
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
    truncation for that level. Level i>0 points are in increasing voxel-key order per cloud (see module docs).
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


# ----------------------------------------------------------------------------------------------------------
# neighbour-limit calibration
# ----------------------------------------------------------------------------------------------------------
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
