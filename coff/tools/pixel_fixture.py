"""Run this project's pixel-feature extraction on a fixture of the layout of
``shared/fixtures/coff_pixel_features_3dmatch`` (official mode) and return its arrays.

The fixture's Res50-UNet weights are regenerated from ``keys.json`` (weight seed
``config.json: weight_seed_S``); points, poses and intrinsics come from ``inputs.npz``, the images
from the frames folder ``cameras.json`` names (checked against its SHA-256). Each fragment's views
are encoded once (BatchNorm on per-image statistics) and the three strategies select from the same
per-view features: complement, average (= the ``mean`` selector) and random, the latter seeded once
with ``config.json: random_strategy_torch_seed`` and drawn for ref, then src (the fixture's stream).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

import numpy as np
import torch

from coff.cross_modal.pixel_features import project_fragment
from coff.cross_modal.view_selectors import ComplementSelector, MeanSelector, RandomSelector
from coff.data.cameras import Camera, FragmentViews
from coff.image_encoders.preprocess import preprocess_color
from coff.image_encoders.res50unet import Res50UNet
from coff.tools.recipe_weights import fixture_seed, load_recipe_state_dict

_THINNED = re.compile(r"(?P<name>.+)_ch(?P<step>\d+)")
SIDES = ("ref", "src")
#: Modules whose per-channel output mean / std the fixture records (``stage_<module>_mean_std``).
STAGES = ("encoder.conv1", "encoder.bn1", "encoder.maxpool", "encoder.layer1", "encoder.layer2", "encoder.layer3",
          "encoder.layer4", "decoder.up1", "decoder.up2", "decoder.up3", "decoder.up4", "decoder.conv0")


def _require(folder: Path, name: str) -> Path:
    path = folder / name
    if not path.is_file():
        raise FileNotFoundError(f"fixture {folder}: missing {name}")
    return path


def resolve_frames_dir(folder: Path, frames_dir: str) -> Path:
    """``cameras.json: frames_dir`` (e.g. ``shared/data/.../frames/``) relative to the shared folder: the
    parent of the fixtures folder holding ``folder``, else ``$COFF_SHARED_DIR``, else ``shared/`` beside
    the repository (for fixtures kept elsewhere); a leading component naming that folder is optional."""
    rel = Path(frames_dir)
    roots = [folder.resolve().parent.parent]
    if os.environ.get("COFF_SHARED_DIR"):
        roots.append(Path(os.environ["COFF_SHARED_DIR"]))
    roots.append(Path(__file__).resolve().parents[2].parent / "shared")
    stripped = Path(*rel.parts[1:]) if len(rel.parts) > 1 else rel
    candidates = []
    for root in roots:
        for candidate in (root / stripped, root / rel, root.parent / rel):
            if candidate not in candidates:
                candidates.append(candidate)
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"fixture {folder}: frames folder {frames_dir!r} not found; tried "
                            + ", ".join(str(c) for c in candidates))


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _fragment_views(side: dict, frames: Path, intrinsics: np.ndarray, poses: np.ndarray) -> FragmentViews:
    cameras = []
    for v, view in enumerate(side["views"]):
        color, depth = frames / view["color_file"], frames / view["depth_file"]
        for path, key in ((color, "sha256_color_file"), (depth, "sha256_depth_file")):
            if not path.is_file():
                raise FileNotFoundError(f"fixture frame {path} not found")
            if key in view and _sha256(path) != view[key]:
                raise ValueError(f"{path}: SHA-256 differs from cameras.json; not the fixture's frame")
        cameras.append(Camera(intrinsics, poses[v], 640, 480, color, depth, int(view["frame_id"])))
    return FragmentViews(cameras, frame_ids=[c.frame_id for c in cameras])


def _record_stages(encoder: Res50UNet, stats: dict[str, list[np.ndarray]]) -> list:
    """Forward hooks appending [mean, population std] over H x W (float64) of each stage's output; read
    at once, before an in-place ReLU changes it."""

    def hook(name):
        def record(module, inputs, output):
            x = output[0].detach().double().flatten(1)
            stats[name].append(torch.stack([x.mean(1), x.std(1, correction=0)]).float().cpu().numpy())
        return record

    handles = []
    for name in STAGES:
        stats[name] = []
        handles.append(encoder.get_submodule(name).register_forward_hook(hook(name)))
    return handles


def run_pixel_fixture(folder: str | Path, device: str = "cpu") -> dict[str, np.ndarray]:
    """Every array of the fixture's ``features.npz`` (features at all channels, plus the fixture's
    thinned ``*_ch<k>`` = ``[:, ::k]`` copies) and the intermediates that do not need the feature
    maps of every view (``*_points_cam``, ``*_uv``, ``*_pixel_rc``, ``*_in_image``,
    ``*_depth_120x160``, ``ref_view0_image_240x320``, ``ref_featmap_view0_f32_sub2``, the
    ``stage_<module>_mean_std`` statistics and the eval-mode map ``ref_featmap_view0_evalmode_f32_sub4``)."""
    folder = Path(folder)
    config = json.loads(_require(folder, "config.json").read_text())
    cameras = json.loads(_require(folder, "cameras.json").read_text())
    extractor = config.get("extractor_config", {})
    threshold = float(extractor.get("depth_threshold", 0.1))
    num_images = int(extractor.get("num_images", 3))
    feature_size = tuple(extractor.get("image_size_after", (120, 160)))
    image_size = tuple(extractor.get("image_resize", (240, 320)))

    encoder = Res50UNet(int(extractor.get("img_feats_dim", 128)), bn_mode="batch_stats")
    encoder.load_state_dict(load_recipe_state_dict(folder, fixture_seed(folder, config)), strict=True)
    encoder.to(device)
    frames = resolve_frames_dir(folder, cameras["frames_dir"])

    results: dict[str, np.ndarray] = {}
    projections = {}
    stats: dict[str, list[np.ndarray]] = {}
    hooks = _record_stages(encoder, stats)
    with np.load(_require(folder, "inputs.npz"), allow_pickle=False) as inputs:
        for side in SIDES:
            views = _fragment_views(cameras["fragments"][side], frames, inputs["camera_intrinsics"],
                                    inputs[f"{side}_camera_to_world"])
            proj = project_fragment(inputs[f"{side}_points"], views, encoder, depth_threshold=threshold,
                                    feature_size=feature_size, image_size=image_size, num_images=num_images,
                                    keep_feature_maps=side == "ref")
            projections[side] = proj
            results[f"{side}_points_cam"] = np.stack([
                np.asarray(views.to_camera(inputs[f"{side}_points"], v)).astype(np.float32) for v in range(len(views))])
            for name, attr in (("uv", "uv"), ("pixel_rc", "pixel_rc"), ("in_image", "in_image")):
                results[f"{side}_{name}"] = np.stack([getattr(p, attr) for p in proj.projections])
            results[f"{side}_depth_{feature_size[0]}x{feature_size[1]}"] = np.stack(proj.depths)
            if side == "ref":
                image = preprocess_color(views.cameras[0].read_color(), image_size)
                results[f"ref_view0_image_{image_size[0]}x{image_size[1]}"] = image.numpy()
                results["ref_featmap_view0_f32_sub2"] = proj.feature_maps[0, :, ::2, ::2].numpy().copy()
                proj.feature_maps = None
    for handle in hooks:
        handle.remove()
    for name, values in stats.items():  # forwards in the order ref v0, v1, v2, src v0, v1, v2
        results[f"stage_{name.replace('.', '_')}_mean_std"] = np.stack(values)
    # not the official mode: eval-mode BatchNorm with the checkpoint's running statistics (never updated here)
    encoder.set_bn_mode("running_stats")
    with torch.no_grad():
        evalmode = encoder(image[None].to(device))[0]
    results["ref_featmap_view0_evalmode_f32_sub4"] = evalmode[:, ::4, ::4].cpu().numpy().copy()
    encoder.set_bn_mode("batch_stats")

    random = RandomSelector(seed=int(config.get("random_strategy_torch_seed", 0)))
    strategies = {"complement": ComplementSelector(), "average": MeanSelector(), "random": random}
    for side in SIDES:  # ref before src: the random stream's order
        proj = projections[side]
        n = proj.num_valid_views
        results[f"{side}_idx_img_feats_valid"] = proj.valid_index.numpy().astype(np.int64)
        results[f"{side}_valid"] = proj.valid.numpy()
        results[f"{side}_num_valid_views"] = n.numpy().astype(np.int8)
        for name, selector in strategies.items():
            selection = selector(proj.view_feats, proj.valid)
            results[f"{side}_img_feats_{name}"] = selection.feats.numpy()
            if selection.view is not None:
                results[f"{side}_{name}_view"] = selection.view.numpy().astype(np.int8)

    features = folder / "features.npz"
    if features.is_file():
        with np.load(features, allow_pickle=False) as official:
            for key in official.files:
                m = _THINNED.fullmatch(key)
                if m and m["name"] in results:
                    results[key] = np.ascontiguousarray(results[m["name"]][:, :: int(m["step"])])
    return results

