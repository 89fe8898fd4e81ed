"""RGB-D rendering of a synthetic scene with Open3D's ``RaycastingScene`` (headless, CPU).

Per pixel: a ray through the pixel centre (``K^-1 [u, v, 1]``, so ``t_hit`` is the z-depth), the hit
triangle's texture frame gives ``(s, t)`` and the radiance baked into the ``TextureAtlas`` (albedo
under static Lambert lighting: ambient, a sun-like light and the scene's point lights, no shadows);
then a per-frame exposure and white balance, vignetting, gamma 2 and colour noise. Depth follows a Kinect-v1-like
sensor (``SensorModel``): axial noise growing with depth, missing pixels at grazing angles and at
random, a 0.4-5 m range, millimetre quantisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coff.data.synthetic.scenes import Scene, TextureAtlas


@dataclass(frozen=True)
class SensorModel:
    """Depth: ``sigma(z) = a + b (z - 0.4)^2`` m (Nguyen et al. 2012, Kinect v1 axial noise);
    missing beyond ``max_angle`` degrees between ray and surface normal, and with probability
    ``dropout + grazing_dropout * ((angle - 60) / (max_angle - 60))^2`` above 60 degrees; valid within
    ``[min_depth, max_depth]``. Colour: linear gain ``exposure`` (times the per-frame drift; keeps
    lit pale walls below saturation), Gaussian noise of ``color_noise`` (0-1 scale) plus shot
    noise ``shot_noise * value`` (on the gamma-encoded value, i.e. the square root of the linear one)."""

    noise_a: float = 0.0012
    noise_b: float = 0.0019
    max_angle: float = 80.0
    dropout: float = 0.01
    grazing_dropout: float = 0.5
    min_depth: float = 0.4
    max_depth: float = 5.0
    color_noise: float = 0.008
    shot_noise: float = 0.01
    exposure: float = 0.35


def scaled_intrinsics(width: int, height: int, focal_640: float = 585.0) -> np.ndarray:
    """3DMatch's camera (f = 585 at 640x480, principal point at the centre) at another size."""
    f = focal_640 * width / 640.0
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


class Renderer:
    """Renders ``scene`` (textures baked at ``texel`` metres)."""

    def __init__(self, scene: Scene, texel: float, sensor: SensorModel = SensorModel()):
        import open3d as o3d

        self.scene = scene
        self.sensor = sensor
        self.atlas = TextureAtlas.bake(scene, texel)
        self.raycaster = o3d.t.geometry.RaycastingScene()
        self.raycaster.add_triangles(o3d.core.Tensor(scene.vertices), o3d.core.Tensor(scene.triangles))
        self.origin = np.stack([p.origin for p in scene.patches]).astype(np.float32)
        self.axis_s = np.stack([p.axis_s for p in scene.patches]).astype(np.float32)
        self.axis_t = np.stack([p.axis_t for p in scene.patches]).astype(np.float32)
        self._ray_cache: dict = {}

    def _rays(self, intrinsics: np.ndarray, width: int, height: int) -> np.ndarray:
        key = (width, height, *np.asarray(intrinsics).ravel().tolist())
        if key not in self._ray_cache:
            fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
            u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
            rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1).reshape(-1, 3)
            vignette = (1 - 0.125 * (((u - cx) / cx) ** 2 + ((v - cy) / cy) ** 2)).reshape(-1, 1)
            self._ray_cache[key] = rays, vignette.astype(np.float32)
        return self._ray_cache[key]

    def render(self, camera_to_world: np.ndarray, intrinsics: np.ndarray, width: int, height: int,
               rng: np.random.Generator, exposure: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """(colour (H, W, 3) uint8 RGB, depth (H, W) uint16 millimetres, 0 = missing)."""
        import open3d as o3d

        rays_cam, vignette = self._rays(intrinsics, width, height)
        rot, centre = camera_to_world[:3, :3], camera_to_world[:3, 3].astype(np.float32)
        dirs = (rays_cam @ rot.T).astype(np.float32)
        rays = np.concatenate([np.broadcast_to(centre, dirs.shape), dirs], 1)
        hit = self.raycaster.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays)))
        depth = hit["t_hit"].numpy()
        index = np.nonzero(np.isfinite(depth))[0]
        prim = hit["primitive_ids"].numpy()[index].astype(np.int64)
        normal = hit["primitive_normals"].numpy()[index]
        d = dirs[index]
        points = centre + depth[index, None] * d
        patch = self.scene.triangle_patch[prim]
        rel = points - self.origin[patch]
        s = np.einsum("ij,ij->i", rel, self.axis_s[patch])
        t = np.einsum("ij,ij->i", rel, self.axis_t[patch])
        radiance = self.atlas.lookup(patch, s, t)
        facing = np.einsum("ij,ij->i", normal, d) / np.sqrt(np.einsum("ij,ij->i", d, d))
        gain = (self.sensor.exposure * exposure * (1.0 + rng.normal(0.0, 0.02, 3))).astype(np.float32)  # and white balance
        linear = np.zeros((width * height, 3), dtype=np.float32)
        linear[index] = radiance * gain
        color = np.sqrt(np.clip(linear * vignette, 0, 1))  # gamma 2
        sensor = self.sensor
        color += rng.standard_normal(color.shape, dtype=np.float32) * (sensor.color_noise + sensor.shot_noise * color)
        rgb = np.clip(color * 255 + 0.5, 0, 255).astype(np.uint8).reshape(height, width, 3)

        z = depth[index].astype(np.float64)
        z += (sensor.noise_a + sensor.noise_b * (z - 0.4) ** 2) * rng.standard_normal(len(z))
        angle = np.degrees(np.arccos(np.clip(np.abs(facing), 0, 1)))
        drop = sensor.dropout + sensor.grazing_dropout * np.clip((angle - 60) / (sensor.max_angle - 60), 0, 1) ** 2
        keep = (rng.uniform(size=len(z)) >= drop) & (angle < sensor.max_angle)
        keep &= (z >= sensor.min_depth) & (z <= sensor.max_depth)
        depth_mm = np.zeros(width * height, dtype=np.uint16)
        depth_mm[index[keep]] = np.round(z[keep] * 1000).astype(np.uint16)
        return rgb, depth_mm.reshape(height, width)
