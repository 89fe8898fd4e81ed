"""Benchmark files (gt.log, gt.info, gt_overlap.log) and the quantities in them, on the real redkitchen files."""

from __future__ import annotations

import numpy as np
import pytest

from coff.data.benchmark import (
    BenchmarkFileError,
    LogEntry,
    information_matrix,
    overlap_ratio,
    read_gt_info,
    read_gt_log,
    read_overlap_log,
    write_gt_info,
    write_gt_log,
    write_overlap_log,
)


@pytest.fixture(scope="module")
def redkitchen(shared_path):
    return shared_path("data", "redkitchen_fragments")


def test_gt_log_round_trips_byte_for_byte(redkitchen, tmp_path):
    source = redkitchen / "benchmarks" / "3DMatch" / "gt.log"
    entries = read_gt_log(source)
    assert len(entries) == 122 and (entries[0].i, entries[0].j, entries[0].n) == (0, 1, 60)
    write_gt_log(tmp_path / "gt.log", entries)
    assert (tmp_path / "gt.log").read_text() == source.read_text()


def test_info_and_overlap_round_trip(redkitchen, tmp_path):
    info = read_gt_info(redkitchen / "benchmarks" / "3DLoMatch" / "gt.info")
    write_gt_info(tmp_path / "gt.info", info)
    again = read_gt_info(tmp_path / "gt.info")
    assert [(e.i, e.j) for e in again] == [(e.i, e.j) for e in info]
    assert all(np.allclose(a.matrix, b.matrix, rtol=1e-8) for a, b in zip(again, info))
    overlaps = read_overlap_log(redkitchen / "benchmarks" / "3DMatch" / "gt_overlap.log")
    write_overlap_log(tmp_path / "o.log", overlaps)
    assert read_overlap_log(tmp_path / "o.log") == overlaps


def test_overlap_and_information_match_the_official_files(redkitchen):
    log = read_gt_log(redkitchen / "benchmarks" / "3DMatch" / "gt.log")[:4]
    info = read_gt_info(redkitchen / "benchmarks" / "3DMatch" / "gt.info")[:4]
    overlaps = read_overlap_log(redkitchen / "benchmarks" / "3DMatch" / "gt_overlap.log")
    for entry, official in zip(log, info):
        ref = np.load(redkitchen / "fragments" / f"cloud_bin_{entry.i}.npz")["xyz"]
        src = np.load(redkitchen / "fragments" / f"cloud_bin_{entry.j}.npz")["xyz"]
        # the official values were computed on the full-resolution fragments: close, not equal
        assert abs(overlap_ratio(ref, src, entry.matrix) - overlaps[(entry.i, entry.j)]) < 0.02
        ours = information_matrix(ref, src, entry.matrix)
        assert ours[0, 0] == official.matrix[0, 0] == 5000
        assert np.allclose(ours, ours.T) and np.allclose(ours[:3, :3], 5000 * np.eye(3))
        normalised = official.matrix / official.matrix[0, 0]
        assert np.abs(ours / ours[0, 0] - normalised).max() < 0.2 * np.abs(normalised).max()


def test_malformed_files_name_the_line(tmp_path):
    bad = tmp_path / "gt.log"
    bad.write_text("0 1\n" + "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(BenchmarkFileError, match=r"gt.log:1: expected a header 'i j n'"):
        read_gt_log(bad)
    bad.write_text("0 1 60\n1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(BenchmarkFileError, match="not a multiple of 5"):
        read_gt_log(bad)
    bad.write_text("0 1 60\n1 0 0 0\n0 1 x 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(BenchmarkFileError, match="are not numeric"):
        read_gt_log(bad)
    (tmp_path / "o.log").write_text("0,1\n")
    with pytest.raises(BenchmarkFileError, match=r"o.log:1: expected 'i,j,overlap'"):
        read_overlap_log(tmp_path / "o.log")
    with pytest.raises(BenchmarkFileError, match="not found"):
        read_gt_info(tmp_path / "absent.info")
    with pytest.raises(ValueError, match="expected a 4x4 matrix"):
        write_gt_log(tmp_path / "w.log", [LogEntry(0, 1, 2, np.eye(3))])
