"""The synthetic ambiguous-geometry RGB-D benchmark, written in the threedmatch layout (SPEC 2.1).

Per scene: a room, corridor or hall (``scenes``), a hand-held-scan trajectory (``trajectory``), and
``fragments_per_scene`` fragments of ``frames_per_fragment`` frames each. The frames are rendered
(``render``) as 16-bit millimetre depth and 8-bit colour and fused exactly as real frames are
(``coff.data.fragments``: same depth conversion and checks, same TSDF recipe apart from the voxel
size, same subsampling), with per-point colour. Each fragment's three views [first, last, middle]
are rendered again at 640x480 with 3DMatch's camera (f = 585) and written to ``image/<scene>/seq-01/``
so the pixel and patch stages read them as they read 3DMatch's.

Pairs with overlap >= 0.1 are labelled as 3DMatch (> 0.3) or 3DLoMatch (0.1-0.3), every pkl entry
carries a ``planar_score`` (SPEC 13), and the planar subsets (score >= 0.7) are written as
``3DMatch_planar`` / ``3DLoMatch_planar``. Scenes are split into train / val / test by index (the
last ``test_scenes`` are test, the ``val_scenes`` before them val).

Everything is a function of the seed and the options: every random draw comes from a generator
seeded with ``(seed, scene, frame, ...)``, files carry no timestamps, so two runs give identical
trees, and an interrupted run resumes (complete fragments are skipped). ``metadata/synthetic_config.txt``
records the options and the ``generator_version`` (``coff.data.synthetic.version``).
"""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from coff.data import fragments as frag
from coff.data.synthetic.version import CONFIG_FILE, GENERATOR_VERSION, VERSION_KEY
from coff.utils.atomic import atomic_write_text

METADATA_PKLS = ("train", "val", *frag.BENCHMARKS, *frag.PLANAR_BENCHMARKS)

PRESETS: dict[str, dict] = {
    # CI: two small rooms (train, test), 3 overlapping fragments each, low-resolution frames, 2 cm TSDF
    "tiny": dict(scenes=2, val_scenes=0, test_scenes=1, fragments_per_scene=3, frames_per_fragment=5, width=160,
                 height=120, voxel_size=0.02, texel=0.02, kinds=("room",), small_rooms=True, walk=0.25),
    # CPU training: about 15 minutes on 2 cores (2 workers)
    "default": dict(scenes=20, val_scenes=2, test_scenes=3, fragments_per_scene=40, frames_per_fragment=10, width=320,
                    height=240, voxel_size=0.01, texel=0.01),
    # 3DMatch's own recipe: 50 frames of 640x480 per fragment, 6 mm voxels
    "large": dict(scenes=60, val_scenes=6, test_scenes=8, fragments_per_scene=60, frames_per_fragment=50, width=640,
                  height=480, voxel_size=0.006, texel=0.005),
}


@dataclass(frozen=True)
class SyntheticConfig:
    """The generator's options (``PRESETS`` hold the named sizes).

    ``width`` x ``height``: the rendered frames that are fused (camera f = 585 * width / 640); the
    views are ``view_width`` x ``view_height`` (640x480, the size the pixel stage expects);
    ``voxel_size``: TSDF voxel (truncation 5 voxels, 3DMatch's 3 m volume in front of the first
    camera); ``texel``: texture resolution (m); ``kinds``: scene kinds, cycled over the scenes;
    ``small_rooms``: 3-4 m rooms; ``walk``: metres the camera walks per fragment (+-0.1);
    ``workers``: scenes built in parallel processes.
    """

    seed: int = 0
    scenes: int = 20
    val_scenes: int = 2
    test_scenes: int = 3
    fragments_per_scene: int = 40
    frames_per_fragment: int = 10
    width: int = 320
    height: int = 240
    view_width: int = 640
    view_height: int = 480
    voxel_size: float = 0.01
    texel: float = 0.01
    kinds: tuple[str, ...] = ("room", "corridor", "hall")
    small_rooms: bool = False
    walk: float = 0.6
    workers: int = 1

    def __post_init__(self):
        if self.scenes < 1 or self.val_scenes < 0 or self.test_scenes < 0 or self.val_scenes + self.test_scenes > self.scenes:
            raise ValueError(f"need scenes >= 1 and val_scenes + test_scenes <= scenes, got {self.scenes}, "
                             f"{self.val_scenes}, {self.test_scenes}")
        if self.fragments_per_scene < 1 or self.frames_per_fragment < 2:
            raise ValueError(f"need fragments_per_scene >= 1 and frames_per_fragment >= 2 (weight > 1), got "
                             f"{self.fragments_per_scene}, {self.frames_per_fragment}")

    @classmethod
    def preset(cls, size: str, **overrides) -> SyntheticConfig:
        if size not in PRESETS:
            raise ValueError(f"size must be one of {sorted(PRESETS)}, got {size!r}")
        return cls(**{**PRESETS[size], **{k: v for k, v in overrides.items() if v is not None}})

    def split_of(self, index: int) -> str:
        if index >= self.scenes - self.test_scenes:
            return "test"
        if index >= self.scenes - self.test_scenes - self.val_scenes:
            return "val"
        return "train"

    def kind_of(self, index: int) -> str:
        return self.kinds[(index + self.seed) % len(self.kinds)]

    def scene_name(self, index: int) -> str:
        return f"synth-{index:03d}-{self.kind_of(index)}"

    def recipe(self) -> frag.FragmentRecipe:
        dims = int(round(3.0 / self.voxel_size))
        tsdf = frag.TSDFRecipe(voxel_size=self.voxel_size, truncation=5 * self.voxel_size, dims=(dims, dims, dims))
        return frag.FragmentRecipe(frames_per_fragment=self.frames_per_fragment, tsdf=tsdf)


@dataclass
class SceneReport:
    """What building one scene did and how long each stage took (seconds)."""

    name: str
    split: str
    fragments_written: int
    metadata: frag.SceneMetadata
    seconds: dict[str, float] = field(default_factory=dict)


def _scene_setup(config: SyntheticConfig, index: int):
    from coff.data.synthetic.scenes import make_scene
    from coff.data.synthetic.trajectory import exposure_curve, make_trajectory

    rng = np.random.default_rng([config.seed, index])
    scene = make_scene(config.kind_of(index), rng, small=config.small_rooms)
    shape = (config.fragments_per_scene, config.frames_per_fragment)
    return scene, make_trajectory(scene, *shape, rng, walk=config.walk), exposure_curve(rng, *shape)


def render_frames(config: SyntheticConfig, index: int, renderer, trajectory: np.ndarray, exposure: np.ndarray,
                  frames: range) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Depth (float32 metres) and colour of ``frames`` of scene ``index``, rendered at ``width`` x
    ``height`` by ``renderer`` (a ``render.Renderer`` of the scene) for fusing."""
    from coff.data.synthetic.render import scaled_intrinsics

    intrinsics = scaled_intrinsics(config.width, config.height)
    depths, colors = [], []
    for f in frames:
        rgb, depth_mm = renderer.render(trajectory[f], intrinsics, config.width, config.height,
                                        np.random.default_rng([config.seed, index, f, 0]), exposure[f])
        depths.append(frag.depth_to_metres(depth_mm, 1000.0, f"{config.scene_name(index)} frame {f}"))
        colors.append(rgb)
    return depths, colors


def fuse_fragment(config: SyntheticConfig, trajectory: np.ndarray, frames: range, depths: list[np.ndarray],
                  colors: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray | None]:
    """The fragment's subsampled points (xyz in its first frame's camera frame, rgb), TSDF-fused
    from the ``render_frames`` of ``frames``."""
    from coff.data.synthetic.render import scaled_intrinsics

    recipe = config.recipe()
    base = np.linalg.inv(trajectory[frames[0]])
    fused = frag.fuse_tsdf(depths, scaled_intrinsics(config.width, config.height),
                           [base @ trajectory[f] for f in frames], recipe.tsdf, colors)
    return frag.subsample(fused, recipe)


def build_scene(root: str | Path, config: SyntheticConfig, index: int) -> SceneReport:
    """Render, fuse and write scene ``index`` (skipping complete fragments), then its pairs."""
    from coff.data.synthetic.render import Renderer, scaled_intrinsics

    root = Path(root)
    name, split = config.scene_name(index), config.split_of(index)
    n = config.frames_per_fragment
    seconds = {"textures": 0.0, "render": 0.0, "fuse": 0.0, "write": 0.0}
    todo = [k for k in range(config.fragments_per_scene)
            if not frag.fragment_done(frag.FragmentFiles(root, name, split, k), "seq-01", k * n, k * n + n - 1)]
    if todo:
        scene, trajectory, exposure = _scene_setup(config, index)
        start = time.perf_counter()
        renderer = Renderer(scene, config.texel)
        seconds["textures"] = time.perf_counter() - start
        k_views = scaled_intrinsics(config.view_width, config.view_height)
        frag.write_intrinsics(root, name, k_views)
    for k in todo:
        files = frag.FragmentFiles(root, name, split, k)
        first, last = k * n, k * n + n - 1
        start = time.perf_counter()
        depths, colors = render_frames(config, index, renderer, trajectory, exposure, range(first, last + 1))
        views = {f: renderer.render(trajectory[f], k_views, config.view_width, config.view_height,
                                    np.random.default_rng([config.seed, index, f, 1]), exposure[f])
                 for f in frag.view_frame_ids(first, last)}
        seconds["render"] += time.perf_counter() - start
        start = time.perf_counter()
        xyz, rgb = fuse_fragment(config, trajectory, range(first, last + 1), depths, colors)
        seconds["fuse"] += time.perf_counter() - start
        start = time.perf_counter()
        for f, (color, depth_mm) in views.items():
            frag.write_color_png(files.view("seq-01", f, "color.png"), color)
            frag.write_depth_png(files.view("seq-01", f, "depth.png"), depth_mm)
            atomic_write_text(files.view("seq-01", f, "pose.txt"), frag.pose_text(trajectory[f]))
        frag.write_points(files, xyz, rgb)
        atomic_write_text(files.info, frag.info_text(name, "seq-01", first, last, trajectory[first]))
        seconds["write"] += time.perf_counter() - start
    start = time.perf_counter()
    metadata = frag.scene_metadata(root, name, split, planar=True)
    seconds["pairs"] = time.perf_counter() - start
    return SceneReport(name, split, len(todo), metadata, seconds)


def _build_in_worker(args) -> SceneReport:
    import torch

    torch.set_num_threads(1)  # one process per core
    return build_scene(*args)


@dataclass
class GenerationReport:
    config: SyntheticConfig
    scenes: list[SceneReport]
    seconds: float

    def counts(self) -> dict[str, int]:
        """Pairs per metadata pkl."""
        out = dict.fromkeys(METADATA_PKLS, 0)
        for report in self.scenes:
            for name, entries in report.metadata.entries.items():
                out[name] = out.get(name, 0) + len(entries)
        return out


def generate(out_dir: str | Path, config: SyntheticConfig, progress: bool = True) -> GenerationReport:
    """Generate the benchmark into ``out_dir`` (see the module docstring)."""
    from tqdm import tqdm

    out_dir = Path(out_dir)
    start = time.perf_counter()
    jobs = [(out_dir, config, i) for i in range(config.scenes)]
    bar = tqdm(total=config.scenes, desc="synthetic scenes", unit="scene", disable=not progress)
    reports = []
    if config.workers > 1:
        import multiprocessing

        with ProcessPoolExecutor(config.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            for report in pool.map(_build_in_worker, jobs):
                reports.append(report)
                bar.update()
    else:
        for job in jobs:
            reports.append(build_scene(*job))
            bar.update()
    bar.close()
    frag.write_metadata(out_dir, [r.metadata for r in reports], METADATA_PKLS)
    options = {VERSION_KEY: GENERATOR_VERSION, **asdict(replace(config, workers=1))}
    atomic_write_text(out_dir / CONFIG_FILE, "".join(f"{k}: {v}\n" for k, v in options.items()))
    return GenerationReport(config, reports, time.perf_counter() - start)
