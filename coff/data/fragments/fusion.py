"""TSDF fusion of a fragment's depth images (3DMatch's arithmetic, see the package docstring), the
final subsampling of its surface voxels, and the recipes that set both (SPEC 2.4b)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from coff.data.fragments.progress import StepProgress

_CHUNK = 1 << 17  # voxels (or samples) per step of the fusion loops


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
