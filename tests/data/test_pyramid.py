"""Tests for coff.data.pyramid: grid subsampling, radius search, the stacked pyramid and limit calibration.

Parity tests compare against every fixture folder in ``FIXTURE_FOLDERS`` that has the official layout
(``pyramid.npz`` with ``points_i`` / ``lengths_i`` / index arrays / ``dbg_grid_key_i`` / ``dbg_grid_count_i`` and a
``config.json`` with a ``pipeline`` section); the counts quoted in comments are from the fixtures' READMEs and are
documentation only.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from coff.containers import PointPyramid
from coff.data import (
    build_pyramid,
    calibrate_neighbor_limits,
    grid_subsample,
    neighbor_histogram_size,
    radius_neighbors,
)

FIXTURE_FOLDERS = ["geotransformer_3dmatch", "coff_3dmatch"]

try:
    import open3d.core  # noqa: F401

    BACKENDS = ["open3d", "scipy"]
except Exception:  # pragma: no cover
    BACKENDS = ["scipy"]


# ------------------------------------------------------------------------------------------------------------
# reference helpers (independent of the implementation under test)
# ------------------------------------------------------------------------------------------------------------
def f32_sq_dist(q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """((dx*dx + dy*dy) + dz*dz) in float32, broadcasting q against s."""
    d = (s - q).astype(np.float32)
    return (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2]


def brute_force_neighbors(queries, supports, q_len, s_len, radius, limit):
    """The specified layout computed by brute force (float32 rule, (distance, index) order)."""
    r2 = np.float32(radius) * np.float32(radius)
    rows, counts = [], []
    qo, so = np.cumsum([0] + list(q_len)), np.cumsum([0] + list(s_len))
    for b in range(len(q_len)):
        q, s = queries[qo[b] : qo[b + 1]], supports[so[b] : so[b + 1]]
        d2 = f32_sq_dist(q[:, None, :], s[None, :, :])
        for i in range(q.shape[0]):
            (cand,) = np.nonzero(d2[i] < r2)
            cand = cand[np.lexsort((cand, d2[i, cand]))]
            if limit > 0:
                cand = cand[:limit]
            rows.append(cand + so[b])
            counts.append(cand.size)
    width = max(counts) if counts else 0
    out = np.full((len(rows), width), supports.shape[0], dtype=np.int64)
    for i, r in enumerate(rows):
        out[i, : r.size] = r
    return out


def full_neighbor_lists(q_pts, s_pts, q_len, s_len, radius):
    """Every float32-strict neighbour of every query, sorted by (distance, index): (ptr, idx, d2) in CSR form."""
    r2 = np.float32(radius) * np.float32(radius)
    qo, so = np.cumsum([0] + list(q_len)), np.cumsum([0] + list(s_len))
    all_rows, all_idx = [], []
    for b in range(len(q_len)):
        q, s = q_pts[qo[b] : qo[b + 1]], s_pts[so[b] : so[b + 1]]
        lists = cKDTree(s).query_ball_point(q, float(np.float32(radius)) * (1 + 1e-5), workers=-1)
        lens = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
        flat = np.fromiter((j for x in lists for j in x), dtype=np.int64, count=int(lens.sum()))
        all_rows.append(np.repeat(np.arange(q.shape[0]) + qo[b], lens))
        all_idx.append(flat + so[b])
    rows, idx = np.concatenate(all_rows), np.concatenate(all_idx)
    d2 = f32_sq_dist(q_pts[rows], s_pts[idx])
    keep = d2 < r2
    rows, idx, d2 = rows[keep], idx[keep], d2[keep]
    order = np.lexsort((idx, d2, rows))
    rows, idx, d2 = rows[order], idx[order], d2[order]
    ptr = np.searchsorted(rows, np.arange(q_pts.shape[0] + 1))
    return ptr, idx, d2


def entry_sq_dist(q_pts, s_pts, arr):
    """float32 squared distance of every entry of an index array (inf for the padding index)."""
    sentinel = s_pts.shape[0]
    valid = arr < sentinel
    d2 = f32_sq_dist(q_pts[:, None, :], s_pts[np.where(valid, arr, 0)])
    return np.where(valid, d2, np.float32(np.inf))


# ------------------------------------------------------------------------------------------------------------
# parity with the official pipeline
# ------------------------------------------------------------------------------------------------------------
def _load_fixture(folder):
    with np.load(folder / "pyramid.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    cfg = json.loads((folder / "config.json").read_text())
    pipe = cfg["pipeline"]
    voxel = float(pipe["init_voxel_size"])
    base_radius = cfg.get("backbone", {}).get("base_radius") or pipe["search_radius_per_level"][0] / voxel
    return arrays, dict(
        num_stages=int(pipe["num_stages"]),
        voxel_size=voxel,
        base_radius=float(base_radius),
        neighbor_limits=[int(n) for n in pipe["neighbor_limits"]],
    )


@pytest.fixture(scope="module", params=FIXTURE_FOLDERS)
def parity_case(request, shared_path):
    folder = shared_path("fixtures", request.param)
    if not (folder / "pyramid.npz").exists():
        pytest.skip(f"{folder} has no pyramid.npz")
    fx, params = _load_fixture(folder)
    n_ref = int(fx["lengths_0"][0])
    ours = build_pyramid(fx["points_0"][:n_ref], fx["points_0"][n_ref:], **params)
    return request.param, fx, params, ours


def _level_permutations(fx, ours, params):
    """Per level: ``o2u`` (official row -> our row) and whether our points equal the official ones bit for bit."""
    levels = []
    for i in range(ours.num_levels):
        lengths = ours.lengths[i].numpy()
        assert np.array_equal(lengths, fx[f"lengths_{i}"]), f"level {i}: lengths {lengths} vs {fx[f'lengths_{i}']}"
        pts = ours.points[i].numpy()
        if i == 0:
            assert np.array_equal(pts, fx["points_0"])
            levels.append((np.arange(pts.shape[0]), True, 0.0))
            continue
        prev, prev_len = ours.points[i - 1].numpy(), ours.lengths[i - 1].numpy()
        voxel = params["voxel_size"] * 2**i
        o2u, off_u, off_p = [], 0, 0
        for c in range(2):
            cloud = prev[off_p : off_p + prev_len[c]]
            sub, keys, counts = grid_subsample(cloud, voxel, return_keys=True)
            assert np.array_equal(sub, pts[off_u : off_u + lengths[c]]), "pyramid level differs from grid_subsample"
            assert np.all(np.diff(keys.astype(np.float64)) > 0), "our output order must be increasing key"
            fkeys = fx[f"dbg_grid_key_{i}"][off_u : off_u + lengths[c]].astype(np.uint64)
            fcounts = fx[f"dbg_grid_count_{i}"][off_u : off_u + lengths[c]]
            pos = np.searchsorted(keys, fkeys)
            assert np.array_equal(np.sort(fkeys), keys), f"level {i} cloud {c}: voxel keys differ"
            assert np.array_equal(counts[pos], fcounts), f"level {i} cloud {c}: voxel populations differ"
            o2u.append(pos + off_u)
            off_u += lengths[c]
            off_p += prev_len[c]
        o2u = np.concatenate(o2u)
        err = float(np.abs(pts[o2u] - fx[f"points_{i}"]).max())
        levels.append((o2u, err == 0.0, err))
    return levels


def test_parity_points_and_voxels(parity_case):
    name, fx, params, ours = parity_case
    levels = _level_permutations(fx, ours, params)
    # L1 is built from the unchanged input in the official order, so the barycentres must be bit-exact.
    assert levels[1][1], f"{name}: level 1 points not bit-exact (max error {levels[1][2]})"
    for i, (_, exact, err) in enumerate(levels):
        # Levels >= 2 sum the previous level in OUR (sorted) order, not unordered_map order: a float32 sum of the same
        # values in another order, so a few ulp at most (here ~5e-7 m, i.e. 1 ulp at 1-2 m coordinates).
        assert err <= 2e-6, f"{name}: level {i} max coordinate error {err}"
        print(f"{name} level {i}: bit-exact={exact} max_abs_err={err:.3g}")


def test_barycentre_rule_bit_exact_given_official_order(parity_case):
    """grid_subsample of the official level i-1 (official order) reproduces official level i bit for bit."""
    name, fx, params, _ = parity_case
    for i in range(1, params["num_stages"]):
        prev, prev_len = fx[f"points_{i - 1}"], fx[f"lengths_{i - 1}"]
        cur_len = fx[f"lengths_{i}"]
        off_p = off_c = 0
        for c in range(2):
            sub, keys, counts = grid_subsample(prev[off_p : off_p + prev_len[c]], params["voxel_size"] * 2**i,
                                               return_keys=True)
            fkeys = fx[f"dbg_grid_key_{i}"][off_c : off_c + cur_len[c]].astype(np.uint64)
            pos = np.searchsorted(keys, fkeys)
            assert np.array_equal(keys[pos], fkeys)
            assert np.array_equal(counts[pos], fx[f"dbg_grid_count_{i}"][off_c : off_c + cur_len[c]])
            assert np.array_equal(sub[pos], fx[f"points_{i}"][off_c : off_c + cur_len[c]]), f"{name} level {i}"
            off_p += prev_len[c]
            off_c += cur_len[c]


def _index_arrays(params):
    n = params["num_stages"]
    limits, r0 = params["neighbor_limits"], params["base_radius"] * params["voxel_size"]
    for i in range(n):
        yield f"neighbors_{i}", i, i, r0 * 2**i, limits[i]
    for i in range(n - 1):
        yield f"subsampling_{i}", i + 1, i, r0 * 2**i, limits[i]
        yield f"upsampling_{i}", i, i + 1, r0 * 2 ** (i + 1), limits[i + 1]


def test_parity_index_arrays(parity_case):
    name, fx, params, ours = parity_case
    levels = _level_permutations(fx, ours, params)
    ours_arrays = ours.to_arrays()
    for key, qi, si, radius, limit in _index_arrays(params):
        q_pts, s_pts = fx[f"points_{qi}"], fx[f"points_{si}"]
        sentinel = s_pts.shape[0]
        official = fx[key]
        o2u_q, o2u_s = levels[qi][0], levels[si][0]
        u2o_s = np.empty(sentinel + 1, dtype=np.int64)
        u2o_s[o2u_s] = np.arange(sentinel)
        u2o_s[sentinel] = sentinel
        mine = u2o_s[ours_arrays[key][o2u_q]]  # our rows and indices in the official numbering
        assert mine.shape == official.shape, f"{name} {key}: shape {mine.shape} vs {official.shape}"
        assert mine.dtype == np.int64
        width = official.shape[1]

        ptr, _, full_d2 = full_neighbor_lists(q_pts, s_pts, fx[f"lengths_{qi}"], fx[f"lengths_{si}"], radius)
        full = np.diff(ptr)
        if f"{key}_full_count" in fx:  # our float32-strict reference rule reproduces the official untruncated counts
            assert np.array_equal(full, fx[f"{key}_full_count"]), f"{name} {key}: reference full counts differ"
        expected_counts = np.minimum(full, limit) if limit > 0 else full
        assert np.array_equal((official < sentinel).sum(1), expected_counts)

        exact = levels[qi][1] and levels[si][1]
        # a row's kept set may legitimately differ only if equal (exact levels) / nearly equal (levels whose points
        # differ in the last bit) distances straddle the cut, or sit at the radius
        tol = 0.0 if exact else 1e-5
        def nth(pos):  # full_d2 at positions (only read where they exist)
            return full_d2[np.clip(pos, 0, max(full_d2.size - 1, 0))] if full_d2.size else np.zeros(len(pos), np.float32)

        start = ptr[:-1]
        trunc = full > width
        tie_at_cut = trunc & (nth(start + width) <= nth(start + width - 1) * (1 + tol))
        tie_col0 = (full >= 2) & (nth(start + 1) <= nth(start) * (1 + tol))
        near_radius = np.zeros_like(trunc)
        if not exact:  # points differ in the last bit: a support within 1e-5 of the radius may fall either way
            r2 = np.float32(radius) ** 2
            ptr2, _, d2_wide = full_neighbor_lists(q_pts, s_pts, fx[f"lengths_{qi}"], fx[f"lengths_{si}"],
                                                   radius * (1 + 1e-4))
            rows_wide = np.repeat(np.arange(len(full)), np.diff(ptr2))
            near = np.abs(d2_wide - r2) <= r2 * 1e-5
            near_radius = np.bincount(rows_wide[near], minlength=len(full)) > 0

        ours_counts = (mine < sentinel).sum(1)
        assert not np.any((ours_counts != expected_counts) & ~near_radius), f"{name} {key}: neighbour counts differ"
        d_mine, d_off = entry_sq_dist(q_pts, s_pts, mine), entry_sq_dist(q_pts, s_pts, official)
        if exact:  # same (distance) sequence in every row - tied entries may be swapped, distances never differ
            assert np.array_equal(d_mine, d_off), f"{name} {key}: float32 distance sequences differ"
        else:
            rows = ~np.all(np.isclose(d_mine, d_off, rtol=1e-5, atol=0) | (d_mine == d_off), axis=1)
            assert not np.any(rows & ~near_radius), f"{name} {key}: distance sequences differ beyond ties"

        check_set = key.startswith(("neighbors", "subsampling"))
        set_diff = np.any(np.sort(mine, axis=1) != np.sort(official, axis=1), axis=1)
        col0_diff = mine[:, 0] != official[:, 0] if width else np.zeros(len(mine), bool)
        if check_set:
            unexplained = set_diff & ~tie_at_cut & ~near_radius
            assert not unexplained.any(), (
                f"{name} {key}: {int(unexplained.sum())} rows keep a different neighbour set without a tie at the cut "
                f"(first rows {np.flatnonzero(unexplained)[:5]})"
            )
        unexplained0 = col0_diff & ~tie_col0 & ~near_radius
        if key.startswith("upsampling"):  # only column 0 is used (nearest upsampling)
            assert not unexplained0.any(), f"{name} {key}: column 0 differs without a tie in rows {np.flatnonzero(unexplained0)[:5]}"
        print(
            f"{name} {key}: rows={len(mine)} bit-exact-points={exact} tie-at-cut rows={int(tie_at_cut.sum())} "
            f"set-differs={int(set_diff.sum())} col0-tie rows={int(tie_col0.sum())} col0-differs={int(col0_diff.sum())}"
        )


@pytest.mark.skipif(len(BACKENDS) < 2, reason="needs open3d")
def test_backends_agree_on_fixture(shared_path):
    """open3d and scipy searches give the same pyramid bit for bit (the float32 rule is applied here, not by them)."""
    fx, params = _load_fixture(shared_path("fixtures", FIXTURE_FOLDERS[0]))
    n_ref = int(fx["lengths_0"][0])
    a, b = [build_pyramid(fx["points_0"][:n_ref], fx["points_0"][n_ref:], backend=be, **params).to_arrays()
            for be in ("open3d", "scipy")]
    for k, v in a.items():
        assert np.array_equal(v, b[k]), k


# ------------------------------------------------------------------------------------------------------------
# grid subsampling
# ------------------------------------------------------------------------------------------------------------
def test_grid_subsample_one_point_per_voxel_is_identity_as_a_set():
    rng = np.random.default_rng(0)
    v = 0.1
    cells = rng.choice(20 * 20 * 20, size=300, replace=False)
    ijk = np.stack(np.unravel_index(cells, (20, 20, 20)), axis=1)
    pts = ((ijk + rng.uniform(0.2, 0.8, size=ijk.shape)) * v).astype(np.float32)
    out, keys, counts = grid_subsample(pts, v, return_keys=True)
    assert out.dtype == np.float32 and out.shape == pts.shape
    assert np.all(counts == 1)
    assert np.array_equal(np.unique(out, axis=0), np.unique(pts, axis=0))  # bit-exact (x * 1.0f)
    assert np.all(np.diff(keys.astype(np.float64)) > 0)  # deterministic order: increasing key


def test_grid_subsample_barycentre_of_known_points():
    v = 0.1
    a = np.array([[0.01, 0.02, 0.03], [0.07, 0.02, 0.011], [0.03, 0.05, 0.08]], dtype=np.float32)
    lone = np.array([[0.55, 0.35, 0.15]], dtype=np.float32)
    pts = np.concatenate([a[:1], lone, a[1:]])
    out, keys, counts = grid_subsample(pts, v, return_keys=True)
    assert out.shape == (2, 3) and sorted(counts.tolist()) == [1, 3]
    expected = ((a[0] + a[1]) + a[2]) * np.float32(1.0 / 3.0)  # float32 running sum in input order, times f32(1/3)
    got = out[counts == 3][0]
    assert np.array_equal(got, expected)
    assert np.allclose(got, a.mean(axis=0), atol=1e-7)
    assert np.array_equal(out[counts == 1][0], lone[0])
    # keys: origin = floor(min * 10) / 10 = (0, 0, 0); lone point in cell (5, 3, 1) with nX = 6, nY = 4
    assert sorted(keys.tolist()) == [0, 5 + 6 * 3 + 6 * 4 * 1]


def test_grid_subsample_origin_rounding_quirk():
    """min z = 0.65 with v = 0.05: origin rounds to 0.65000004, the min point gets voxel index -1 and, as in the
    official C++ (size_t wrap-around), a voxel of its own (this happens in the 3DMatch fixture's src level 1)."""
    pts = np.array([[0.0, 0.0, 0.65], [0.0, 0.0, 0.66]], dtype=np.float32)
    out, keys, counts = grid_subsample(pts, 0.05, return_keys=True)
    assert out.shape == (2, 3) and counts.tolist() == [1, 1]
    assert keys.dtype == np.uint64 and int(keys.max()) > 2**63  # the wrapped key of index -1


def test_grid_subsample_input_checks():
    with pytest.raises(ValueError, match="NaN"):
        grid_subsample(np.array([[0, 0, np.nan]], dtype=np.float32), 0.1)
    with pytest.raises(ValueError, match="empty"):
        grid_subsample(np.zeros((0, 3), np.float32), 0.1)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        grid_subsample(np.zeros((4, 2), np.float32), 0.1)
    with pytest.raises(ValueError, match="voxel_size"):
        grid_subsample(np.zeros((4, 3), np.float32), 0.0)
    out = grid_subsample(np.zeros((4, 3), np.float64), 0.1)  # dtype coerced to float32
    assert out.dtype == np.float32 and out.shape == (1, 3)


# ------------------------------------------------------------------------------------------------------------
# radius search
# ------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("radius", [0.0625, 0.1])
def test_radius_is_strict_in_float32(backend, radius):
    r = np.float32(radius)
    below = np.nextafter(r, np.float32(0))
    sup = np.array([[r, 0, 0], [0, below, 0], [0, 0, 3 * r], [0, 0, -r]], dtype=np.float32)
    q = np.zeros((1, 3), dtype=np.float32)
    out = radius_neighbors(q, sup, [1], [4], radius, 0, backend=backend)
    assert out.tolist() == [[1]]  # at exactly r (in float32) excluded, just inside included


@pytest.mark.parametrize("backend", BACKENDS)
def test_radius_neighbors_matches_brute_force_with_ties(backend):
    """Lattice points (many exact distance ties): sorted by (float32 distance, index), nearest kept, padding,
    global indices, per-cloud search - all equal to a brute-force reference."""
    rng = np.random.default_rng(1)
    lattice = np.stack(np.meshgrid(*[np.arange(8)] * 3, indexing="ij"), -1).reshape(-1, 3) * 0.01
    ref = lattice[rng.choice(len(lattice), 300, replace=False)].astype(np.float32)
    src = (lattice[rng.choice(len(lattice), 230, replace=False)] + 0.003).astype(np.float32)  # overlaps ref in space
    src = np.concatenate([src, src[:20]])  # duplicates: ties at distance 0
    sup = np.concatenate([ref, src])
    qry = np.concatenate([ref[::3], src[::2]])
    ql, sl = [len(ref[::3]), len(src[::2])], [300, 250]
    for radius, limit in [(0.025, 10), (0.025, 0), (0.031, 5), (0.5, 7), (0.005, 40)]:
        got = radius_neighbors(qry, sup, ql, sl, radius, limit, backend=backend)
        want = brute_force_neighbors(qry, sup, ql, sl, radius, limit)
        assert got.dtype == np.int64
        assert np.array_equal(got, want), (radius, limit)
        # src rows only reference src supports (global indices >= n_ref), padding is len(supports)
        src_rows = got[ql[0]:]
        assert np.all((src_rows >= 300) & (src_rows <= 550))
        assert np.all(got[: ql[0]][got[: ql[0]] != 550] < 300)


@pytest.mark.parametrize("backend", BACKENDS)
def test_radius_neighbors_width_padding_and_order(backend):
    rng = np.random.default_rng(2)
    ref = rng.uniform(0, 1, (400, 3)).astype(np.float32)
    src = rng.uniform(0, 1, (300, 3)).astype(np.float32)
    sup, ql = np.concatenate([ref, src]), [400, 300]
    radius = 0.15
    full = radius_neighbors(sup, sup, ql, ql, radius, 0, backend=backend)
    counts = (full < 700).sum(1)
    assert full.shape[1] == counts.max()  # no truncation: width = max count over the stacked batch
    assert np.all(full[:, 0] == np.arange(700))  # distinct points: self first (distance 0)
    big = radius_neighbors(sup, sup, ql, ql, radius, 10 * counts.max(), backend=backend)
    assert np.array_equal(big, full)  # limit above the max count: width = max count, not the limit
    limit = int(np.median(counts))
    cut = radius_neighbors(sup, sup, ql, ql, radius, limit, backend=backend)
    assert cut.shape == (700, limit)
    assert np.array_equal(cut, full[:, :limit])  # truncation keeps the nearest
    assert np.array_equal((cut < 700).sum(1), np.minimum(counts, limit))
    d2 = entry_sq_dist(sup, sup, full)
    assert np.all(d2[:, 1:] >= d2[:, :-1])  # sorted by increasing distance (padding = inf at the end)
    assert np.all(d2[full < 700] < np.float32(radius) ** 2)


def test_radius_neighbors_input_checks():
    pts = np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError, match="sums to"):
        radius_neighbors(pts, pts, [1, 1], [2, 1], 0.1, 5)
    with pytest.raises(ValueError, match="clouds"):
        radius_neighbors(pts, pts, [3], [2, 1], 0.1, 5)
    with pytest.raises(ValueError, match="radius"):
        radius_neighbors(pts, pts, [3], [3], -1.0, 5)
    with pytest.raises(ValueError, match="NaN"):
        radius_neighbors(np.full((1, 3), np.inf, np.float32), pts, [1], [3], 0.1, 5)
    with pytest.raises(ValueError, match="backend"):
        radius_neighbors(pts, pts, [3], [3], 0.1, 5, backend="faiss")
    # an empty support cloud gives rows of padding only
    out = radius_neighbors(pts, pts, [1, 2], [3, 0], 1.0, 5)
    assert out.tolist() == [[0, 1, 2], [3, 3, 3], [3, 3, 3]]


# ------------------------------------------------------------------------------------------------------------
# pyramid
# ------------------------------------------------------------------------------------------------------------
def _synthetic_pair(seed=3):
    rng = np.random.default_rng(seed)
    ref = (np.round(rng.uniform(-0.5, 0.5, (3000, 3)) / 0.006) * 0.006).astype(np.float64)  # 6 mm lattice: ties
    ref = np.unique(ref, axis=0)
    rng.shuffle(ref)
    src = rng.uniform(0.0, 0.8, (2000, 3)).astype(np.float32)
    return ref, src


def test_build_pyramid_structure_and_consistency():
    ref, src = _synthetic_pair()
    limits = [20, 15, 12, 10]
    pyr = build_pyramid(ref, src, num_stages=4, voxel_size=0.025, base_radius=2.5, neighbor_limits=limits)
    assert isinstance(pyr, PointPyramid) and pyr.num_levels == 4
    assert pyr.points[0].dtype == torch.float32 and pyr.lengths[0].dtype == torch.int64
    assert torch.equal(pyr.points[0], torch.from_numpy(np.concatenate([ref, src]).astype(np.float32)))
    for i in range(1, 4):  # level i = grid_subsample(level i-1, v0 * 2**i), per cloud
        prev_r, prev_s = pyr.ref_points(i - 1).numpy(), pyr.src_points(i - 1).numpy()
        want = np.concatenate([grid_subsample(prev_r, 0.025 * 2**i), grid_subsample(prev_s, 0.025 * 2**i)])
        assert np.array_equal(pyr.points[i].numpy(), want)
        assert pyr.lengths[i].tolist() == [len(grid_subsample(prev_r, 0.025 * 2**i)), len(grid_subsample(prev_s, 0.025 * 2**i))]
    # the batched searches inside build_pyramid equal the public radius_neighbors
    r0 = 2.5 * 0.025
    pts, lens = [p.numpy() for p in pyr.points], [l.numpy() for l in pyr.lengths]
    for i in range(4):
        nb = pyr.neighbors[i]
        assert nb.dtype == torch.int64
        assert np.array_equal(nb.numpy(), radius_neighbors(pts[i], pts[i], lens[i], lens[i], r0 * 2**i, limits[i]))
        assert torch.equal(nb[:, 0], torch.arange(nb.shape[0]))  # distinct points: self first
    for i in range(3):
        sub = radius_neighbors(pts[i + 1], pts[i], lens[i + 1], lens[i], r0 * 2**i, limits[i])
        up = radius_neighbors(pts[i], pts[i + 1], lens[i], lens[i + 1], r0 * 2 ** (i + 1), limits[i + 1])
        assert np.array_equal(pyr.subsampling[i].numpy(), sub)
        assert np.array_equal(pyr.upsampling[i].numpy(), up)
    for i in range(4):  # width = min(limit, max untruncated count over the stacked batch)
        untruncated = radius_neighbors(pts[i], pts[i], lens[i], lens[i], r0 * 2**i, 0)
        assert pyr.neighbors[i].shape[1] == min(limits[i], untruncated.shape[1])
    assert pyr.neighbors[3].shape[1] == 10  # (this pair is dense enough at the coarse levels to hit the limit)


def test_build_pyramid_dtype_coercion_and_torch_input():
    ref, src = _synthetic_pair()
    a = build_pyramid(ref, src, num_stages=3, neighbor_limits=[10, 10, 10])
    b = build_pyramid(torch.from_numpy(ref.astype(np.float32)), src.astype(np.float64), num_stages=3,
                      neighbor_limits=(10, 10, 10))
    for k, v in a.to_arrays().items():
        assert np.array_equal(v, b.to_arrays()[k]), k


def test_build_pyramid_input_errors():
    ref, src = _synthetic_pair()
    with pytest.raises(ValueError, match="src"):
        build_pyramid(ref, np.zeros((0, 3)))
    with pytest.raises(ValueError, match="ref"):
        build_pyramid(np.zeros((0, 3)), src)
    bad = ref.copy()
    bad[5, 1] = np.nan
    with pytest.raises(ValueError, match=r"ref.*NaN"):
        build_pyramid(bad, src)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        build_pyramid(ref[:, :2], src)
    with pytest.raises(ValueError, match="neighbor_limits"):
        build_pyramid(ref, src, neighbor_limits=[38, 36, 36])
    with pytest.raises(ValueError, match="num_stages"):
        build_pyramid(ref, src, num_stages=0, neighbor_limits=[])
    with pytest.raises(ValueError, match="voxel_size"):
        build_pyramid(ref, src, voxel_size=-1)


def test_build_pyramid_single_point_clouds():
    pyr = build_pyramid([[0, 0, 0]], [[1, 1, 1]], num_stages=2, neighbor_limits=[5, 5])
    assert pyr.lengths[1].tolist() == [1, 1]
    assert pyr.neighbors[0].tolist() == [[0], [1]]
    assert pyr.subsampling[0].tolist() == [[0], [1]]
    assert pyr.upsampling[0].tolist() == [[0], [1]]


# ------------------------------------------------------------------------------------------------------------
# calibration
# ------------------------------------------------------------------------------------------------------------
def test_histogram_size_3dmatch():
    assert neighbor_histogram_size(0.025, 2.5) == 180  # ceil(4/3 pi 3.5^3) = ceil(179.59)
    assert neighbor_histogram_size(0.03, 2.5) == 180
    assert neighbor_histogram_size(0.1, 0.5) == 15  # ceil(4/3 pi 1.5^3) = ceil(14.14)


def _isolated(n, offset=0.0):
    return np.stack([np.arange(n) * 10.0 + offset, np.zeros(n), np.zeros(n)], 1).astype(np.float32)


def _singletons_and_pairs(offset=0.0):
    """3 isolated points + 2 isolated pairs 1 cm apart: neighbour counts 1,1,1,2,2,2,2 at radius 6.25 cm."""
    pairs = np.concatenate([_isolated(2, 100.0), _isolated(2, 100.0) + [0.0, 0.01, 0.0]])
    return np.concatenate([_isolated(3), pairs]).astype(np.float32) + np.float32(offset)


def test_calibrate_isolated_points_gives_one():
    pairs = [(_isolated(5), _isolated(4, 3.0))]
    limits = calibrate_neighbor_limits(pairs, num_stages=4, voxel_size=0.025, base_radius=2.5, sample_threshold=0)
    assert limits == [1, 1, 1, 1]  # every row has exactly one neighbour (itself) at every level


def test_calibrate_by_hand():
    pair = (_singletons_and_pairs(), _singletons_and_pairs(1.0))
    # histogram (14 rows): bin1 = 6, bin2 = 8; cumulative 0, 6, 14, ...
    assert calibrate_neighbor_limits([pair], num_stages=1, voxel_size=0.025, base_radius=2.5) == [2]  # < 11.2
    assert calibrate_neighbor_limits([pair], num_stages=1, voxel_size=0.025, base_radius=2.5, keep_ratio=0.4) == [1]


def test_calibrate_cut_is_strict():
    """nl = number of bins whose cumulative count is strictly below keep_ratio * total."""
    pairs = np.concatenate([_isolated(2, 100.0), _isolated(2, 100.0) + [0.0, 0.01, 0.0]]).astype(np.float32)
    pair = (_isolated(4), pairs)  # counts: 1,1,1,1 (ref) and 2,2,2,2 (src): cumulative 0, 4, 8
    assert calibrate_neighbor_limits([pair], num_stages=1, voxel_size=0.025, base_radius=2.5, keep_ratio=0.5) == [1]
    assert calibrate_neighbor_limits([pair], num_stages=1, voxel_size=0.025, base_radius=2.5, keep_ratio=0.51) == [2]


def test_calibrate_stops_after_threshold():
    consumed = []

    def gen():
        for i in range(10):
            consumed.append(i)
            yield {"ref_points": _singletons_and_pairs(), "src_points": _singletons_and_pairs(1.0)}

    limits = calibrate_neighbor_limits(gen(), num_stages=1, voxel_size=0.025, base_radius=2.5, sample_threshold=20)
    assert consumed == [0, 1]  # 14 rows after one pair (not > 20), 28 after two -> stop
    assert limits == [2]


def test_calibrate_drops_rows_at_histogram_size():
    """As the official bincount(...)[:hist_n]: a row with exactly hist_n neighbours falls outside the histogram."""
    rng = np.random.default_rng(4)
    cluster = (rng.uniform(-0.01, 0.01, (20, 3)) + 50.0).astype(np.float32)  # 20 points within 3.5 cm of each other
    ref = np.concatenate([cluster, _isolated(5)])
    pair = (ref, _isolated(5))
    # voxel 0.1, base_radius 0.5: r = 5 cm, hist_n = 15; cluster rows have 15 (capped) neighbours -> dropped,
    # leaving 10 rows with count 1 -> limit 1 (it would be 15 if the capped rows counted)
    assert calibrate_neighbor_limits([pair], num_stages=1, voxel_size=0.1, base_radius=0.5) == [1]


def test_calibrate_errors():
    with pytest.raises(ValueError, match="at least one"):
        calibrate_neighbor_limits([], num_stages=4, voxel_size=0.025, base_radius=2.5)
    with pytest.raises(ValueError, match="keep_ratio"):
        calibrate_neighbor_limits([(_isolated(2), _isolated(2))], num_stages=1, voxel_size=0.025, base_radius=2.5,
                                  keep_ratio=0)
    with pytest.raises(ValueError, match="pair 0"):
        calibrate_neighbor_limits([_isolated(2)], num_stages=1, voxel_size=0.025, base_radius=2.5)


def test_build_pyramid_in_forked_child_after_parent_used_threads():
    """The helper thread pool is per process: a fork after a build in the parent must not deadlock."""
    import multiprocessing as mp

    ref, src = _synthetic_pair()
    ref = np.concatenate([ref] * 3) + np.repeat(np.arange(3), len(ref))[:, None] * 2.0  # >= 8192 query rows
    want = build_pyramid(ref, src, num_stages=2, neighbor_limits=[20, 20]).neighbors[0].numpy()
    ctx = mp.get_context("fork")
    with ctx.Pool(1) as pool:
        got = pool.apply_async(_child_neighbors, (ref, src)).get(timeout=60)
    assert np.array_equal(got, want)


def _child_neighbors(ref, src):
    torch.set_num_threads(2)  # keep the threaded path on in the child
    return build_pyramid(ref, src, num_stages=2, neighbor_limits=[20, 20]).neighbors[0].numpy()


def test_a_swapped_pyramid_equals_one_built_the_other_way_round(shared_path):
    demo = shared_path("data", "geotransformer_demo")
    ref, src = np.load(demo / "ref.npy"), np.load(demo / "src.npy")
    swapped = build_pyramid(ref, src).swapped()
    other = build_pyramid(src, ref)
    for name in ("points", "lengths", "neighbors", "subsampling", "upsampling"):
        for ours, theirs in zip(getattr(swapped, name), getattr(other, name)):
            assert torch.equal(ours, theirs), name
