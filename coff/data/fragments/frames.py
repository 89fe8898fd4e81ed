"""Reading RGB-D frame sequences (3DMatch / 7-Scenes and TUM RGB-D folders, see the package
docstring): frames, poses, intrinsics, depth and colour images, checked, each error naming its file."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FRAME_PATTERN = re.compile(r"^frame-(\d{6})\.depth\.png$")


class FrameError(ValueError):
    """RGB-D input that cannot be used; the message names the file and the problem."""


@dataclass
class Frame:
    """One RGB-D frame: its files and camera-to-world pose (``pose_file`` None: the pose came from a
    trajectory file, ``pose`` holds it)."""

    frame_id: int
    depth_file: Path
    color_file: Path
    pose_file: Path | None = None
    pose: np.ndarray | None = None

    def camera_to_world(self) -> np.ndarray:
        if self.pose is None:
            self.pose = read_pose(self.pose_file)
        return self.pose


@dataclass
class FrameSequence:
    """The frames of one recording (``frames`` by frame id), its 3x3 ``intrinsics`` and depth units
    per metre (``depth_scale``)."""

    name: str
    frames: dict[int, Frame]
    intrinsics: np.ndarray
    depth_scale: float
    folder: Path


def _read_matrix(path: Path, what: str, shape: str) -> np.ndarray:
    """A whitespace-separated numeric matrix, or a FrameError naming the file."""
    try:
        return np.loadtxt(path, dtype=np.float64, ndmin=2)
    except FileNotFoundError:
        raise FrameError(f"{path}: {what} file not found") from None
    except ValueError as exc:
        raise FrameError(f"{path}: not a numeric {shape} matrix ({exc})") from None


def read_pose(path: Path) -> np.ndarray:
    """A 4x4 camera-to-world pose from a whitespace-separated text file, checked."""
    return check_pose(_read_matrix(path, "pose", "4x4"), str(path))


def check_pose(pose: np.ndarray, name: str) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise FrameError(f"{name}: a pose must be a 4x4 camera-to-world matrix, got shape {pose.shape}")
    if not np.isfinite(pose).all():
        raise FrameError(f"{name}: the pose holds NaN or infinite values")
    if not np.allclose(pose[3], [0, 0, 0, 1]):
        raise FrameError(f"{name}: the pose's last row must be [0 0 0 1], got {pose[3].tolist()}")
    return pose


def read_intrinsics(path: Path) -> np.ndarray:
    k = _read_matrix(path, "intrinsics", "3x3")
    if k.shape != (3, 3) or not np.isfinite(k).all() or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise FrameError(f"{path}: expected a 3x3 pinhole matrix with positive focal lengths, got {k.tolist()}")
    return k


def _find_intrinsics(folder: Path, intrinsics: str | Path | None) -> np.ndarray:
    if intrinsics is not None:
        return read_intrinsics(Path(intrinsics))
    for candidate in (folder / "camera-intrinsics.txt", folder.parent / "camera-intrinsics.txt"):
        if candidate.is_file():
            return read_intrinsics(candidate)
    raise FrameError(f"{folder}: no camera-intrinsics.txt here or in {folder.parent}; pass the intrinsics file "
                     f"(--intrinsics)")


def read_3dmatch_frames(folder: str | Path, intrinsics: str | Path | None = None, depth_scale: float = 1000.0,
                        name: str | None = None) -> FrameSequence:
    """The frames of a 3DMatch / 7-Scenes folder (``frame-XXXXXX.depth.png`` decides which exist)."""
    folder = Path(folder)
    frames = {}
    for path in sorted(folder.iterdir()):
        match = FRAME_PATTERN.match(path.name)
        if match is None:
            continue
        fid = int(match.group(1))
        stem = folder / f"frame-{fid:06d}"
        color = Path(f"{stem}.color.png")
        if not color.is_file():
            color = Path(f"{stem}.color.jpg")
        frames[fid] = Frame(fid, path, color, Path(f"{stem}.pose.txt"))
    if not frames:
        raise FrameError(f"{folder}: no frame-XXXXXX.depth.png files")
    return FrameSequence(name or folder.name, frames, _find_intrinsics(folder, intrinsics), depth_scale, folder)


def _read_table(path: Path, columns: int) -> list[list[str]]:
    if not path.is_file():
        raise FrameError(f"{path}: not found (a TUM RGB-D folder needs rgb.txt, depth.txt and groundtruth.txt)")
    rows = []
    for no, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        fields = line.split()
        if len(fields) != columns:
            raise FrameError(f"{path}:{no}: expected {columns} fields, got {len(fields)}: {line.strip()!r}")
        rows.append(fields)
    return rows


def _nearest(times: np.ndarray, t: float) -> int:
    i = int(np.searchsorted(times, t))
    candidates = [c for c in (i - 1, i) if 0 <= c < len(times)]
    return min(candidates, key=lambda c: abs(times[c] - t))


def read_tum_frames(folder: str | Path, intrinsics: str | Path | None = None, depth_scale: float = 5000.0,
                    max_time_difference: float = 0.02, name: str | None = None) -> FrameSequence:
    """The frames of a TUM RGB-D folder (see the package docstring for the pairing rules)."""
    from scipy.spatial.transform import Rotation

    folder = Path(folder)
    association_file = next((folder / n for n in ("associations.txt", "associate.txt") if (folder / n).is_file()), None)
    if association_file is not None:
        pairs = []
        for t1, f1, t2, f2 in _read_table(association_file, 4):
            (td, fd), (tc, fc) = ((t1, f1), (t2, f2)) if f1.startswith("depth") else ((t2, f2), (t1, f1))
            pairs.append((float(td), fd, fc))
    else:
        rgb = _read_table(folder / "rgb.txt", 2)
        rgb_times = np.array([float(t) for t, _ in rgb])
        pairs = []
        for t, f in _read_table(folder / "depth.txt", 2):
            if len(rgb_times) == 0:
                break
            c = _nearest(rgb_times, float(t))
            if abs(rgb_times[c] - float(t)) <= max_time_difference:
                pairs.append((float(t), f, rgb[c][1]))
    gt_file = folder / "groundtruth.txt"
    gt = _read_table(gt_file, 8)
    try:
        gt_values = np.array(gt, dtype=np.float64)
    except ValueError:
        raise FrameError(f"{gt_file}: non-numeric values (expected 'timestamp tx ty tz qx qy qz qw' per line)") from None
    if len(gt_values) == 0:
        raise FrameError(f"{gt_file}: no poses")
    order = np.argsort(gt_values[:, 0], kind="stable")
    gt_values = gt_values[order]
    frames = {}
    for t, depth_name, color_name in sorted(pairs):
        g = _nearest(gt_values[:, 0], t)
        if abs(gt_values[g, 0] - t) > max_time_difference:
            continue  # no ground truth for this frame (e.g. before the motion capture starts)
        quat = gt_values[g, 4:8]
        if not np.isfinite(quat).all() or np.linalg.norm(quat) < 1e-6:
            raise FrameError(f"{gt_file}: the pose at time {gt_values[g, 0]:.6f} has an invalid quaternion {quat.tolist()}")
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_quat(quat).as_matrix()
        pose[:3, 3] = gt_values[g, 1:4]
        fid = len(frames)
        frames[fid] = Frame(fid, folder / depth_name, folder / color_name, None, pose)
    if not frames:
        raise FrameError(f"{folder}: no colour/depth frame with a ground-truth pose within {max_time_difference} s")
    return FrameSequence(name or folder.name, frames, _find_intrinsics(folder, intrinsics), depth_scale, folder)


def read_sequences(frames_dir: str | Path, intrinsics: str | Path | None = None, depth_scale: float | None = None,
                   layout: str = "auto") -> list[FrameSequence]:
    """The sequences in ``frames_dir``: a folder of frames (3DMatch layout), a TUM folder, or a scene
    folder of ``seq-*`` sub-folders (read in sorted order). ``depth_scale`` None: 1000 (3DMatch, mm)
    or 5000 (TUM)."""
    frames_dir = Path(frames_dir)
    if not frames_dir.is_dir():
        raise FrameError(f"{frames_dir}: frames folder not found")
    if layout == "auto":
        if (frames_dir / "rgb.txt").is_file() or (frames_dir / "groundtruth.txt").is_file():
            layout = "tum"
        else:
            layout = "3dmatch"
    if layout == "tum":
        return [read_tum_frames(frames_dir, intrinsics, depth_scale or 5000.0, name="seq-01")]
    if layout != "3dmatch":
        raise ValueError(f"layout must be 'auto', '3dmatch' or 'tum', got {layout!r}")
    seqs = sorted(p for p in frames_dir.glob("seq-*") if p.is_dir())
    if seqs and not any(FRAME_PATTERN.match(p.name) for p in frames_dir.iterdir()):
        return [read_3dmatch_frames(s, intrinsics, depth_scale or 1000.0) for s in seqs]
    name = frames_dir.name if frames_dir.name.startswith("seq-") else "seq-01"
    return [read_3dmatch_frames(frames_dir, intrinsics, depth_scale or 1000.0, name=name)]


def read_depth(path: Path, depth_scale: float, depth_range: tuple[float, float] = (0.1, 5.0)) -> np.ndarray:
    """A uint16 depth PNG as float32 metres (``raw / depth_scale`` in float32, as 3DMatch reads it).
    The median valid depth must lie within ``depth_range`` (m), else the unit is wrong."""
    import cv2

    if not path.is_file():
        raise FrameError(f"{path}: depth image not found")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise FrameError(f"{path}: cannot be read as an image")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise FrameError(f"{path}: expected a single-channel 16-bit depth PNG, got {raw.dtype} with shape {raw.shape}")
    return depth_to_metres(raw, depth_scale, str(path), depth_range)


def depth_to_metres(raw: np.ndarray, depth_scale: float, name: str,
                    depth_range: tuple[float, float] = (0.1, 5.0)) -> np.ndarray:
    depth = raw.astype(np.float32) / np.float32(depth_scale)
    valid = depth[depth > 0]
    if valid.size >= 0.01 * depth.size:
        median = float(np.median(valid))
        if not depth_range[0] <= median <= depth_range[1]:
            raise FrameError(f"{name}: median depth {median:.4g} m at {depth_scale:g} units per metre is outside "
                             f"{depth_range[0]:g}-{depth_range[1]:g} m: the depth is in another unit (3DMatch/7-Scenes: "
                             f"millimetres, 1000; TUM: 5000); set the depth scale")
    return depth


def read_color(path: Path, shape: tuple[int, int]) -> np.ndarray:
    import cv2

    if not path.is_file():
        raise FrameError(f"{path}: colour image not found")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FrameError(f"{path}: cannot be read as an image")
    if bgr.shape[:2] != shape:
        raise FrameError(f"{path}: colour image is {bgr.shape[1]}x{bgr.shape[0]} but its depth image is "
                         f"{shape[1]}x{shape[0]}; colour and depth must share the intrinsics and size")
    return np.ascontiguousarray(bgr[:, :, ::-1])
