"""Synthetic indoor scenes whose geometry is ambiguous and whose texture is not.

Large planes (floors, ceilings, long walls) carry unique procedural textures (``textures``); boxes
stand against the walls; identical objects (lamps, pillars, door frames, ceiling lights) repeat at
regular spacing, like the repeated lamps of the CoFF paper's Figure 1. World frame: metres, z up.

Every surface is a set of triangles sharing a texture frame (a ``Patch``: origin, two unit axes and
the (s, t) range it covers); the textures are baked into one flat texel atlas (``TextureAtlas``) so
that rendering looks them up in one vectorised step.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from coff.data.synthetic.textures import Material, random_material, random_poster

KINDS = ("room", "corridor", "hall")


@dataclass
class Patch:
    """A texture frame: ``s = (p - origin) . axis_s``, ``t = (p - origin) . axis_t`` over
    ``[s0, s1] x [t0, t1]``, textured by ``materials[material]``; ``normal``: the side cameras see."""

    origin: np.ndarray
    axis_s: np.ndarray
    axis_t: np.ndarray
    s_range: tuple[float, float]
    t_range: tuple[float, float]
    material: int
    normal: np.ndarray


@dataclass
class Light:
    """A point light at ``position`` with ``intensity`` (falls off as 1 / (1 + (d / reach)^2))."""

    position: np.ndarray
    intensity: float
    reach: float = 2.5


@dataclass
class Scene:
    """Triangles with a patch per triangle, the materials, the lighting and how a camera may move
    (``kind``-specific ``layout``: room/hall box ``size`` and ``pillars``, corridor ``length``/``width``)."""

    kind: str
    vertices: np.ndarray  # (V, 3) float32
    triangles: np.ndarray  # (T, 3) uint32
    triangle_patch: np.ndarray  # (T,) int64
    patches: list[Patch]
    materials: list[Material]
    lights: list[Light]
    sun: np.ndarray  # unit direction towards the sun-like light
    ambient: float
    layout: dict = field(default_factory=dict)


class SceneBuilder:
    def __init__(self):
        self.vertices: list[np.ndarray] = []
        self.triangles: list[np.ndarray] = []
        self.triangle_patch: list[int] = []
        self.patches: list[Patch] = []
        self.materials: list[Material] = []
        self.lights: list[Light] = []
        self._count = 0

    def material(self, material: Material) -> int:
        self.materials.append(material)
        return len(self.materials) - 1

    def _add(self, corners: np.ndarray, tris: list[tuple[int, int, int]], patch: int) -> None:
        self.vertices.append(np.asarray(corners, dtype=np.float64))
        for tri in tris:
            self.triangles.append(np.array(tri) + self._count)
            self.triangle_patch.append(patch)
        self._count += len(corners)

    def quad(self, origin, edge_s, edge_t, material: int, s_offset: float = 0.0, inward: bool = False) -> int:
        """The rectangle ``origin + a * edge_s + b * edge_t`` (a, b in [0, 1]), seen from the side of
        ``edge_s x edge_t`` (the other side if ``inward``); its texture frame runs along the edges (s
        starting at ``s_offset``)."""
        origin, edge_s, edge_t = (np.asarray(v, dtype=np.float64) for v in (origin, edge_s, edge_t))
        ls, lt = np.linalg.norm(edge_s), np.linalg.norm(edge_t)
        axis_s, axis_t = edge_s / ls, edge_t / lt
        normal = np.cross(axis_s, axis_t) * (-1 if inward else 1)
        self.patches.append(Patch(origin - s_offset * axis_s, axis_s, axis_t, (s_offset, s_offset + ls), (0.0, lt),
                                  material, normal))
        corners = np.stack([origin, origin + edge_s, origin + edge_s + edge_t, origin + edge_t])
        self._add(corners, [(0, 1, 2), (0, 2, 3)], len(self.patches) - 1)
        return len(self.patches) - 1

    def box(self, corner, size, material: int, yaw: float = 0.0, faces: str = "all") -> None:
        """An axis-aligned box (before ``yaw`` about its corner) of ``size`` (dx, dy, dz) from ``corner``;
        ``faces="sides"`` leaves out top and bottom, ``"no_bottom"`` the bottom."""
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        corner = np.asarray(corner, dtype=np.float64)
        ex, ey, ez = (rot @ (np.eye(3)[i] * size[i]) for i in range(3))
        sides = [(corner, ex, ez), (corner + ex, ey, ez), (corner + ex + ey, -ex, ez), (corner + ey, -ey, ez)]
        offset = 0.0
        for origin, es, et in sides:  # the texture runs on around the box
            self.quad(origin, es, et, material, s_offset=offset)
            offset += np.linalg.norm(es)
        if faces in ("all", "no_bottom"):
            self.quad(corner + ez, ex, ey, material)
        if faces == "all":
            self.quad(corner, ey, ex, material)

    def cylinder(self, base, radius: float, height: float, material: int, segments: int = 16, caps: bool = True) -> None:
        base = np.asarray(base, dtype=np.float64)
        angles = np.linspace(0, 2 * np.pi, segments + 1)
        ring = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], 1) * radius
        offset = 0.0
        for k in range(segments):
            edge = ring[k + 1] - ring[k]
            self.quad(base + ring[k], edge, (0, 0, height), material, s_offset=offset)
            offset += np.linalg.norm(edge)
        if caps:
            for z, order in ((height, 1), (0.0, -1)):
                self.patches.append(Patch(base + (0, 0, z), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]),
                                          (-radius, radius), (-radius, radius), material, np.array([0, 0, order * 1.0])))
                corners = np.concatenate([[base + (0, 0, z)], base + (0, 0, z) + ring[:-1]])
                tris = [(0, 1 + k, 1 + (k + 1) % segments)[::order] for k in range(segments)]
                self._add(corners, tris, len(self.patches) - 1)

    def light(self, position, intensity: float, reach: float = 2.5) -> None:
        self.lights.append(Light(np.asarray(position, dtype=np.float64), intensity, reach))

    def build(self, kind: str, rng: np.random.Generator, layout: dict) -> Scene:
        azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 1.2)
        sun = np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation), np.sin(elevation)])
        return Scene(kind, np.concatenate(self.vertices).astype(np.float32), np.stack(self.triangles).astype(np.uint32),
                     np.array(self.triangle_patch, dtype=np.int64), self.patches, self.materials, self.lights, sun,
                     float(rng.uniform(0.35, 0.5)), layout)


def _posters(rng: np.random.Generator, material: Material, length: float, height: float, count: int,
             s_offset: float = 0.0) -> None:
    """Up to ``count`` non-overlapping posters on a wall of ``length`` x ``height``."""
    placed: list[tuple[float, float, float, float]] = []
    for _ in range(8 * count):
        if len(placed) == count:
            break
        w, h = rng.uniform(0.4, 1.2), rng.uniform(0.4, 1.0)
        if w > length - 0.4 or h > height - 1.0:
            continue
        s0, t0 = rng.uniform(0.2, length - w - 0.2), rng.uniform(0.7, max(0.71, min(2.3, height - 0.2) - h))
        if all(s0 + w < a or a + c < s0 or t0 + h < b or b + d < t0 for a, b, c, d in placed):
            placed.append((s0, t0, w, h))
            material.posters.append(random_poster(rng, s_offset + s0, t0, w, h))


def _room_shell(b: SceneBuilder, rng: np.random.Generator, size: tuple[float, float, float], posters: int) -> None:
    """Floor, ceiling and four inward-facing walls of a box room from (0, 0, 0) to ``size``."""
    w, d, h = size
    b.quad((0, 0, 0), (w, 0, 0), (0, d, 0), b.material(random_material(rng, str(rng.choice(["wood", "tiles", "carpet"])))))
    b.quad((0, 0, h), (0, d, 0), (w, 0, 0), b.material(random_material(rng, "plaster", light=True)))
    walls = [((0, 0, 0), (w, 0, 0)), ((w, 0, 0), (0, d, 0)), ((w, d, 0), (-w, 0, 0)), ((0, d, 0), (0, -d, 0))]
    for origin, edge in walls:
        kind = str(rng.choice(["plaster", "plaster", "tiles", "pattern", "wood"]))
        material = random_material(rng, kind, light=kind == "plaster")
        length = float(np.linalg.norm(edge))
        _posters(rng, material, length, h, int(rng.integers(1, posters + 1)))
        b.quad(origin, edge, (0, 0, h), b.material(material), inward=True)


def _wall_frame(size: tuple[float, float, float], wall: int, along: float, inset: float):
    """(point, inward normal, wall direction) of a spot ``along`` metres on wall ``wall`` (0..3, the
    order of ``_room_shell``), ``inset`` metres into the room."""
    w, d, _ = size
    frames = [((along, 0), (0, 1), (1, 0)), ((w, along), (-1, 0), (0, 1)),
              ((w - along, d), (0, -1), (-1, 0)), ((0, d - along), (1, 0), (0, -1))]
    (x, y), n, e = frames[wall]
    return np.array([x + n[0] * inset, y + n[1] * inset]), np.array(n, float), np.array(e, float)


def _furniture(b: SceneBuilder, rng: np.random.Generator, size, count: int) -> None:
    """Boxes against the walls (some with a smaller box on top)."""
    w, d, _ = size
    for _ in range(count):
        wall = int(rng.integers(4))
        length = w if wall % 2 == 0 else d
        bw, bd, bh = rng.uniform(0.4, 1.4), rng.uniform(0.3, 0.7), rng.uniform(0.3, 1.2)
        if bw > length - 1.0:
            continue
        spot, normal, edge = _wall_frame(size, wall, rng.uniform(0.3, length - bw - 0.3), 0.02)
        yaw = np.arctan2(edge[1], edge[0])
        material = b.material(random_material(rng, str(rng.choice(["wood", "pattern", "metal", "plaster"]))))
        b.box((*spot, 0.0), (bw, bd, bh), material, yaw=yaw, faces="no_bottom")
        if rng.uniform() < 0.4:
            sw, sd, sh = bw * rng.uniform(0.3, 0.6), bd * rng.uniform(0.4, 0.9), rng.uniform(0.1, 0.4)
            top = spot + edge * rng.uniform(0, bw - sw) + normal * 0.02
            b.box((*top, bh), (sw, sd, sh), b.material(random_material(rng)), yaw=yaw, faces="no_bottom")


def _lamp(b: SceneBuilder, xy, materials: tuple[int, int], height: float) -> None:
    """A floor lamp: a disc base, a pole and a cylindrical shade (identical for identical arguments)."""
    x, y = xy
    base, shade = materials
    b.cylinder((x, y, 0.0), 0.16, 0.03, base)
    b.cylinder((x, y, 0.03), 0.015, height - 0.3, base, segments=8, caps=False)
    b.cylinder((x, y, height - 0.3), 0.2, 0.28, shade)
    b.light((x, y, height - 0.15), 0.5)


def _repeated_lamps(b: SceneBuilder, rng: np.random.Generator, size, count: int) -> None:
    """``count`` identical lamps at equal spacing along one wall, symmetric about its middle."""
    w, d, _ = size
    wall = int(rng.integers(4))
    length = w if wall % 2 == 0 else d
    spacing = min(1.4, (length - 1.0) / max(count - 1, 1))
    materials = (b.material(random_material(rng, "metal")), b.material(random_material(rng, "plaster", light=True)))
    height = float(rng.uniform(1.4, 1.8))
    for k in range(count):
        spot, _, _ = _wall_frame(size, wall, length / 2 + (k - (count - 1) / 2) * spacing, 0.35)
        _lamp(b, spot, materials, height)


def make_room(rng: np.random.Generator, small: bool = False) -> Scene:
    """A box room (4-7 m, 2.5-3.2 m high; ``small``: 3.2-4.2 m) with furniture, posters and a row of identical lamps."""
    b = SceneBuilder()
    span = (3.2, 4.2) if small else (4.0, 7.0)
    size = (float(rng.uniform(*span)), float(rng.uniform(*span)), float(rng.uniform(2.5, 3.2)))
    _room_shell(b, rng, size, posters=3)
    _furniture(b, rng, size, int(rng.integers(2, 6)))
    _repeated_lamps(b, rng, size, int(rng.integers(3, 6)))
    b.light((size[0] / 2, size[1] / 2, size[2] - 0.1), 1.0, reach=4.0)
    return b.build("room", rng, {"size": size, "pillars": []})


def make_hall(rng: np.random.Generator) -> Scene:
    """A large hall (8-12 x 6-9 m, 3-4 m high) with a symmetric row of identical pillars."""
    b = SceneBuilder()
    size = (float(rng.uniform(8.0, 12.0)), float(rng.uniform(6.0, 9.0)), float(rng.uniform(3.0, 4.0)))
    w, d, h = size
    _room_shell(b, rng, size, posters=4)
    _furniture(b, rng, size, int(rng.integers(3, 7)))
    pillar = b.material(random_material(rng, str(rng.choice(["plaster", "tiles", "metal"]))))
    count, side = int(rng.integers(3, 6)), float(rng.uniform(0.3, 0.5))
    round_pillars = rng.uniform() < 0.5
    pillars = []
    for k in range(count):
        x = w * (k + 1) / (count + 1)
        pillars.append((x, d / 2))
        if round_pillars:
            b.cylinder((x, d / 2, 0.0), side / 2, h, pillar, segments=20, caps=False)
        else:
            b.box((x - side / 2, d / 2 - side / 2, 0.0), (side, side, h), pillar, faces="sides")
    for k in range(count + 1):
        b.light((w * (k + 0.5) / (count + 1), d / 2, h - 0.1), 0.8, reach=4.0)
    return b.build("hall", rng, {"size": size, "pillars": pillars, "pillar_radius": side / 2 * 1.5})


def make_corridor(rng: np.random.Generator) -> Scene:
    """A long corridor (10-18 m x 1.8-2.6 m) with identical door frames and ceiling lights at a fixed
    spacing on both sides."""
    b = SceneBuilder()
    length, width, h = float(rng.uniform(10.0, 18.0)), float(rng.uniform(1.8, 2.6)), float(rng.uniform(2.4, 3.0))
    size = (length, width, h)
    _room_shell(b, rng, size, posters=int(length // 2))
    frame = b.material(random_material(rng, str(rng.choice(["wood", "metal"]))))
    spacing = float(rng.uniform(2.5, 4.0))
    door_w, door_h = float(rng.uniform(0.8, 1.0)), float(rng.uniform(2.0, min(2.2, h - 0.2)))
    for side in (0, 1):
        y0, depth = (0.0, 0.05) if side == 0 else (width - 0.05, 0.05)
        x = spacing / 2 + (side * spacing / 2)
        while x + door_w + 0.5 < length:
            for jx in (x, x + door_w):
                b.box((jx - 0.04, y0, 0.0), (0.08, depth, door_h), frame, faces="sides")
            b.box((x - 0.04, y0, door_h), (door_w + 0.08, depth, 0.1), frame, faces="sides")
            x += spacing
    lamp = b.material(random_material(rng, "plaster", light=True))
    x = spacing / 2
    while x < length:
        b.box((x - 0.3, width / 2 - 0.15, h - 0.08), (0.6, 0.3, 0.06), lamp, faces="all")
        b.light((x, width / 2, h - 0.2), 0.7, reach=3.0)
        x += spacing
    return b.build("corridor", rng, {"size": size, "pillars": []})


def make_scene(kind: str, rng: np.random.Generator, small: bool = False) -> Scene:
    """A scene of ``kind`` (``room``, ``corridor``, ``hall``); ``small`` (rooms only): a 3-4 m room."""
    if kind == "room":
        return make_room(rng, small)
    if kind == "corridor":
        return make_corridor(rng)
    if kind == "hall":
        return make_hall(rng)
    raise ValueError(f"scene kind must be one of {KINDS}, got {kind!r}")


@dataclass
class TextureAtlas:
    """The scene's appearance baked at ``texel`` metres: linear radiance (albedo times the static
    Lambert lighting: ambient, sun and point lights, no shadows) at each texel centre, 16 bits per
    channel (value * 16384) packed into a uint64 per texel, so a lookup is one gather per corner.
    Patch ``p`` covers entries ``offset[p] ..``, ``width[p] x height[p]`` texels from its (s0, t0)."""

    texels: np.ndarray
    offset: np.ndarray
    width: np.ndarray
    height: np.ndarray
    s0: np.ndarray
    t0: np.ndarray
    texel: float

    SCALE = 16384.0

    @classmethod
    def bake(cls, scene: Scene, texel: float) -> TextureAtlas:
        parts, offsets, widths, heights = [], [], [], []
        total = 0
        for patch in scene.patches:
            nw = max(2, int(np.ceil((patch.s_range[1] - patch.s_range[0]) / texel)) + 1)
            nh = max(2, int(np.ceil((patch.t_range[1] - patch.t_range[0]) / texel)) + 1)
            j, i = np.meshgrid(np.arange(nh), np.arange(nw), indexing="ij")
            s = patch.s_range[0] + (i.ravel() + 0.5) * texel
            t = patch.t_range[0] + (j.ravel() + 0.5) * texel
            points = patch.origin + s[:, None] * patch.axis_s + t[:, None] * patch.axis_t
            radiance = scene.materials[patch.material](s, t) * irradiance(scene, points, patch.normal)[:, None]
            q = np.clip(np.round(radiance * cls.SCALE), 0, 65535).astype(np.uint64)
            parts.append(q[:, 0] | (q[:, 1] << np.uint64(16)) | (q[:, 2] << np.uint64(32)))
            offsets.append(total)
            widths.append(nw)
            heights.append(nh)
            total += nw * nh
        return cls(np.concatenate(parts), np.array(offsets), np.array(widths), np.array(heights),
                   np.array([p.s_range[0] for p in scene.patches]), np.array([p.t_range[0] for p in scene.patches]), texel)

    def lookup(self, patch: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Bilinear linear radiance (N, 3) float32 at (s, t) of ``patch`` (N,)."""
        x = (s - self.s0[patch]) / self.texel - 0.5
        y = (t - self.t0[patch]) / self.texel - 0.5
        w, h = self.width[patch], self.height[patch]
        x0 = np.clip(np.floor(x), 0, w - 2).astype(np.int64)
        y0 = np.clip(np.floor(y), 0, h - 2).astype(np.int64)
        fx = np.clip(x - x0, 0, 1).astype(np.float32)
        fy = np.clip(y - y0, 0, 1).astype(np.float32)
        base = self.offset[patch] + y0 * w + x0
        corners = self.texels[np.stack([base, base + 1, base + w, base + w + 1])]  # (4, N) packed
        values = corners.view(np.uint16).reshape(4, -1, 4)[:, :, :3].astype(np.float32)
        weights = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy]) * np.float32(1 / self.SCALE)
        return np.einsum("knc,kn->nc", values, weights)


def irradiance(scene: Scene, points: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Lambert lighting (N,) at ``points`` facing ``normal``: ambient + 0.45 max(0, n . sun) + for each
    point light ``intensity * max(0, n . l) / (1 + (d / reach)^2)``."""
    shade = scene.ambient + 0.45 * max(0.0, float(normal @ scene.sun)) * np.ones(len(points))
    for light in scene.lights:
        to_light = light.position - points
        dist = np.linalg.norm(to_light, axis=1)
        shade += light.intensity * np.clip(to_light @ normal, 0, None) / np.maximum(dist, 1e-9) / (1 + (dist / light.reach) ** 2)
    return shade
