"""RGB-D fragments the way 3DMatch makes them (SPEC 2.4b), written in the threedmatch layout (SPEC 2.1).

Fragment ``k`` of a sequence is the TSDF fusion of frames ``50k .. 50k+49``, expressed in the camera
frame of frame ``50k``. The default recipe is 3DMatch's own (3dmatch-toolbox ``depth-fusion``, run as
``fuseSceneFragments.m`` does): a 500^3 volume of 6 mm voxels at ``(-1.5, -1.5, 0.5) + i * 0.006``,
truncation 3 cm, depth above 6 m ignored, the pixel of a voxel found by rounding its projection, the
signed distance measured along the ray (``(d - z) * |(x/z, y/z, 1)|``), running float32 averages.
The points are the **voxel positions** with ``|tsdf| < 0.2`` and ``weight > 1``, x fastest, then y,
then z, and then Predator's 2.5 cm subsampling that keeps the first point of each cell
``floor(p / 0.025)``. On the 7-Scenes frames behind 3DMatch's redkitchen this gives 3DMatch's
cloud_bin_0 and cloud_bin_6 back with 99.99 % of the points bit-identical.

The fusion runs on the voxels that can come within the truncation band of some frame (found first
from the back-projected depth), so it needs about 1 GB instead of a dense 500^3 volume.

Inputs (``read_sequences``):

* **3DMatch / 7-Scenes folders**: ``frame-XXXXXX.color.{png,jpg}``, ``frame-XXXXXX.depth.png``
  (uint16, millimetres by default), ``frame-XXXXXX.pose.txt`` (4x4 camera-to-world) and a
  ``camera-intrinsics.txt`` (3x3) in the folder or its parent; a scene folder of ``seq-*`` folders
  is read sequence by sequence with the fragment numbering running on, as 3DMatch's script does.
* **TUM RGB-D folders**: ``rgb/``, ``depth/``, ``rgb.txt``, ``depth.txt``, ``groundtruth.txt``
  (``timestamp tx ty tz qx qy qz qw``, camera-to-world), depth in 1/5000 m. Colour and depth are
  paired by ``associations.txt`` (the output of TUM's ``associate.py``) when present, else each
  depth image takes the nearest colour image within 0.02 s; each frame takes the nearest
  ground-truth pose within 0.02 s, and frames without one are left out. The remaining frames are
  numbered 0, 1, 2, ... in time order. TUM ships no intrinsics file: pass one (or put a
  ``camera-intrinsics.txt`` into the folder).

Output (``build_fragments``), under ``OUT``::

    data/<test|train>/<scene>/cloud_bin_<k>.npz      xyz float32 (N, 3), rgb float32 (N, 3) in [0, 1] (cell mean)
    data/<test|train>/<scene>/cloud_bin_<k>.info.txt "<scene>\\t <seq>\\t <first>\\t <last>\\t" + 4x4 pose of <first>
    image/<scene>/camera-intrinsics.txt
    image/<scene>/<seq>/frame-XXXXXX.{color.png|color.jpg,depth.png,pose.txt}   the views [first, last, middle]
    metadata/split/<split>_3dmatch.txt
    metadata/benchmarks/{3DMatch,3DLoMatch}/<scene>/{gt.log,gt.info,gt_overlap.log}   (test split)
    metadata/{3DMatch,3DLoMatch}.pkl (test) or metadata/<train|val>.pkl

Every file is written atomically; a fragment counts as done only when its views, its point file
and (last) its ``.info.txt`` exist, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import math
import pickle
import re
import shutil
import sys
import time
import warnings
import zipfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from coff.data.benchmark import (LogEntry, information_matrix, overlap_ratio, write_gt_info, write_gt_log,
                                 write_overlap_log)
from coff.utils.atomic import atomic_path, atomic_write_text

FRAME_PATTERN = re.compile(r"^frame-(\d{6})\.depth\.png$")
BENCHMARKS = ("3DMatch", "3DLoMatch")
PLANAR_BENCHMARKS = ("3DMatch_planar", "3DLoMatch_planar")
SPLITS = ("train", "val", "test")
_CHUNK = 1 << 17  # voxels (or samples) per step of the fusion loops
PROGRESS_INTERVAL = 2.0  # seconds between progress lines of build_fragments


class FrameError(ValueError):
    """RGB-D input that cannot be used; the message names the file and the problem."""


# ``progress(stage, done, total)``: called once per frame (or pair) of a long loop
StepProgress = Callable[[str, int, int], None]


class ProgressLines:
    """Progress as plain lines on stderr, at most one per ``interval`` seconds: a fragment takes
    minutes on a loaded machine, so silence looks like a hang, but a line per frame would flood a log.
    ``force`` lines (one per fragment) always print and leave the step lines' timing alone."""

    def __init__(self, interval: float = 2.0, stream=None, clock: Callable[[], float] = time.monotonic):
        self.interval, self.stream, self.clock = interval, stream, clock
        self._last = -math.inf

    def __call__(self, text: str, force: bool = False) -> None:
        if not force:
            now = self.clock()
            if now - self._last < self.interval:
                return
            self._last = now
        print(text, file=self.stream or sys.stderr, flush=True)  # stderr looked up now: tests swap it


# ------------------------------------------------------------------------------------------ recipes
@dataclass(frozen=True)
class TSDFRecipe:
    """The TSDF volume and which voxels become points. Defaults: 3DMatch's (SPEC 2.4b).

    ``origin``: position of voxel (0, 0, 0) in the fragment (first camera) frame; ``dims``: voxels per
    axis; ``truncation`` (m); depth above ``depth_max`` (m) is ignored; a voxel becomes a point when
    ``|tsdf| < tsdf_threshold`` and ``weight > min_weight`` (observations).
    """

    voxel_size: float = 0.006
    truncation: float = 0.03
    origin: tuple[float, float, float] = (-1.5, -1.5, 0.5)
    dims: tuple[int, int, int] = (500, 500, 500)
    depth_max: float = 6.0
    tsdf_threshold: float = 0.2
    min_weight: float = 1.0

    def __post_init__(self):
        if self.voxel_size <= 0 or self.truncation <= 0 or self.depth_max <= 0:
            raise ValueError(f"voxel_size, truncation and depth_max must be positive, got {self.voxel_size}, "
                             f"{self.truncation}, {self.depth_max}")
        if len(self.dims) != 3 or min(self.dims) < 1 or len(self.origin) != 3:
            raise ValueError(f"dims must be 3 positive integers and origin 3 numbers, got {self.dims}, {self.origin}")


@dataclass(frozen=True)
class FragmentRecipe:
    """How frames become a fragment: ``frames_per_fragment`` consecutive frames, the TSDF recipe, the
    final subsampling (``downsample``: ``first`` = the first voxel point per ``downsample_voxel`` cell,
    as Predator's 3DMatch files; ``mean`` = Open3D's ``voxel_down_sample`` (per-cell mean);
    ``none``), and whether per-point colour is fused and stored (``rgb``)."""

    frames_per_fragment: int = 50
    tsdf: TSDFRecipe = field(default_factory=TSDFRecipe)
    downsample: str = "first"
    downsample_voxel: float = 0.025
    color: bool = True

    def __post_init__(self):
        if self.frames_per_fragment < 1:
            raise ValueError(f"frames_per_fragment must be >= 1, got {self.frames_per_fragment}")
        if self.downsample not in ("first", "mean", "none"):
            raise ValueError(f"downsample must be 'first', 'mean' or 'none', got {self.downsample!r}")
        if self.downsample != "none" and self.downsample_voxel <= 0:
            raise ValueError(f"downsample_voxel must be positive, got {self.downsample_voxel}")


# ------------------------------------------------------------------------------------------- frames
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
    """The frames of a TUM RGB-D folder (see the module docstring for the pairing rules)."""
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


@dataclass
class FragmentPlan:
    """Fragment ``index``: frames ``frame_ids`` of sequence ``sequence``."""

    index: int
    sequence: FrameSequence
    frame_ids: list[int]

    @property
    def first(self) -> int:
        return self.frame_ids[0]

    @property
    def last(self) -> int:
        return self.frame_ids[-1]


def plan_fragments(sequences: Sequence[FrameSequence], frames_per_fragment: int = 50,
                   warn: Callable[[str], None] | None = None) -> list[FragmentPlan]:
    """Fragment ``k`` of a sequence = frames ``n*k .. n*k + n-1`` (``n = frames_per_fragment``),
    numbered on across sequences. A block without any frame is no fragment (a folder may hold only
    some fragments' frames); a block cut short by the end of the sequence is left out (``warn``); a
    block missing frames otherwise is an error naming the first missing file."""
    plans = []
    offset = 0
    for seq in sequences:
        ids = sorted(seq.frames)
        last_id = ids[-1]
        blocks = last_id // frames_per_fragment + 1
        for b in range(blocks):
            wanted = list(range(b * frames_per_fragment, (b + 1) * frames_per_fragment))
            present = [i for i in wanted if i in seq.frames]
            if not present:
                continue
            if len(present) < len(wanted):
                missing = [i for i in wanted if i not in seq.frames]
                if min(missing) > last_id:
                    if warn is not None:
                        warn(f"{seq.folder}: frames {present[0]}..{present[-1]} at the end of the sequence do not fill a "
                             f"fragment of {frames_per_fragment} frames; left out")
                    continue
                raise FrameError(f"{seq.folder / f'frame-{missing[0]:06d}.depth.png'}: missing frame "
                                 f"({len(missing)} of fragment {offset + b}'s frames {wanted[0]}..{wanted[-1]} are missing)")
            plans.append(FragmentPlan(offset + b, seq, wanted))
        offset += blocks
    return plans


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


# -------------------------------------------------------------------------------------------- fusion
@dataclass
class FusedPoints:
    """The surface voxels of a fusion: ``xyz`` float32 (N, 3) in x-fastest order, ``rgb`` float32
    (N, 3) in [0, 1] (None without colour), ``weight`` float32 (N,) observations per voxel."""

    xyz: np.ndarray
    rgb: np.ndarray | None
    weight: np.ndarray


def _candidate_voxels(depths, intrinsics, poses, recipe: TSDFRecipe, progress: StepProgress | None = None):
    """Linear indices (x fastest, sorted) of every voxel that some frame can see within the band
    ``-truncation < sdf < tsdf_threshold * truncation`` — the only voxels that can end up with
    ``|tsdf| < tsdf_threshold``. Each valid pixel marks the voxels at depth offsets along its ray
    (spacing one voxel, covering that band), and the marks are dilated by the distance a voxel that
    projects into that pixel can lie from them (half a pixel sideways, half a spacing along the ray)."""
    vs = recipe.voxel_size
    nx, ny, nz = recipe.dims
    height, width = depths[0].shape
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    front = recipe.tsdf_threshold * recipe.truncation
    steps = torch.arange(-math.ceil(front / vs - 1e-9), math.ceil(recipe.truncation / vs - 1e-9) + 1,
                         dtype=torch.float32) * vs
    # |voxel - nearest mark| <= half a pixel sideways at the farthest such voxel + half a step along
    # the most oblique ray; the marks are rounded to voxels, so dilate by round(bound / voxel)
    corners = np.array(np.meshgrid(*[(o, o + n * vs) for o, n in zip(recipe.origin, recipe.dims)])).reshape(3, -1).T
    far = float(np.linalg.norm(corners[:, None] - np.array([p[:3, 3] for p in poses])[None], axis=2).max())
    far = min(far, max(float(d.max()) for d in depths) + recipe.truncation)
    stretch = math.sqrt(1 + (max(cx, width - cx) / fx) ** 2 + (max(cy, height - cy) / fy) ** 2)
    bound = far * 0.5 * math.hypot(1 / fx, 1 / fy) + 0.5 * vs * stretch
    radius = int(math.floor(bound / vs + 0.5))
    u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    rays = torch.from_numpy(np.stack([(u - np.float32(cx)) / np.float32(fx), (v - np.float32(cy)) / np.float32(fy),
                                      np.ones_like(u)], -1).reshape(-1, 3))
    origin = torch.tensor(recipe.origin, dtype=torch.float32)
    limits = torch.tensor([nx, ny, nz])
    marks = torch.zeros(nx * ny * nz, dtype=torch.bool)
    for f, (depth, pose) in enumerate(zip(depths, poses)):
        if progress is not None:
            progress("finding voxels, frame", f + 1, len(depths))
        flat = depth.reshape(-1)
        pixels = torch.nonzero(flat > 0).squeeze(1)
        # the point at depth z on a pixel's ray, in voxel units: z * (R ray) / vs + (t - origin) / vs
        direction = rays[pixels] @ (torch.from_numpy(pose[:3, :3].astype(np.float32)).T / vs)
        shift = (torch.from_numpy(pose[:3, 3].astype(np.float32)) - origin) / vs
        for start in range(0, len(pixels), _CHUNK // len(steps)):
            z = flat[pixels[start:start + _CHUNK // len(steps)]][:, None, None] + steps[None, :, None]
            index = torch.round(z * direction[start:start + _CHUNK // len(steps), None, :] + shift).to(torch.int64)
            index = index.reshape(-1, 3)
            index = index[((index >= 0) & (index < limits)).all(1)]
            marks[index[:, 0] + nx * (index[:, 1] + ny * index[:, 2])] = True
    grid = marks.view(nz, ny, nx)
    used = [torch.nonzero(m).squeeze(1) for m in (grid.view(nz, -1).any(1), grid.any(2).any(0), grid.view(-1, nx).any(0))]
    if any(len(u) == 0 for u in used):
        return torch.zeros(0, dtype=torch.int64)
    # dilate only the marks' bounding box grown by the radius (z, y, x)
    lo = [max(int(u[0]) - radius, 0) for u in used]
    hi = [min(int(u[-1]) + radius + 1, size) for u, size in zip(used, (nz, ny, nx))]
    box = grid[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    for axis in range(3):  # dilation by a (2r+1)^3 cube, one axis at a time
        grown = box.clone()
        for r in range(1, radius + 1):
            a = [slice(None)] * 3
            b = [slice(None)] * 3
            a[axis], b[axis] = slice(r, None), slice(None, -r)
            grown[tuple(a)] |= box[tuple(b)]
            grown[tuple(b)] |= box[tuple(a)]
        box = grown
    z, y, x = torch.nonzero(box).unbind(1)  # row-major: x fastest, as the linear index
    return (x + lo[2]) + nx * ((y + lo[1]) + ny * (z + lo[0]))


def fuse_tsdf(depths: Sequence[np.ndarray], intrinsics: np.ndarray, camera_to_fragment: Sequence[np.ndarray],
              recipe: TSDFRecipe = TSDFRecipe(), colors: Sequence[np.ndarray] | None = None,
              progress: StepProgress | None = None) -> FusedPoints:
    """TSDF-fuse depth images (float32 metres, 0 = no depth) taken with ``intrinsics`` from the
    cameras ``camera_to_fragment`` (4x4 each) and return the surface voxels (see ``TSDFRecipe``).

    The arithmetic is 3DMatch's, in float32: voxel ``p = origin + i * voxel_size``; camera point
    ``R^T (p - t)``; pixel ``round(f * x / z + c)`` (half away from zero); ``diff = (d - z) *
    sqrt(1 + (x/z)^2 + (y/z)^2)``; skipped when ``z <= 0``, outside the image, ``d <= 0`` or
    ``diff <= -truncation``; ``tsdf = (tsdf * w + min(1, diff / truncation)) / (w + 1)``. With
    ``colors`` ((H, W, 3) uint8), each voxel also averages the colour of the pixels that saw it within
    the truncation band (not clipped at +1). ``progress(stage, frame, frames)`` is called per frame
    of both passes (finding the voxels, fusing).
    """
    if not depths:
        raise ValueError("no depth images to fuse")
    if len(camera_to_fragment) != len(depths) or (colors is not None and len(colors) != len(depths)):
        raise ValueError(f"{len(depths)} depth images, {len(camera_to_fragment)} poses"
                         + (f" and {len(colors)} colour images" if colors is not None else "") + ": they must match")
    height, width = depths[0].shape
    depth_t = []
    for d in depths:
        if d.shape != (height, width):
            raise ValueError(f"depth images differ in size: {d.shape} vs {(height, width)}")
        d = np.array(d, dtype=np.float32)
        d[d > recipe.depth_max] = 0  # 3DMatch's ReadDepth
        depth_t.append(torch.from_numpy(d))
    poses = [np.asarray(p, dtype=np.float64) for p in camera_to_fragment]
    index = _candidate_voxels(depth_t, intrinsics, poses, recipe, progress)
    nx, ny, _ = recipe.dims
    grid = torch.stack([index % nx, (index // nx) % ny, index // (nx * ny)], 1)
    vs = np.float32(recipe.voxel_size)
    trunc = np.float32(recipe.truncation)
    points = torch.from_numpy(np.asarray(recipe.origin, dtype=np.float32)) + grid.to(torch.float32) * torch.tensor(vs)
    count = len(index)
    tsdf = torch.ones(count, dtype=torch.float32)
    weight = torch.zeros(count, dtype=torch.float32)
    color_sum = torch.zeros((count, 3), dtype=torch.float32) if colors is not None else None
    color_weight = torch.zeros(count, dtype=torch.float32) if colors is not None else None
    fx, fy, cx, cy = (float(np.float32(v)) for v in (intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]))
    for f, (depth, pose) in enumerate(zip(depth_t, poses)):
        if progress is not None:
            progress("fusing frame", f + 1, len(depth_t))
        c = pose.astype(np.float32).astype(np.float64)  # float32 values, applied to float32 tensors
        flat = depth.reshape(-1)
        image = torch.from_numpy(np.ascontiguousarray(colors[f])).reshape(-1, 3) if colors is not None else None
        for start in range(0, count, _CHUNK):  # cache-sized chunks: about 1/3 faster than whole arrays
            p = points[start:start + _CHUNK]
            r0, r1, r2 = p[:, 0] - c[0, 3], p[:, 1] - c[1, 3], p[:, 2] - c[2, 3]
            x = r0 * c[0, 0] + r1 * c[1, 0] + r2 * c[2, 0]
            y = r0 * c[0, 1] + r1 * c[1, 1] + r2 * c[2, 1]
            z = r0 * c[0, 2] + r1 * c[1, 2] + r2 * c[2, 2]
            xz, yz = x / z, y / z
            u, v = xz * fx + cx, yz * fy + cy
            # round(u) lies in [0, W) iff -0.5 < u < W - 0.5 (roundf rounds halves away from zero)
            seen = torch.nonzero((z > 0) & (u > -0.5) & (u < width - 0.5) & (v > -0.5) & (v < height - 0.5)).squeeze(1)
            pixel = _round_nonnegative(v[seen]) * width + _round_nonnegative(u[seen])
            d = flat[pixel]
            a, b = xz[seen], yz[seen]
            diff = (d - z[seen]) * torch.sqrt(1 + a * a + b * b)
            keep = torch.nonzero((d > 0) & (diff > -trunc)).squeeze(1)
            voxel = seen[keep] + start
            dist = torch.clamp(diff[keep] / trunc, max=1.0)
            old = weight[voxel]
            new = old + 1
            tsdf[voxel] = (tsdf[voxel] * old + dist) / new
            weight[voxel] = new
            if image is not None:  # a voxel is seen at most once per frame: gather-add-scatter is exact
                band = torch.nonzero(dist < 1).squeeze(1)
                target = voxel[band]
                color_sum[target] = color_sum[target] + image[pixel[keep][band]].to(torch.float32)
                color_weight[target] = color_weight[target] + 1
    surface = torch.nonzero((tsdf.abs() < recipe.tsdf_threshold) & (weight > recipe.min_weight)).squeeze(1)
    # output positions as the toolbox writes them: float32(origin) + float32(i) * float32(voxel_size)
    xyz = np.asarray(recipe.origin, dtype=np.float32) + grid[surface].numpy().astype(np.float32) * vs
    rgb = None
    if colors is not None:
        rgb = (color_sum[surface] / color_weight[surface].clamp(min=1)[:, None] / 255.0).numpy().astype(np.float32)
    return FusedPoints(xyz.astype(np.float32), rgb, weight[surface].numpy())


def _round_nonnegative(value):
    """C's roundf (halves away from zero) as int64, for values > -0.5 (exact: ``value - trunc(value)``
    has no rounding error; torch.round would round halves to even)."""
    whole = value.trunc()
    return whole.to(torch.int64) + (value - whole >= 0.5)


def _cells(points: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """(first point of each cell ``floor(p / voxel_size)`` (float64) in cell-key order, cell of each point)."""
    cells = np.floor(np.asarray(points, dtype=np.float64) / voxel_size).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    return first, inverse


def first_point_per_cell(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Indices (ascending) of the first point in each cell ``floor(p / voxel_size)`` (float64):
    Predator's 2.5 cm subsampling of the 3DMatch fragments (SPEC 2.4b)."""
    return np.sort(_cells(points, voxel_size)[0])


def subsample(fused: FusedPoints, recipe: FragmentRecipe) -> tuple[np.ndarray, np.ndarray | None]:
    """The fragment's points (and colours) after the recipe's final subsampling. With ``first`` the
    point is the cell's first voxel and its colour the mean colour of the cell's voxels (one voxel's
    colour would alias the texture)."""
    if len(fused.xyz) == 0 or recipe.downsample == "none":
        return fused.xyz, fused.rgb
    if recipe.downsample == "first":
        first, inverse = _cells(fused.xyz, recipe.downsample_voxel)
        order = np.argsort(first)
        rgb = None
        if fused.rgb is not None:
            sums = np.stack([np.bincount(inverse, fused.rgb[:, c].astype(np.float64), len(first)) for c in range(3)], 1)
            rgb = (sums / np.bincount(inverse, minlength=len(first))[:, None])[order].astype(np.float32)
        return fused.xyz[first[order]], rgb
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(fused.xyz.astype(np.float64)))
    if fused.rgb is not None:
        cloud.colors = o3d.utility.Vector3dVector(fused.rgb.astype(np.float64))
    down = cloud.voxel_down_sample(recipe.downsample_voxel)
    xyz = np.asarray(down.points, dtype=np.float32)
    return xyz, (np.asarray(down.colors, dtype=np.float32) if fused.rgb is not None else None)


# ------------------------------------------------------------------------------------------- writing
def write_npz(path: str | Path, **arrays: np.ndarray) -> None:
    """An ``.npz`` written atomically and reproducibly (fixed zip timestamps, unlike ``np.savez``)."""
    with atomic_path(path, suffix=".npz") as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as archive:
        for key, value in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            with archive.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.ascontiguousarray(value), allow_pickle=False)


def write_ply(path: str | Path, xyz: np.ndarray, rgb: np.ndarray | None = None) -> None:
    """A binary little-endian PLY of float xyz (and uchar colour), written atomically."""
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(xyz)}",
              "property float x", "property float y", "property float z"]
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if rgb is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rows = np.empty(len(xyz), dtype=fields)
    rows["x"], rows["y"], rows["z"] = np.asarray(xyz, dtype=np.float32).T
    if rgb is not None:
        channels = np.clip(np.round(np.asarray(rgb) * 255), 0, 255).astype(np.uint8)
        rows["red"], rows["green"], rows["blue"] = channels.T
    with atomic_path(path) as tmp:
        tmp.write_bytes(("\n".join(header + ["end_header"]) + "\n").encode() + rows.tobytes())


def info_text(scene: str, seq: str, first: int, last: int, pose: np.ndarray) -> str:
    """``cloud_bin_<k>.info.txt`` as 3DMatch's ``fuseSceneFragments.m`` writes it."""
    lines = [f"{scene}\t {seq}\t {first}\t {last}\t"]
    lines += ["\t ".join(f"{v:15.8e}" for v in row) + "\t" for row in pose]
    return "\n".join(lines) + "\n"


def pose_text(pose: np.ndarray) -> str:
    """A 4x4 pose in full precision (the 7-Scenes ``.pose.txt`` style)."""
    return "".join(" ".join(f"{v:.18e}" for v in row) + "\n" for row in np.asarray(pose, dtype=np.float64))


def data_folder(split: str) -> str:
    """Val fragments live under ``data/train`` (SPEC 2.1)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    return "test" if split == "test" else "train"


@dataclass
class FragmentFiles:
    """Where fragment ``index`` of ``scene`` goes under ``root`` (threedmatch layout)."""

    root: Path
    scene: str
    split: str
    index: int
    fmt: str = "npz"

    @property
    def points(self) -> Path:
        return self.root / "data" / data_folder(self.split) / self.scene / f"cloud_bin_{self.index}.{self.fmt}"

    @property
    def info(self) -> Path:
        return self.points.with_suffix(".info.txt")

    def view(self, seq: str, frame_id: int, suffix: str) -> Path:
        return self.root / "image" / self.scene / seq / f"frame-{frame_id:06d}.{suffix}"


def view_frame_ids(first: int, last: int) -> list[int]:
    """The views CoFF reads (SPEC 2.1): [first, last, middle]."""
    return [first, last, int((first + last) / 2)]


def views_exist(files: FragmentFiles, seq: str, frame_ids: Iterable[int]) -> bool:
    for fid in frame_ids:
        colors = [files.view(seq, fid, s) for s in ("color.png", "color.jpg")]
        if not any(c.is_file() for c in colors):
            return False
        if not (files.view(seq, fid, "depth.png").is_file() and files.view(seq, fid, "pose.txt").is_file()):
            return False
    return True


def fragment_done(files: FragmentFiles, seq: str, first: int, last: int) -> bool:
    """Complete iff views, point file and ``.info.txt`` (written last) all exist; each is atomic."""
    return files.info.is_file() and files.points.is_file() and views_exist(files, seq, view_frame_ids(first, last))


def write_points(files: FragmentFiles, xyz: np.ndarray, rgb: np.ndarray | None) -> None:
    if files.fmt == "npz":
        arrays = {"xyz": np.asarray(xyz, dtype=np.float32)}
        if rgb is not None:
            arrays["rgb"] = np.asarray(rgb, dtype=np.float32)
        write_npz(files.points, **arrays)
    elif files.fmt == "ply":
        write_ply(files.points, xyz, rgb)
    else:
        raise ValueError(f"fragment format must be 'npz' or 'ply', got {files.fmt!r}")


def _copy(src: Path, dst: Path) -> None:
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def write_depth_png(path: Path, depth_mm: np.ndarray) -> None:
    import cv2

    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), np.asarray(depth_mm, dtype=np.uint16)):
            raise OSError(f"{path}: cannot write the depth image")


def write_color_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8)[:, :, ::-1])):
            raise OSError(f"{path}: cannot write the colour image")


def copy_view(frame: Frame, seq: FrameSequence, files: FragmentFiles) -> None:
    """Copy one view into ``image/<scene>/<seq>/`` (depth re-encoded in millimetres when the source
    uses another unit, the pose written when it came from a trajectory file)."""
    fid = frame.frame_id
    ext = "color.jpg" if frame.color_file.suffix.lower() in (".jpg", ".jpeg") else "color.png"
    if not frame.color_file.is_file():
        raise FrameError(f"{frame.color_file}: colour image not found")
    _copy(frame.color_file, files.view(seq.name, fid, ext))
    if seq.depth_scale == 1000.0:
        _copy(frame.depth_file, files.view(seq.name, fid, "depth.png"))
    else:
        depth = read_depth(frame.depth_file, seq.depth_scale)
        write_depth_png(files.view(seq.name, fid, "depth.png"), np.clip(np.round(depth * 1000), 0, 65535))
    if frame.pose_file is not None:
        _copy(frame.pose_file, files.view(seq.name, fid, "pose.txt"))
    else:
        atomic_write_text(files.view(seq.name, fid, "pose.txt"), pose_text(frame.camera_to_world()))


def write_intrinsics(root: Path, scene: str, intrinsics: np.ndarray) -> None:
    path = root / "image" / scene / "camera-intrinsics.txt"
    text = "".join(" ".join(f"{v:.18e}" for v in row) + "\n" for row in np.asarray(intrinsics, dtype=np.float64))
    if not path.is_file() or path.read_text() != text:
        atomic_write_text(path, text)


# -------------------------------------------------------------------------------------------- build
@dataclass
class BuildSummary:
    """What ``build_fragments`` did: fragments written / skipped (index -> seconds or reason) and
    the pairs it wrote."""

    root: Path
    scene: str
    written: dict[int, float] = field(default_factory=dict)
    skipped: dict[int, str] = field(default_factory=dict)
    pairs: list[dict] = field(default_factory=list)


def build_fragment(plan: FragmentPlan, files: FragmentFiles, scene: str, recipe: FragmentRecipe,
                   depth_range: tuple[float, float] = (0.1, 5.0), progress: StepProgress | None = None) -> int:
    """Fuse, subsample and write one fragment (views, points, then ``.info.txt``); the number of
    points. ``progress(stage, frame, frames)`` is called per frame read and per frame of the fusion."""
    seq = plan.sequence
    frames = [seq.frames[i] for i in plan.frame_ids]
    base = frames[0].camera_to_world()
    base_inv = np.linalg.inv(base)
    depths, colors, poses = [], [] if recipe.color else None, []
    for f, frame in enumerate(frames):
        if progress is not None:
            progress("reading frame", f + 1, len(frames))
        if not frame.color_file.is_file():
            raise FrameError(f"{frame.color_file}: colour image not found")
        depth = read_depth(frame.depth_file, seq.depth_scale, depth_range)
        depths.append(depth)
        if colors is not None:
            colors.append(read_color(frame.color_file, depth.shape))
        poses.append(base_inv @ frame.camera_to_world())
    fused = fuse_tsdf(depths, seq.intrinsics, poses, recipe.tsdf, colors, progress)
    xyz, rgb = subsample(fused, recipe)
    if len(xyz) == 0:
        raise FrameError(f"{seq.folder}: fragment {plan.index} (frames {plan.first}..{plan.last}) has no surface point "
                         f"inside the TSDF volume; check the depth unit, the intrinsics and the volume origin")
    for fid in view_frame_ids(plan.first, plan.last):
        copy_view(seq.frames[fid], seq, files)
    write_points(files, xyz, rgb)
    atomic_write_text(files.info, info_text(scene, seq.name, plan.first, plan.last, base))
    return len(xyz)


def build_fragments(frames_dir: str | Path, out_dir: str | Path, *, scene: str | None = None, split: str = "test",
                    intrinsics: str | Path | None = None, depth_scale: float | None = None, layout: str = "auto",
                    recipe: FragmentRecipe = FragmentRecipe(), fmt: str = "npz", fragments: Iterable[int] | None = None,
                    overwrite: bool = False, planar: bool = False, progress: bool = True,
                    depth_range: tuple[float, float] = (0.1, 5.0)) -> BuildSummary:
    """Build the fragments of the RGB-D frames in ``frames_dir`` into ``out_dir`` (threedmatch
    layout, see the module docstring) and write the scene's pairs (``write_scene_metadata``).

    ``scene``: default the folder name (its parent's for a ``seq-*`` folder); ``fragments``: build
    only these indices; fragments already complete are skipped unless ``overwrite``. ``planar``:
    also score the pairs (SPEC 13) and write the planar subsets. ``progress``: lines on stderr, at most
    one every 2 s (``fragment 3/60 (cloud_bin_2): fusing frame 40/50``) and one per fragment built.
    """
    frames_dir, out_dir = Path(frames_dir), Path(out_dir)
    sequences = read_sequences(frames_dir, intrinsics, depth_scale, layout)
    if scene is None:
        scene = frames_dir.parent.name if frames_dir.name.startswith("seq-") else frames_dir.name
    for seq in sequences[1:]:
        if not np.allclose(seq.intrinsics, sequences[0].intrinsics):
            raise FrameError(f"{seq.folder}: its intrinsics differ from {sequences[0].folder}'s; a scene has one "
                             f"camera-intrinsics.txt")
    plans = plan_fragments(sequences, recipe.frames_per_fragment, warn=lambda m: warnings.warn(m, stacklevel=2))
    if fragments is not None:
        wanted = set(fragments)
        unknown = wanted - {p.index for p in plans}
        if unknown:
            raise FrameError(f"{frames_dir}: no complete frames for fragment(s) {sorted(unknown)}; it has "
                             f"{[p.index for p in plans]}")
        plans = [p for p in plans if p.index in wanted]
    if not plans:
        raise FrameError(f"{frames_dir}: no complete fragment of {recipe.frames_per_fragment} frames")
    summary = BuildSummary(out_dir, scene)
    write_intrinsics(out_dir, scene, sequences[0].intrinsics)
    todo = []
    for plan in plans:
        files = FragmentFiles(out_dir, scene, split, plan.index, fmt)
        if not overwrite and fragment_done(files, plan.sequence.name, plan.first, plan.last):
            summary.skipped[plan.index] = "exists"
        else:
            todo.append((plan, files))
    lines = ProgressLines(PROGRESS_INTERVAL) if progress else None
    if lines is not None:
        lines(f"scene {scene}: {len(todo)} fragment(s) to build, {len(summary.skipped)} complete (skipped)", force=True)
    for n, (plan, files) in enumerate(todo, 1):
        label = f"fragment {n}/{len(todo)} (cloud_bin_{plan.index})"
        step = None if lines is None else _labelled(lines, label)
        start = time.perf_counter()
        count = build_fragment(plan, files, scene, recipe, depth_range, step)
        summary.written[plan.index] = time.perf_counter() - start
        if lines is not None:
            lines(f"{label}: done, {count} points in {summary.written[plan.index]:.1f} s", force=True)
    step = None if lines is None else _labelled(lines, f"scene {scene}")
    summary.pairs = write_scene_metadata(out_dir, scene, split, fmt=fmt, planar=planar, progress=step)
    return summary


def _labelled(lines: ProgressLines, label: str) -> StepProgress:
    return lambda stage, done, total: lines(f"{label}: {stage} {done}/{total}")


# ------------------------------------------------------------------------------------ pairs, metadata
@dataclass(frozen=True)
class PairRules:
    """Which pairs are kept: 3DMatch ``overlap > high``; 3DLoMatch ``low <= overlap <= high``
    (train/val: every pair with ``overlap >= low``); planar subsets ``planar_score >= planar_threshold``
    (SPEC 13)."""

    low: float = 0.1
    high: float = 0.3
    planar_threshold: float = 0.7

    def benchmark(self, overlap: float) -> str | None:
        if overlap > self.high:
            return "3DMatch"
        if overlap >= self.low:
            return "3DLoMatch"
        return None


def read_fragment_points(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """xyz (and rgb, if stored) of a fragment written here (.npz or .ply)."""
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as archive:
            return archive["xyz"], (archive["rgb"] if "rgb" in archive.files else None)
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(path))
    return (np.asarray(cloud.points, dtype=np.float32),
            np.asarray(cloud.colors, dtype=np.float32) if cloud.has_colors() else None)


def read_info(path: Path) -> tuple[str, str, int, int]:
    """``<scene> <seq> <first> <last>`` from line 1 of a ``cloud_bin_<k>.info.txt``."""
    tokens = path.read_text().split("\n", 1)[0].split()
    try:
        return tokens[0], tokens[1], int(tokens[2]), int(tokens[3])
    except (IndexError, ValueError):
        raise FrameError(f"{path}: line 1 must be '<scene> <seq> <first frame> <last frame>', got {tokens}") from None


def _scene_fragments(root: Path, scene: str, split: str, fmt: str) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """{k: (xyz, first-frame pose)} of the scene's complete fragments; the pose from the first view's
    ``.pose.txt`` in ``image/`` (full precision)."""
    folder = root / "data" / data_folder(split) / scene
    out = {}
    for info in sorted(folder.glob("cloud_bin_*.info.txt")):
        k = int(info.name[len("cloud_bin_"):-len(".info.txt")])
        points = info.with_name(f"cloud_bin_{k}.{fmt}")
        if not points.is_file():
            continue
        _, seq, first, _ = read_info(info)
        out[k] = (read_fragment_points(points)[0], read_pose(root / "image" / scene / seq / f"frame-{first:06d}.pose.txt"))
    return dict(sorted(out.items()))


def _may_overlap(ref: np.ndarray, src: np.ndarray, transform: np.ndarray, radius: float) -> bool:
    """False when the bounding boxes (src's aligned, ref's grown by ``radius``) are apart or a cloud is empty."""
    if len(ref) == 0 or len(src) == 0:
        return False
    corners = np.array(np.meshgrid(*zip(src.min(axis=0), src.max(axis=0)))).reshape(3, -1).T
    box = corners @ transform[:3, :3].T + transform[:3, 3]
    return bool(np.all(box.max(axis=0) >= ref.min(axis=0) - radius) and np.all(box.min(axis=0) <= ref.max(axis=0) + radius))


def scene_pairs(fragments: dict[int, tuple[np.ndarray, np.ndarray]], rules: PairRules = PairRules(),
                planar: bool = False,
                progress: StepProgress | None = None) -> tuple[list[tuple[int, int, float]], list[dict]]:
    """All pairs ``i < j``: their overlaps (``gt_overlap.log``: the fraction of fragment-i points
    within 3.75 cm of the aligned fragment j) and, for those with ``overlap >= rules.low``, a record
    ``{i, j, transform (j -> i), overlap[, planar_score]}``. ``transform = inv(P_i) @ P_j``.
    ``progress(stage, pair, pairs)`` is called per pair."""
    from coff.data.planar import planar_score

    ids = sorted(fragments)
    overlaps, kept = [], []
    total = len(ids) * (len(ids) - 1) // 2
    for a, i in enumerate(ids):
        ref, pose_i = fragments[i]
        inv_i = np.linalg.inv(pose_i)
        for j in ids[a + 1:]:
            if progress is not None:
                progress("overlap of pair", len(overlaps) + 1, total)
            src, pose_j = fragments[j]
            transform = inv_i @ pose_j
            overlap = overlap_ratio(ref, src, transform) if _may_overlap(ref, src, transform, 0.0375) else 0.0
            overlaps.append((i, j, overlap))
            if overlap >= rules.low:
                record = {"i": i, "j": j, "transform": transform, "overlap": overlap}
                if planar:
                    record["planar_score"] = planar_score(ref, src, transform)
                kept.append(record)
    return overlaps, kept


def _pkl_entry(scene: str, split: str, pair: dict) -> dict:
    # GeoTransformer metadata: paths relative to data/, always spelt .pth (OFF swaps in .npz)
    folder = data_folder(split)
    entry = {"pcd0": f"{folder}/{scene}/cloud_bin_{pair['i']}.pth", "pcd1": f"{folder}/{scene}/cloud_bin_{pair['j']}.pth",
             "rotation": np.array(pair["transform"][:3, :3], dtype=np.float64),
             "translation": np.array(pair["transform"][:3, 3], dtype=np.float64),
             "overlap": float(pair["overlap"]), "scene_name": scene, "frag_id0": int(pair["i"]), "frag_id1": int(pair["j"])}
    if "planar_score" in pair:
        entry["planar_score"] = float(pair["planar_score"])
    return entry


def _write_pkl(path: Path, scenes: set[str], entries: list[dict]) -> None:
    """Replace the entries of ``scenes`` in a metadata pkl (others kept), sorted by (scene, frag ids)."""
    from coff.data.datasets.metadata import safe_unpickle  # lazy: the dataset package is heavy to import

    existing = []
    if path.is_file():  # refuses globals other than numpy arrays: a pickle can run code when loaded
        existing = [e for e in safe_unpickle(path) if e["scene_name"] not in scenes]
    merged = sorted(existing + entries, key=lambda e: (e["scene_name"], e["frag_id0"], e["frag_id1"]))
    with atomic_path(path) as tmp:
        tmp.write_bytes(pickle.dumps(merged, protocol=4))


def _write_splits(root: Path, scene_splits: dict[str, str]) -> None:
    """Put each scene into ``metadata/split/<split>_3dmatch.txt`` (and out of the other splits)."""
    for name in SPLITS:
        path = root / "metadata" / "split" / f"{name}_3dmatch.txt"
        scenes = set(path.read_text().split()) if path.is_file() else set()
        new = (scenes - set(scene_splits)) | {s for s, split in scene_splits.items() if split == name}
        if new != scenes or not path.is_file():
            atomic_write_text(path, "".join(f"{s}\n" for s in sorted(new)))


@dataclass
class SceneMetadata:
    """One scene's pairs (``pairs``: the records of ``scene_pairs``) and its metadata pkl entries
    (``entries``: pkl name -> GeoTransformer-format dicts)."""

    scene: str
    split: str
    pairs: list[dict]
    entries: dict[str, list[dict]]


def scene_metadata(root: str | Path, scene: str, split: str, *, fmt: str = "npz", rules: PairRules = PairRules(),
                   planar: bool = False, progress: StepProgress | None = None) -> SceneMetadata:
    """Compute the pairs of ``scene``'s fragments under ``root``; for the test split also write its
    benchmark folders: ``gt.log`` (header ``i j n``, ``n`` = highest fragment id + 1), ``gt.info``,
    ``gt_overlap.log`` (every pair). ``planar``: score every kept pair (``planar_score`` in its pkl
    entry) and write the planar subsets (``gt.log`` header ``i j <running count>``, ``gt.info`` as for
    the full benchmark; SPEC 2.1, 13). The pkls and split files are ``write_metadata``'s."""
    root = Path(root)
    fragments = _scene_fragments(root, scene, split, fmt)
    if not fragments:
        raise FrameError(f"{root / 'data' / data_folder(split) / scene}: no complete fragment")
    overlaps, pairs = scene_pairs(fragments, rules, planar, progress)
    if split != "test":
        return SceneMetadata(scene, split, pairs, {split: [_pkl_entry(scene, split, p) for p in pairs]})
    n = max(fragments) + 1
    subsets = {name: [p for p in pairs if rules.benchmark(p["overlap"]) == name] for name in BENCHMARKS}
    if planar:
        for name in BENCHMARKS:
            subsets[f"{name}_planar"] = [p for p in subsets[name] if p["planar_score"] >= rules.planar_threshold]
    for name, chosen in subsets.items():
        folder = root / "metadata" / "benchmarks" / name / scene
        infos = [information_matrix(fragments[p["i"]][0], fragments[p["j"]][0], p["transform"]) for p in chosen]
        counter = name.endswith("_planar")
        write_gt_log(folder / "gt.log", [LogEntry(p["i"], p["j"], c + 1 if counter else n, p["transform"])
                                         for c, p in enumerate(chosen)])
        write_gt_info(folder / "gt.info", [LogEntry(p["i"], p["j"], n, info) for p, info in zip(chosen, infos)])
        if not counter:
            write_overlap_log(folder / "gt_overlap.log", overlaps)
    return SceneMetadata(scene, split, pairs, {name: [_pkl_entry(scene, split, p) for p in chosen]
                                               for name, chosen in subsets.items()})


def write_metadata(root: str | Path, scenes: Sequence[SceneMetadata], names: Iterable[str] = ()) -> None:
    """Write the split files and metadata pkls for ``scenes`` (their entries replace theirs; other
    scenes' stay): ``train.pkl``, ``val.pkl``, ``3DMatch.pkl``, ``3DLoMatch.pkl`` (and the planar ones);
    the pkls in ``names`` are written even when they get no entry."""
    root = Path(root)
    _write_splits(root, {m.scene: m.split for m in scenes})
    names = sorted({name for m in scenes for name in m.entries} | set(names))
    written = {m.scene for m in scenes}
    for name in names:
        _write_pkl(root / "metadata" / f"{name}.pkl", written, [e for m in scenes for e in m.entries.get(name, [])])


def write_scene_metadata(root: str | Path, scene: str, split: str, *, fmt: str = "npz", rules: PairRules = PairRules(),
                         planar: bool = False, progress: StepProgress | None = None) -> list[dict]:
    """``scene_metadata`` and ``write_metadata`` for one scene; returns its kept pair records."""
    meta = scene_metadata(root, scene, split, fmt=fmt, rules=rules, planar=planar, progress=progress)
    write_metadata(root, [meta])
    return meta.pairs
