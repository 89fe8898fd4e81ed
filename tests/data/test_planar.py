"""Planar score (SPEC 13) on analytic cases."""

from __future__ import annotations

import numpy as np

from coff.data.planar import overlap_region, plane_inlier_ratio, planar_score


def test_a_plane_scores_one_and_a_corner_much_less():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.random((3000, 2)) * 3, np.zeros(3000)]
    assert plane_inlier_ratio(plane) == 1.0
    corner = np.concatenate([plane[:1000], plane[1000:2000][:, [2, 0, 1]], plane[2000:][:, [0, 2, 1]]])
    assert 0.3 < plane_inlier_ratio(corner) < 0.45  # one of three equal faces, plus the band near its edges
    assert plane_inlier_ratio(plane[:2]) == 0.0


def test_overlap_region_keeps_matched_ref_points_with_duplicates():
    ref = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    src = np.array([[0.01, 0, 0], [0.02, 0, 0], [5.0, 0, 0]])
    region = overlap_region(ref, src, np.eye(4), radius=0.1)
    assert np.array_equal(region, [[0, 0, 0], [0, 0, 0]])
    shift = np.eye(4)
    shift[0, 3] = 10
    assert planar_score(ref, src, shift) == 0.0  # no overlap
