"""Cameras of a fragment's RGB-D views: intrinsics, camera-to-world poses, image files (SPEC 1, 5.2-5.3).

A fragment's points live in its own frame; ``FragmentViews.to_camera`` maps them into the camera of
view ``v``. For 3DMatch and ScanNet++ the fragment frame *is* the first view's camera, and the
official code uses the points unchanged for that view (no round trip through the world frame).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class CameraError(ValueError):
    """Camera data that cannot be used; the message names the file or field and the problem."""


def _matrix(value, shape: tuple[int, int], what: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CameraError(f"{what}: not a numeric matrix ({exc})") from None
    if m.shape != shape:
        raise CameraError(f"{what}: expected a {shape[0]}x{shape[1]} matrix, got shape {m.shape}")
    if not np.isfinite(m).all():
        raise CameraError(f"{what}: contains NaN or infinite values")
    return m


def check_rigid(transform: np.ndarray, what: str, tolerance: float = 1e-3) -> None:
    """A CameraError unless ``transform`` (4x4) is a rigid motion: last row [0, 0, 0, 1], rotation
    orthonormal within ``tolerance`` with determinant +1."""
    if not np.allclose(transform[3], [0, 0, 0, 1]):
        raise CameraError(f"{what}'s last row must be [0, 0, 0, 1], got {transform[3].tolist()}")
    rotation = transform[:3, :3]
    error = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    if error > tolerance or np.linalg.det(rotation) <= 0:
        raise CameraError(f"{what}: the rotation is not orthonormal with determinant +1 (|R^T R - I| = {error:.3g}, "
                          f"det {np.linalg.det(rotation):.3g}; tolerance {tolerance:g}): a pose must be a rigid motion")


def adjusted_intrinsics(intrinsics: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]) -> np.ndarray:
    """Intrinsics for an image resized from ``from_size`` to ``to_size`` (both (width, height)), by the
    official rule (SPEC 5.2): focal lengths scale with the size, principal points with (size - 1)."""
    (w0, h0), (w1, h1) = from_size, to_size
    k = np.array(intrinsics, dtype=np.float64, copy=True)
    k[0, 0] *= w1 / w0
    k[1, 1] *= h1 / h0
    k[0, 2] *= (w1 - 1) / (w0 - 1)
    k[1, 2] *= (h1 - 1) / (h0 - 1)
    return k


@dataclass
class Camera:
    """One RGB-D view: pinhole ``intrinsics`` (3x3) for images of ``width`` x ``height`` pixels, the
    ``camera_to_world`` pose (4x4, ``p_world = R p_cam + t``), and where its images are."""

    intrinsics: np.ndarray
    camera_to_world: np.ndarray
    width: int
    height: int
    color_path: Path | None = None
    depth_path: Path | None = None
    frame_id: int | None = None
    depth_scale: float = 1000.0  # depth image units per metre
    depth_size: tuple[int, int] | None = None  # (width, height) of the depth image when not the colour size

    def __post_init__(self):
        name = f"camera of frame {self.frame_id}" if self.frame_id is not None else "camera"
        self.intrinsics = _matrix(self.intrinsics, (3, 3), f"{name}: intrinsics")
        self.camera_to_world = _matrix(self.camera_to_world, (4, 4), f"{name}: camera_to_world")
        if int(self.width) <= 1 or int(self.height) <= 1:
            raise CameraError(f"{name}: image size must be at least 2x2, got {self.width}x{self.height}")
        self.width, self.height = int(self.width), int(self.height)
        check_rigid(self.camera_to_world, f"{name}: camera_to_world")
        k = self.intrinsics
        if not (k[0, 0] > 0 and k[1, 1] > 0):
            raise CameraError(f"{name}: intrinsics need focal lengths fx, fy > 0, got fx={k[0, 0]:g}, fy={k[1, 1]:g}")
        if not np.allclose(k[2], [0, 0, 1]) or k[1, 0] != 0:
            raise CameraError(f"{name}: intrinsics must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {k.tolist()}")
        if not (0 <= k[0, 2] <= self.width and 0 <= k[1, 2] <= self.height):
            raise CameraError(f"{name}: the principal point ({k[0, 2]:g}, {k[1, 2]:g}) is outside the "
                              f"{self.width}x{self.height} image")
        if self.depth_size is not None:
            self.depth_size = (int(self.depth_size[0]), int(self.depth_size[1]))

    @property
    def size(self) -> tuple[int, int]:
        return self.width, self.height

    def intrinsics_at(self, width: int, height: int) -> np.ndarray:
        return adjusted_intrinsics(self.intrinsics, self.size, (width, height))

    def read_color(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        return _read_image(self.color_path, "colour", self, channels=3)

    def read_depth(self) -> np.ndarray:
        """(H, W) float32 metres (0 where the sensor gave nothing)."""
        raw = _read_image(self.depth_path, "depth", self, channels=1, size=self.depth_size)
        return raw.astype(np.float32) / np.float32(self.depth_scale)


def _read_image(path: Path | None, kind: str, camera: Camera, channels: int,
                size: tuple[int, int] | None = None) -> np.ndarray:
    """Decoded with Pillow, as the official code does (OpenCV decodes the 7-Scenes JPEGs identically)."""
    from PIL import Image

    if path is None:
        raise CameraError(f"camera of frame {camera.frame_id}: no {kind} image file")
    if not Path(path).is_file():
        raise CameraError(f"{path}: {kind} image not found")
    try:
        with Image.open(path) as file:
            image = np.asarray(file.convert("RGB") if channels == 3 else file)
    except OSError as exc:
        raise CameraError(f"{path}: cannot be read as an image ({exc})") from None
    if channels == 1 and image.ndim != 2:
        raise CameraError(f"{path}: a depth image must have one channel, got shape {image.shape}")
    width, height = size or camera.size
    if image.shape[:2] != (height, width):
        raise CameraError(f"{path}: {kind} image is {image.shape[1]}x{image.shape[0]} but the camera expects "
                          f"{width}x{height}")
    return image


@dataclass
class FragmentViews:
    """The views of one fragment, in the order the pipeline uses them, and how the fragment frame
    sits in the world (``fragment_to_world``, 4x4).

    ``first_view_is_fragment_frame``: the fragment is expressed in view 0's camera frame (3DMatch,
    ScanNet++), so view 0 takes the points as they are (SPEC 5.3).
    """

    cameras: list[Camera]
    fragment_to_world: np.ndarray | None = None
    first_view_is_fragment_frame: bool = True
    frame_ids: list[int] = field(default_factory=list)

    def __post_init__(self):
        if not self.cameras:
            raise CameraError("a fragment needs at least one camera view")
        if self.fragment_to_world is None:
            self.fragment_to_world = self.cameras[0].camera_to_world
        self.fragment_to_world = _matrix(self.fragment_to_world, (4, 4), "fragment_to_world")
        check_rigid(self.fragment_to_world, "fragment_to_world")

    def __len__(self) -> int:
        return len(self.cameras)

    def to_camera(self, points: np.ndarray, view: int) -> np.ndarray:
        """``points`` (N, 3) of the fragment in view ``view``'s camera frame. The identity view returns
        the input array itself (its dtype kept); other views are computed in float64 as
        ``R_v^T (R_f p + t_f - t_v)``."""
        if view == 0 and self.first_view_is_fragment_frame:
            return points
        pose = self.cameras[view].camera_to_world
        world = np.asarray(points, dtype=np.float64) @ self.fragment_to_world[:3, :3].T + self.fragment_to_world[:3, 3]
        return (world - pose[:3, 3]) @ pose[:3, :3]

    def camera_positions(self) -> np.ndarray:
        """(V, 3) camera centres in the fragment frame (for ``view_order: by_camera_distance``)."""
        world_to_fragment = np.linalg.inv(self.fragment_to_world)
        centres = np.stack([c.camera_to_world[:3, 3] for c in self.cameras])
        return centres @ world_to_fragment[:3, :3].T + world_to_fragment[:3, 3]

    def shifted(self, offset: np.ndarray) -> FragmentViews:
        """The same views for the fragment's points moved by ``-offset`` (a local frame, ``p - offset``)."""
        move = np.eye(4)
        move[:3, 3] = np.asarray(offset, dtype=np.float64)
        return FragmentViews(self.cameras, self.fragment_to_world @ move, False, list(self.frame_ids))

    def reordered(self, order: list[int]) -> FragmentViews:
        """The same views in another order (view 0 stays the fragment frame only if it stays first)."""
        return FragmentViews([self.cameras[i] for i in order], self.fragment_to_world,
                             self.first_view_is_fragment_frame and order[0] == 0,
                             [self.frame_ids[i] for i in order] if self.frame_ids else [])

    # ----------------------------------------------------------------------------------------- loading
    @classmethod
    def from_3dmatch_frames(cls, frames_dir: str | Path, frame_ids: list[int], intrinsics_file: str | Path,
                            width: int = 640, height: int = 480) -> FragmentViews:
        """Views from a 3DMatch/7-Scenes folder of ``frame-XXXXXX.{color.png|color.jpg,depth.png,pose.txt}``.

        ``frame_ids`` in view order; the fragment frame is the first one's camera. The colour format is
        decided from the first frame (``.png`` first, else ``.jpg``) and applied to all, as OFF does.
        """
        frames_dir = Path(frames_dir)
        intrinsics = load_matrix(intrinsics_file, (3, 3))
        first = frames_dir / f"frame-{frame_ids[0]:06d}.color.png"
        color_ext = ".color.png" if first.is_file() else ".color.jpg"
        cameras = []
        for fid in frame_ids:
            stem = frames_dir / f"frame-{fid:06d}"
            pose_file = Path(f"{stem}.pose.txt")
            if not pose_file.is_file():
                raise CameraError(f"{pose_file}: pose file not found (every view needs its camera-to-world pose)")
            cameras.append(Camera(intrinsics, load_matrix(pose_file, (4, 4)), width, height,
                                  Path(f"{stem}{color_ext}"), Path(f"{stem}.depth.png"), fid))
        return cls(cameras, frame_ids=list(frame_ids))

    @classmethod
    def from_json(cls, path: str | Path) -> FragmentViews:
        """Views from a plain JSON file::

            {"intrinsics": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "width": 640, "height": 480,
             "depth_scale": 1000,
             "views": [{"color": "a.png", "depth": "a_depth.png", "camera_to_world": [[...], ...]}, ...],
             "fragment_to_world": [[...], ...]}

        ``intrinsics``/``width``/``height``/``depth_scale`` may also be given per view; image paths are
        relative to the JSON file; ``fragment_to_world`` defaults to the first view's pose (the
        fragment is in that camera's frame).
        """
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise CameraError(f"{path}: camera file not found") from None
        except json.JSONDecodeError as exc:
            raise CameraError(f"{path}: not valid JSON ({exc})") from None
        views = data.get("views")
        if not isinstance(views, list) or not views:
            raise CameraError(f"{path}: needs a non-empty list 'views'")
        cameras = []
        for i, view in enumerate(views):
            where = f"{path}: views[{i}]"

            def field_(name, default=None):
                value = view.get(name, data.get(name, default))
                if value is None:
                    raise CameraError(f"{where}: missing '{name}'")
                return value

            try:
                cameras.append(Camera(
                    _matrix(field_("intrinsics"), (3, 3), f"{where}.intrinsics"),
                    _matrix(field_("camera_to_world"), (4, 4), f"{where}.camera_to_world"),
                    int(field_("width")), int(field_("height")),
                    path.parent / view["color"] if view.get("color") else None,
                    path.parent / view["depth"] if view.get("depth") else None,
                    view.get("frame_id", i), float(field_("depth_scale", 1000.0)),
                ))
            except CameraError as exc:
                raise CameraError(f"{where}: {exc}") from None
            _check_image_sizes(cameras[-1], where)
        fragment_to_world = data.get("fragment_to_world")
        return cls(cameras, fragment_to_world, first_view_is_fragment_frame=fragment_to_world is None,
                   frame_ids=[c.frame_id for c in cameras])


def _check_image_sizes(camera: Camera, where: str) -> None:
    """Fail now, not after the model loaded, on a missing image or one whose size differs from the
    camera's (Pillow reads only the header)."""
    from PIL import Image

    for path, kind in ((camera.color_path, "colour"), (camera.depth_path, "depth")):
        if path is None:
            continue
        if not Path(path).is_file():
            raise CameraError(f"{where}: {kind} image {path} not found")
        try:
            with Image.open(path) as image:
                size = image.size
        except OSError as exc:
            raise CameraError(f"{where}: {path} cannot be read as an image ({exc})") from None
        if size != camera.size:
            raise CameraError(f"{where}: {kind} image {path} is {size[0]}x{size[1]} but the JSON says "
                              f"{camera.width}x{camera.height}")


def load_matrix(path: str | Path, shape: tuple[int, int]) -> np.ndarray:
    """A whitespace-separated numeric matrix of ``shape`` from ``path``, or a CameraError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise CameraError(f"{path}: not found")
    try:
        values = np.loadtxt(path, dtype=np.float64)
    except ValueError as exc:
        raise CameraError(f"{path}: not a whitespace-separated numeric matrix ({exc})") from None
    return _matrix(values, shape, str(path))
