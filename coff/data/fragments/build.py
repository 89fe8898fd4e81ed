"""Planning and writing fragments: blocks of frames -> fragments (``plan_fragments``), the files of
one fragment in the threedmatch layout (points, ``.info.txt``, views, intrinsics), and
``build_fragments``, which builds a scene's fragments and then writes its pairs (``pairs``)."""

from __future__ import annotations

import shutil
import time
import warnings
import zipfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coff.data.fragments.frames import Frame, FrameError, FrameSequence, read_color, read_depth, read_sequences
from coff.data.fragments.fusion import FragmentRecipe, fuse_tsdf, subsample
from coff.data.fragments.pairs import data_folder, write_scene_metadata
from coff.data.fragments.progress import ProgressLines, StepProgress
from coff.utils.atomic import atomic_path, atomic_write_text

PROGRESS_INTERVAL = 2.0  # seconds between progress lines of build_fragments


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
    layout, see the package docstring) and write the scene's pairs (``write_scene_metadata``).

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
