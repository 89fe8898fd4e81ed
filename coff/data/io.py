"""Reading and checking point clouds: .ply / .pcd (Open3D), .npy, .npz and Predator/3DMatch .pth.

Every problem with an input cloud raises ``PointCloudError`` with a message that names the file (or
the caller's name for an array) and says what is wrong.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

SUPPORTED_EXTENSIONS = (".ply", ".pcd", ".npy", ".npz", ".pth")

# Above this extent at a voxel size below 10 cm, coordinates are most likely millimetres.
_MILLIMETRE_EXTENT_M = 100.0


class PointCloudError(ValueError):
    """An input point cloud that cannot be used, with the file and the problem in the message."""


def read_points(path: str | os.PathLike, *, dtype=np.float32) -> np.ndarray:
    """The xyz coordinates (N, 3) stored in ``path``, validated with ``validate_points`` and given as
    ``dtype`` (float64 keeps the millimetres of georeferenced coordinates).

    .ply/.pcd through Open3D (a mesh .ply gives its vertices); .npy: a 2-D array; .npz: the array
    ``xyz`` or ``points``; .pth: a ``torch.save`` of an array or tensor (Predator/3DMatch fragments are
    legacy pickles of numpy arrays) or of a dict holding ``points`` or ``xyz``. An (N, k > 3) array
    gives xyz from its first 3 columns, with a ``UserWarning`` that the others are ignored.

    Nothing is unpickled beyond tensors, numpy arrays of plain dtypes and plain containers (a pickle
    can run code when loaded): other files are refused with a ``PointCloudError``.
    """
    path = Path(path)
    name = str(path)
    if not path.exists():
        raise PointCloudError(f"{name}: no such file")
    if path.is_dir():
        raise PointCloudError(f"{name}: is a directory, not a point cloud file")
    ext = path.suffix.lower()
    readers = {".ply": _read_open3d, ".pcd": _read_open3d, ".npy": _read_npy, ".npz": _read_npz, ".pth": _read_pth}
    if ext not in readers:
        raise PointCloudError(
            f"{name}: unsupported file type '{path.suffix or '(no extension)'}'; supported: {', '.join(SUPPORTED_EXTENSIONS)}")
    try:
        points = readers[ext](path)
    except PointCloudError:
        raise
    except Exception as exc:  # each reader's own failure (corrupt file, wrong format) becomes one message
        raise PointCloudError(f"{name}: cannot read it as a {ext} point cloud ({type(exc).__name__}: {exc})") from exc
    points = np.asarray(points)
    if points.ndim == 2 and points.shape[1] > 3:
        # e.g. xyz + normals or colours: a documented choice, but said, since it may be another layout
        warnings.warn(f"{name}: a {tuple(points.shape)} array: xyz are taken from its first 3 columns, "
                      f"columns 4..{points.shape[1]} are ignored", UserWarning, stacklevel=2)
        points = points[:, :3]
    return validate_points(points, name, dtype=dtype)


def validate_points(points, name: str, *, voxel_size: float | None = None, min_points: int = 1,
                    before_voxelizing: int | None = None, voxel_size_used: float | None = None,
                    dtype=np.float32) -> np.ndarray:
    """``points`` as a C-contiguous (N, 3) ``dtype`` array, or a ``PointCloudError`` saying what is wrong.

    Checks: numeric, not empty, shape (N, 3), finite, at least ``min_points`` points, and — given a
    ``voxel_size`` below 10 cm — an extent of at most 100 m (larger ones are almost surely millimetres).
    ``before_voxelizing``: ``points`` are the voxel downsampling (at ``voxel_size_used``, else
    ``voxel_size``) of a cloud of this many points, which a too-few-points message then says;
    ``voxel_size_used`` only names the size (no millimetre check).
    """
    array = np.asarray(points)
    if not (np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)):
        raise PointCloudError(f"{name}: expected numeric xyz coordinates, got an array of dtype {array.dtype}")
    if array.size == 0:
        raise PointCloudError(f"{name}: the point cloud is empty (0 points)")
    if array.ndim != 2 or array.shape[1] != 3:
        raise PointCloudError(
            f"{name}: expected an (N, 3) array of xyz coordinates, got shape {tuple(array.shape)}"
            + ("; pass points[:, :3] if xyz are the first 3 columns" if array.ndim == 2 and array.shape[1] > 3 else ""))
    finite = np.isfinite(array).all(axis=1)
    if not finite.all():
        bad = int(np.count_nonzero(~finite))
        raise PointCloudError(f"{name}: {bad} of {array.shape[0]} points have NaN or infinite coordinates")
    if array.shape[0] < min_points:
        counted = ""
        if before_voxelizing is not None:
            used = voxel_size_used if voxel_size_used is not None else voxel_size
            at = f" at {used:g} m" if used is not None else ""
            counted = f" after voxel downsampling{at} ({before_voxelizing} points before)"
        raise PointCloudError(f"{name}: only {array.shape[0]} points{counted}; at least {min_points} are needed")
    array = np.ascontiguousarray(array, dtype=dtype)
    if voxel_size is not None and voxel_size < 0.1:
        extent = float((array.max(axis=0).astype(np.float64) - array.min(axis=0)).max())
        if extent > _MILLIMETRE_EXTENT_M:
            raise PointCloudError(
                f"{name}: the cloud is {extent:.1f} m across (longest bounding-box side) at a voxel size of "
                f"{voxel_size:g} m; the coordinates look like millimetres - divide them by 1000 to get metres")
    return array


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Open3D voxel-grid downsampling (the mean of the points in each voxel), as float32 (M, 3)."""
    import open3d as o3d

    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    return np.asarray(cloud.voxel_down_sample(voxel_size).points, dtype=np.float32)


def _read_open3d(path: Path) -> np.ndarray:
    import open3d as o3d

    # Open3D returns an empty cloud for a file it cannot parse and uninitialised memory for the rows
    # missing from a truncated one, with only a printed warning: check the header and size first.
    declared = _check_header(path)
    if declared == 0:
        raise PointCloudError(f"{path}: the point cloud is empty (0 points)")
    points = np.asarray(o3d.io.read_point_cloud(str(path)).points)
    if points.shape[0] != declared:
        raise PointCloudError(f"{path}: cannot read it: its header declares {declared} points but {points.shape[0]} were read")
    return points


_PLY_TYPE_SIZES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
                   "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def _check_header(path: Path) -> int:
    """The number of points a .ply/.pcd header declares, after checking that the file is long enough
    to hold them (a lower bound for elements with list properties, e.g. mesh faces)."""
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    try:
        if path.suffix.lower() == ".ply":
            declared, data_start, binary, rows, row_bytes = _ply_layout(head)
        else:
            declared, data_start, binary, rows, row_bytes = _pcd_layout(head)
    except (ValueError, IndexError) as exc:
        raise PointCloudError(f"{path}: cannot read it as a {path.suffix.lower()} point cloud ({exc})") from None
    if binary is None:  # compressed: Open3D's own checks only
        return declared
    available = path.stat().st_size - data_start if binary else _count_lines(path, data_start)
    needed = row_bytes if binary else rows
    if available < needed:
        unit = "bytes" if binary else "lines"
        raise PointCloudError(f"{path}: cannot read it: truncated - its header declares {declared} points, which "
                              f"need at least {needed} {unit} of data, but the file holds {available}")
    return declared


def _ply_layout(head: bytes) -> tuple[int, int, bool, int, int]:
    """(vertex count, data offset, binary?, data rows, minimum data bytes) of a PLY header."""
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise ValueError("no PLY header")
    data_start = head.index(b"\n", end) + 1
    fmt, elements = "", []  # [name, count, minimum bytes per row]
    for words in (line.split() for line in head[:end].decode("latin-1").splitlines()):
        if words[:1] == ["format"]:
            fmt = words[1]
        elif words[:1] == ["element"]:
            elements.append([words[1], int(words[2]), 0])
        elif words[:1] == ["property"] and elements:
            elements[-1][2] += _PLY_TYPE_SIZES.get(words[2] if words[1] == "list" else words[1], 0)
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ValueError(f"unknown PLY format {fmt!r}")
    vertices = next((count for name, count, _ in elements if name == "vertex"), 0)
    return (vertices, data_start, fmt != "ascii", sum(count for _, count, _ in elements),
            sum(count * size for _, count, size in elements))


def _pcd_layout(head: bytes) -> tuple[int, int, bool | None, int, int]:
    """(point count, data offset, binary? (None: compressed), data rows, data bytes) of a PCD header."""
    fields: dict[str, list[str]] = {}
    offset = 0
    for line in head.split(b"\n"):
        offset += len(line) + 1
        words = line.decode("latin-1").split()
        if words and not words[0].startswith("#"):
            fields[words[0].upper()] = words[1:]
            if words[0].upper() == "DATA":
                break
    if "DATA" not in fields or "POINTS" not in fields:
        raise ValueError("no PCD header with POINTS and DATA")
    points = int(fields["POINTS"][0])
    sizes = [int(v) for v in fields.get("SIZE", [])]
    counts = [int(v) for v in fields.get("COUNT", ["1"] * len(sizes))]
    kind = fields["DATA"][0].lower()
    binary = {"ascii": False, "binary": True}.get(kind)
    return points, offset, binary, points, points * sum(s * c for s, c in zip(sizes, counts))


def _count_lines(path: Path, start: int) -> int:
    lines, last = 0, b"\n"
    with open(path, "rb") as f:
        f.seek(start)
        while chunk := f.read(1 << 20):
            lines += chunk.count(b"\n")
            last = chunk[-1:]
    return lines + (last != b"\n")


def _refuse_pickled(path: Path, exc: ValueError, what: str) -> PointCloudError:
    """numpy's allow_pickle=False refusal (object arrays, pickle files) as one clear message."""
    if "allow_pickle" not in str(exc):
        return PointCloudError(f"{path}: cannot read it as a {path.suffix.lower()} point cloud (ValueError: {exc})")
    from coff.utils.unpickling import looks_like_pickle

    # numpy takes any file without the .npy magic for a pickle: only say so when it looks like one
    if "Object arrays" not in str(exc) and not looks_like_pickle(path):
        return PointCloudError(f"{path}: cannot read it as a {path.suffix.lower()} point cloud (not a .npy file)")
    return PointCloudError(f"{path}: {what} holds Python objects (a pickle), which are not read since a pickle "
                           f"can run code when loaded; store the points as a numeric array")


def _read_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise _refuse_pickled(path, exc, "it") from None


def _read_npz(path: Path) -> np.ndarray:
    with np.load(path, allow_pickle=False) as archive:
        keys = list(archive.keys())
        for key in ("xyz", "points"):
            if key in keys:
                try:
                    return archive[key]
                except ValueError as exc:
                    raise _refuse_pickled(path, exc, f"its array '{key}'") from None
    # guessing from the only array could silently read e.g. normals or colours as coordinates
    raise PointCloudError(f"{path}: no array named 'xyz' or 'points', which is expected to hold the points; "
                          f"its arrays: {', '.join(keys) if keys else '(none)'}")


def _numpy_safe_globals() -> list:
    """What unpickling a plain numpy array needs, for ``torch.load(weights_only=True)``; legacy
    pickles name the reconstructor by its numpy 1.x path."""
    core = getattr(np, "_core", None) or np.core  # numpy 2 / numpy 1
    reconstruct = core.multiarray._reconstruct
    dtypes = (np.bool_, np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32, np.uint64,
              np.float16, np.float32, np.float64)
    return [(reconstruct, "numpy.core.multiarray._reconstruct"), reconstruct, np.ndarray, np.dtype,
            *(type(np.dtype(t)) for t in dtypes)]


def _read_pth(path: Path) -> np.ndarray:
    import torch

    from coff.utils.unpickling import load_failure_detail, weights_only_refusal

    try:
        # weights_only=True never runs pickle code; allowing exactly the numpy reconstruction globals
        # lets Predator/3DMatch fragments (legacy pickles of numpy arrays) through, and nothing else.
        with torch.serialization.safe_globals(_numpy_safe_globals()), warnings.catch_warnings():
            # Predator's fragments use pickle protocol 4; torch warns about it, yet reads them fine
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            content = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        reason = weights_only_refusal(exc, path, "tensors, numpy arrays and plain containers")
        if reason is None:  # torch's message for a corrupt file may span lines
            reason = f"cannot read it as a .pth point cloud ({load_failure_detail(exc)})"
        raise PointCloudError(f"{path}: {reason}") from None
    if isinstance(content, dict):
        for key in ("points", "xyz"):
            if key in content:
                content = content[key]
                break
        else:
            raise PointCloudError(f"{path}: a dict without a 'points' or 'xyz' entry (keys: {sorted(map(str, content))})")
    if isinstance(content, torch.Tensor):
        content = content.detach().cpu().numpy()
    if not isinstance(content, np.ndarray):
        raise PointCloudError(f"{path}: holds a {type(content).__name__}, not an array of points")
    return content
