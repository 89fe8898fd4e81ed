"""Procedural textures for the synthetic scenes: deterministic functions of surface coordinates
``(s, t)`` in metres, built from an integer hash, so no texture repeats (tiles and planks vary one by
one, noise spans several scales, posters are unique).

Each ``Material`` maps (N,) arrays ``s, t`` to (N, 3) linear RGB albedo in [0, 1]. The scenes bake
them into texel images (``scenes.TextureAtlas``) before rendering.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


def _mix(z: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser (wrapping uint64 arithmetic)."""
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


def hash_uniform(seed: int, *coords: np.ndarray) -> np.ndarray:
    """A uniform [0, 1) value per element of the integer arrays ``coords`` (broadcast), fixed by ``seed``."""
    with np.errstate(over="ignore"):
        h = _mix(np.uint64(seed & 0xFFFFFFFFFFFFFFFF) * _GOLDEN + _GOLDEN)
        for c in coords:
            h = _mix(h ^ (np.asarray(c).astype(np.int64).astype(np.uint64) * _GOLDEN))
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def value_noise(s: np.ndarray, t: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Smooth lattice noise in [0, 1) with features of about ``scale`` metres."""
    x, y = s / scale, t / scale
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = x - ix, y - iy
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    c00, c10 = hash_uniform(seed, ix, iy), hash_uniform(seed, ix + 1, iy)
    c01, c11 = hash_uniform(seed, ix, iy + 1), hash_uniform(seed, ix + 1, iy + 1)
    return (c00 * (1 - fx) + c10 * fx) * (1 - fy) + (c01 * (1 - fx) + c11 * fx) * fy


def fractal_noise(s: np.ndarray, t: np.ndarray, scales: tuple[float, ...], seed: int) -> np.ndarray:
    """Sum of ``value_noise`` octaves (amplitude proportional to the square root of the scale, so
    that the small scales stay visible), centred, in about [-0.5, 0.5]."""
    weights = np.sqrt(scales) / np.sum(np.sqrt(scales))
    return sum(w * (value_noise(s, t, sc, seed + 7919 * k) - 0.5) for k, (sc, w) in enumerate(zip(scales, weights)))


def hsv_to_rgb(h, s, v) -> np.ndarray:
    """(N, 3) RGB of (N,) hue / saturation / value arrays (scalars broadcast)."""
    h, s, v = np.broadcast_arrays(np.atleast_1d(h) % 1.0, np.atleast_1d(s), np.atleast_1d(v))
    sector = np.floor(h * 6).astype(np.int64) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, r = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    choices = [np.stack(c, -1) for c in ((v, r, p), (q, v, p), (p, v, r), (p, q, v), (r, p, v), (v, p, q))]
    return np.choose(sector[:, None], choices)


def random_color(rng: np.random.Generator, saturation: tuple[float, float] = (0.2, 0.7),
                 value: tuple[float, float] = (0.3, 0.9)) -> np.ndarray:
    return hsv_to_rgb(rng.uniform(), rng.uniform(*saturation), rng.uniform(*value))[0]


@dataclass
class Poster:
    """A printed rectangle at ``(s0, t0)`` of size ``width`` x ``height`` (m) on a surface: a grid of
    ``cols`` x ``rows`` blocks coloured from ``palette`` (some striped), a disc and a thin dark frame."""

    s0: float
    t0: float
    width: float
    height: float
    seed: int
    palette: np.ndarray  # (K, 3)
    cols: int
    rows: int
    stripe_angle: float
    stripe_period: float
    disc: tuple[float, float, float]  # centre (fractions of the size) and radius (fraction of the shorter side)
    disc_color: np.ndarray

    def inside(self, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        return (s >= self.s0) & (s < self.s0 + self.width) & (t >= self.t0) & (t < self.t0 + self.height)

    def __call__(self, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        a, b = (s - self.s0) / self.width, (t - self.t0) / self.height
        cell = np.floor(a * self.cols) + 16 * np.floor(b * self.rows)
        pick = (hash_uniform(self.seed, cell) * len(self.palette)).astype(np.int64)
        out = self.palette[pick]
        along = np.cos(self.stripe_angle) * (s - self.s0) + np.sin(self.stripe_angle) * (t - self.t0)
        striped = (np.sin(along * 2 * np.pi / self.stripe_period) > 0.3) & (hash_uniform(self.seed + 1, cell) < 0.35)
        out = np.where(striped[:, None], self.palette[(pick + 1) % len(self.palette)], out)
        cx, cy, radius = self.disc
        disc = ((a - cx) * self.width) ** 2 + ((b - cy) * self.height) ** 2 < (radius * min(self.width, self.height)) ** 2
        out = np.where(disc[:, None], self.disc_color, out)
        frame = 0.02
        border = ((s - self.s0 < frame) | (self.s0 + self.width - s < frame)
                  | (t - self.t0 < frame) | (self.t0 + self.height - t < frame))
        return np.where(border[:, None], 0.08, out)


@dataclass
class Material:
    """A procedural surface: ``kind`` one of ``plaster``, ``tiles``, ``wood``, ``pattern``, ``carpet``,
    ``metal``; ``base`` / ``accent`` colours; ``seed`` for every random detail; ``posters`` printed on
    top."""

    kind: str
    base: np.ndarray
    accent: np.ndarray
    seed: int
    cell: float = 0.3  # tile / plank / pattern size (m)
    posters: list[Poster] = field(default_factory=list)

    def __call__(self, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        s, t = np.asarray(s, dtype=np.float64), np.asarray(t, dtype=np.float64)
        out = getattr(self, f"_{self.kind}")(s, t)
        for poster in self.posters:
            inside = poster.inside(s, t)
            if inside.any():
                out[inside] = poster(s[inside], t[inside])
        return np.clip(out, 0.0, 1.0)

    def _shade(self, color: np.ndarray, amount: np.ndarray) -> np.ndarray:
        return color * (1.0 + amount)[:, None]

    def _plaster(self, s, t):
        noise = fractal_noise(s, t, (1.5, 0.4, 0.1, 0.02), self.seed)
        tint = value_noise(s, t, 0.8, self.seed + 3)[:, None]
        color = self.base[None] * (1 - 0.5 * tint) + self.accent[None] * 0.5 * tint
        # sharp-edged paint patches of 10-40 cm: texture that pins the wall down at the fragments' scale
        patch = np.clip((value_noise(s, t, 0.3, self.seed + 5) - 0.62) * 12, 0, 1)[:, None]
        color = color * (1 - 0.6 * patch) + 0.6 * patch * self.accent[None] * 0.6
        return self._shade(color, 0.9 * noise)

    def _tiles(self, s, t):
        row = np.floor(t / self.cell)
        shifted = s + 0.5 * self.cell * (hash_uniform(self.seed, row) < 0.5)  # some rows offset, like bricks
        col = np.floor(shifted / self.cell)
        jitter = hash_uniform(self.seed + 1, col, row)[:, None]
        color = self.base[None] * (1 - jitter * 0.8) + self.accent[None] * jitter * 0.8
        color = self._shade(color, 0.8 * (hash_uniform(self.seed + 2, col, row) - 0.5)
                            + 0.5 * fractal_noise(s, t, (0.2, 0.05, 0.02), self.seed + 5))
        grout = 0.006
        gs, gt = shifted - col * self.cell, t - row * self.cell
        lines = (gs < grout) | (gs > self.cell - grout) | (gt < grout) | (gt > self.cell - grout)
        return np.where(lines[:, None], 0.25 * self.base[None] + 0.1, color)

    def _wood(self, s, t):
        plank = np.floor(t / (0.5 * self.cell))
        offset = hash_uniform(self.seed, plank) * 10
        grain = np.sin((s + offset + 0.3 * fractal_noise(s, t, (0.6, 0.1), self.seed + 1)) * 40
                       + 6 * value_noise(s + offset, t, 0.25, self.seed + 2))
        shade = 0.7 * (hash_uniform(self.seed + 3, plank) - 0.5) + 0.2 * grain
        shade = shade + 0.5 * fractal_noise(s, t, (0.3, 0.08), self.seed + 4)
        seam = (t - plank * 0.5 * self.cell) < 0.004
        color = self._shade(self.base[None] * np.ones((len(s), 1)), shade)
        return np.where(seam[:, None], 0.4 * self.base[None], color)

    def _pattern(self, s, t):
        i, j = np.floor(s / self.cell), np.floor(t / self.cell)
        u, v = s / self.cell - i, t / self.cell - j
        dots = (u - 0.5) ** 2 + (v - 0.5) ** 2 < (0.1 + 0.25 * hash_uniform(self.seed, i, j)) ** 2
        stripes = np.sin((s + t) * 2 * np.pi / (0.7 * self.cell)) > 0.6
        hue = hash_uniform(self.seed + 1, i, j)
        dot_color = hsv_to_rgb(hue, np.full_like(hue, 0.6), np.full_like(hue, 0.8))
        color = np.where(stripes[:, None], self.accent[None], self.base[None] * np.ones((len(s), 1)))
        color = np.where(dots[:, None], dot_color, color)
        return self._shade(color, 0.4 * fractal_noise(s, t, (1.0, 0.2), self.seed + 2))

    def _carpet(self, s, t):
        noise = fractal_noise(s, t, (0.8, 0.25, 0.06, 0.015), self.seed)
        blotch = value_noise(s, t, 0.25, self.seed + 1)[:, None]
        color = self.base[None] * (1 - blotch) + self.accent[None] * blotch
        return self._shade(color, 1.2 * noise)

    def _metal(self, s, t):
        brushed = fractal_noise(s * 0.2, t * 5.0, (0.3, 0.05), self.seed)
        return self._shade(self.base[None] * np.ones((len(s), 1)), 0.3 * brushed)


def random_material(rng: np.random.Generator, kind: str | None = None, light: bool = False) -> Material:
    """A material with random colours and sizes (``light``: a pale base, for walls and ceilings)."""
    kind = kind or str(rng.choice(["plaster", "tiles", "wood", "pattern", "carpet"]))
    value = (0.65, 0.95) if light else (0.3, 0.85)
    base = random_color(rng, (0.05, 0.45) if light else (0.2, 0.7), value)
    accent = random_color(rng)
    cell = float(rng.uniform(0.15, 0.6))
    return Material(kind, base, accent, int(rng.integers(1 << 62)), cell)


def random_poster(rng: np.random.Generator, s0: float, t0: float, width: float, height: float) -> Poster:
    palette = np.stack([random_color(rng, (0.3, 1.0), (0.2, 1.0)) for _ in range(int(rng.integers(3, 6)))])
    cols, rows = (int(v) for v in rng.integers(2, 7, size=2))
    return Poster(s0, t0, width, height, int(rng.integers(1 << 62)), palette, cols, rows, float(rng.uniform(0, np.pi)),
                  float(rng.uniform(0.04, 0.15)), tuple(float(v) for v in rng.uniform((0.2, 0.2, 0.1), (0.8, 0.8, 0.3))),
                  rng.uniform(0.05, 0.95, 3))
