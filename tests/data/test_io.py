"""Reading point clouds from every supported format, and the messages for bad input."""

from __future__ import annotations

import io

import numpy as np
import open3d as o3d
import pytest
import torch

from coff.data.io import PointCloudError, read_points, validate_points, voxel_downsample


@pytest.fixture
def cloud() -> np.ndarray:
    return np.random.default_rng(0).uniform(-1.0, 1.0, (50, 3)).astype(np.float32)


def _open3d_cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))


def _check(points: np.ndarray, expected: np.ndarray, atol: float = 0.0):
    assert points.dtype == np.float32 and points.shape == expected.shape and points.flags.c_contiguous
    np.testing.assert_allclose(points, expected, atol=atol, rtol=0)


# --- round trips -------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", [".ply", ".pcd"])
def test_open3d_formats_round_trip(tmp_path, cloud, ext):
    path = tmp_path / f"cloud{ext}"
    assert o3d.io.write_point_cloud(str(path), _open3d_cloud(cloud))
    _check(read_points(path), cloud, atol=1e-6)


def test_mesh_ply_gives_its_vertices(tmp_path):
    mesh = o3d.geometry.TriangleMesh.create_box(width=1.0, height=2.0, depth=3.0)
    path = tmp_path / "box.ply"
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    _check(read_points(path), np.asarray(mesh.vertices, dtype=np.float32))


def test_npy_takes_the_first_three_columns(tmp_path, cloud):
    path = tmp_path / "cloud.npy"
    np.save(path, np.concatenate([cloud.astype(np.float64), np.ones((50, 3))], axis=1))
    with pytest.warns(UserWarning, match="columns 4..6 are ignored"):
        _check(read_points(path), cloud, atol=1e-7)
    with pytest.warns(UserWarning):
        assert read_points(str(path)).shape == (50, 3)  # str paths too


@pytest.mark.parametrize("keys", [("xyz", "normals"), ("points", "colors")])
def test_npz_round_trip(tmp_path, cloud, keys):
    path = tmp_path / "cloud.npz"
    np.savez(path, **{keys[0]: cloud}, **{k: np.zeros((50, 3)) for k in keys[1:]})
    _check(read_points(path), cloud)


@pytest.mark.parametrize("content", ["tensor", "dict", "legacy_numpy"])
def test_pth_round_trip(tmp_path, cloud, content):
    path = tmp_path / "cloud.pth"
    if content == "tensor":
        torch.save(torch.from_numpy(cloud), path)
    elif content == "dict":
        torch.save({"points": cloud.astype(np.float64), "feats": np.ones((50, 1))}, path)
    else:  # Predator/3DMatch fragments: a legacy (non-zip) pickle of a numpy array
        torch.save(cloud.astype(np.float64), path, _use_new_zipfile_serialization=False)
    _check(read_points(path), cloud, atol=1e-7)


def test_pth_numpy_arrays_load_without_unsafe_unpickling(tmp_path, cloud, monkeypatch):
    path = tmp_path / "legacy.pth"
    torch.save(cloud.astype(np.float64), path, _use_new_zipfile_serialization=False)
    load = torch.load

    def safe_only(*args, **kwargs):
        assert kwargs.get("weights_only") is True, "numpy arrays must not need weights_only=False"
        return load(*args, **kwargs)

    monkeypatch.setattr(torch, "load", safe_only)
    _check(read_points(path), cloud, atol=1e-7)


def test_real_predator_fragment(shared_path):
    directory = shared_path("data", "predator_demo")
    points = read_points(directory / "cloud_bin_21.pth")
    assert points.shape == (25337, 3) and points.dtype == np.float32
    np.testing.assert_array_equal(points, np.load(directory / "cloud_bin_21.npy").astype(np.float32))


def test_voxel_downsample(cloud):
    dense = np.concatenate([cloud, cloud + 1e-4], axis=0)
    down = voxel_downsample(dense, 0.05)
    assert down.dtype == np.float32 and down.shape[1] == 3
    assert down.shape[0] < dense.shape[0]
    keys = np.floor((down - dense.min(0)) / 0.05)
    assert len(np.unique(keys, axis=0)) == down.shape[0]  # one point per occupied voxel


def test_validate_returns_float32_contiguous():
    points = np.asfortranarray(np.arange(30, dtype=np.int64).reshape(10, 3))
    _check(validate_points(points, "ARRAY"), points.astype(np.float32))


# --- bad input -----------------------------------------------------------------------------------


def _raises(path, *fragments):
    with pytest.raises(PointCloudError) as info:
        read_points(path)
    message = str(info.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, message
    return message


def test_missing_file(tmp_path):
    _raises(tmp_path / "nope.ply", "no such file")


def test_directory(tmp_path):
    (tmp_path / "dir.ply").mkdir()
    _raises(tmp_path / "dir.ply", "directory")


def test_unknown_extension_lists_supported(tmp_path):
    path = tmp_path / "cloud.xyz"
    path.write_text("0 0 0\n")
    _raises(path, "unsupported file type '.xyz'", ".ply", ".pcd", ".npy", ".npz", ".pth")


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".npy", ".npz", ".pth"])
def test_unreadable_file(tmp_path, ext):
    path = tmp_path / f"broken{ext}"
    path.write_bytes(b"this is not a point cloud\x00\x01\x02")
    _raises(path, "cannot read")


def test_ply_header_without_points_is_unreadable(tmp_path):
    path = tmp_path / "truncated.ply"
    path.write_text("ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\n"
                    "property float y\nproperty float z\nend_header\n")
    _raises(path, "truncated", "declares 10 points", "120 bytes", "holds 0")


@pytest.mark.parametrize("ext", [".ply", ".pcd"])
@pytest.mark.parametrize("ascii", [False, True], ids=["binary", "ascii"])
def test_truncated_file_is_unreadable(tmp_path, cloud, ext, ascii):
    """Open3D itself would return uninitialised memory for the missing rows."""
    path = tmp_path / f"cut{ext}"
    assert o3d.io.write_point_cloud(str(path), _open3d_cloud(cloud), write_ascii=ascii)
    path.write_bytes(path.read_bytes()[:-200])
    _raises(path, "truncated", "declares 50 points")


def test_empty_ply(tmp_path):
    path = tmp_path / "empty.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                    "property float z\nend_header\n")
    _raises(path, "empty (0 points)")


def test_empty_npy(tmp_path):
    path = tmp_path / "empty.npy"
    np.save(path, np.zeros((0, 3), dtype=np.float32))
    _raises(path, "empty (0 points)")


@pytest.mark.parametrize("shape", [(10,), (10, 2), (4, 5, 3)])
def test_wrong_shape(tmp_path, shape):
    path = tmp_path / "bad.npy"
    np.save(path, np.zeros(shape))
    _raises(path, "expected an (N, 3) array", str(shape))


def test_non_numeric(tmp_path):
    path = tmp_path / "strings.npy"
    np.save(path, np.array([["a", "b", "c"]]))
    _raises(path, "numeric")


def test_nan_and_inf_are_counted(tmp_path, cloud):
    cloud[3, 0] = np.nan
    cloud[7] = np.inf
    path = tmp_path / "nan.npy"
    np.save(path, cloud)
    _raises(path, "2 of 50 points", "NaN or infinite")


def test_npz_with_ambiguous_arrays(tmp_path, cloud):
    path = tmp_path / "two.npz"
    np.savez(path, a=cloud, b=cloud)
    _raises(path, "'xyz' or 'points'", "a", "b")


def test_pth_dict_without_points(tmp_path, cloud):
    path = tmp_path / "dict.pth"
    torch.save({"coords": cloud}, path)
    _raises(path, "'points' or 'xyz'", "coords")


def test_too_few_points_says_how_many_are_needed(cloud):
    with pytest.raises(PointCloudError, match=r"SRC: only 2 points; at least 3 are needed"):
        validate_points(cloud[:2], "SRC", min_points=3)


def test_millimetre_coordinates(cloud):
    millimetres = cloud * 1500.0  # a 3 m room in millimetres
    with pytest.raises(PointCloudError) as info:
        validate_points(millimetres, "scan.ply", voxel_size=0.025)
    message = str(info.value)
    assert "scan.ply" in message and "millimetres" in message and "divide them by 1000" in message
    extent = float((millimetres.max(0) - millimetres.min(0)).max())
    assert f"{extent:.1f} m across" in message
    # not checked without a voxel size, nor at a coarse one (large outdoor scenes)
    assert validate_points(millimetres, "scan.ply").shape == (50, 3)
    assert validate_points(millimetres, "scan.ply", voxel_size=0.3).shape == (50, 3)


# --- quiet inputs made explicit ------------------------------------------------------------------


@pytest.mark.parametrize("ext", [".npy", ".pth", ".npz"])
def test_extra_columns_are_dropped_with_a_warning(tmp_path, cloud, ext):
    path = tmp_path / f"cloud{ext}"
    array = np.concatenate([cloud, np.zeros((50, 4), dtype=np.float32)], axis=1)  # xyz + normals + curvature
    if ext == ".npy":
        np.save(path, array)
    elif ext == ".npz":
        np.savez(path, points=array)
    else:
        torch.save(torch.from_numpy(array), path)
    with pytest.warns(UserWarning) as record:
        _check(read_points(path), cloud)
    (warning,) = record
    message = str(warning.message)
    assert str(path) in message and "(50, 7)" in message and "first 3 columns" in message
    assert "columns 4..7 are ignored" in message


def test_three_columns_give_no_warning(tmp_path, cloud, recwarn):
    path = tmp_path / "cloud.npy"
    np.save(path, cloud)
    read_points(path)
    assert not [w for w in recwarn if issubclass(w.category, UserWarning)]


def test_cli_shows_the_extra_columns_warning_on_stderr(tmp_path, cloud):
    """pytest records warnings itself, so the command line runs in its own process."""
    import os
    import subprocess
    import sys

    six = tmp_path / "six.npy"
    np.save(six, np.concatenate([cloud, cloud], axis=1))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}
    done = subprocess.run([sys.executable, "-m", "coff.cli.main", "register", str(six), str(tmp_path / "nope.npy")],
                          capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 2, done.stderr
    assert f"warning: {six}: a (50, 6) array" in done.stderr and "columns 4..6 are ignored" in done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith(f"error: {tmp_path / 'nope.npy'}: no such file")


def test_npz_with_one_array_of_another_name_is_refused(tmp_path, cloud):
    path = tmp_path / "one.npz"
    np.savez(path, normals=cloud)
    message = _raises(path, "no array named 'xyz' or 'points'", "its arrays: normals")
    assert "\n" not in message


def test_npz_without_arrays(tmp_path):
    path = tmp_path / "none.npz"
    np.savez(path)
    _raises(path, "no array named 'xyz' or 'points'", "its arrays: (none)")


def test_too_few_points_after_voxelizing_says_so(cloud):
    with pytest.raises(PointCloudError) as info:
        validate_points(cloud[:2], "REF", voxel_size=0.025, min_points=3, before_voxelizing=3)
    assert str(info.value) == ("REF: only 2 points after voxel downsampling at 0.025 m (3 points before); "
                               "at least 3 are needed")


def test_pipeline_counts_points_after_voxelizing_and_says_so():
    from coff.models.classical import FeatureMatchingPipeline

    ref = np.random.default_rng(1).uniform(-1.0, 1.0, (200, 3)).astype(np.float32)
    src = np.array([[0.0, 0.0, 0.0], [0.001, 0.0, 0.0], [0.5, 0.0, 0.0]], dtype=np.float32)  # 2 voxels at 2.5 cm
    with pytest.raises(PointCloudError, match=r"^SRC: only 2 points after voxel downsampling at 0\.025 m "
                                              r"\(3 points before\); at least 3 are needed$"):
        FeatureMatchingPipeline().register(ref, src)


def test_voxel_size_used_names_the_size_without_the_millimetre_check(cloud):
    with pytest.raises(PointCloudError, match=r"^SRC: only 2 points after voxel downsampling at 0\.05 m \(3 points "
                                              r"before\); at least 3 are needed$"):
        validate_points(cloud[:2] * 1000.0, "SRC", min_points=3, before_voxelizing=3, voxel_size_used=0.05)
    assert validate_points(cloud * 1000.0, "SRC", voxel_size_used=0.025).shape == (50, 3)


def test_float64_on_request(tmp_path, cloud):
    path = tmp_path / "utm.npy"
    utm = cloud.astype(np.float64) + np.array([500000.123, 5400000.456, 100.0])
    np.save(path, utm)
    points = read_points(path, dtype=np.float64)
    assert points.dtype == np.float64 and points.flags.c_contiguous
    np.testing.assert_array_equal(points, utm)
    assert validate_points(utm, "REF", dtype=np.float64).dtype == np.float64
