"""Pre-training a pixel encoder on RGB-D frames by multi-view pixel correspondence (Pri3D-style).

No pretrained pixel encoder can be downloaded here, and CoFF keeps its pixel-wise stage frozen
(SPEC 5.1), so a small encoder is first taught what Pri3D teaches its ResNet: the same 3D point seen
in two views should get the same feature. For two views of one scene, every valid depth pixel of the
first view (at the feature resolution) is lifted to 3D, moved into the second view with the poses and
projected; it is a correspondence when the second view's depth agrees. An InfoNCE loss over a random
sample of correspondences (each feature must pick out its partner among the sampled partners)
trains the encoder. Frames come from a ``threedmatch``-layout tree (``image/<scene>/<seq>/``), e.g.
the synthetic train split; only training scenes should be used.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from coff.data.cameras import Camera, FragmentViews
from coff.image_encoders.preprocess import FEATURE_SIZE, IMAGE_SIZE, preprocess_color, resize_depth

FRAME = re.compile(r"frame-(\d{6})\.pose\.txt$")


@dataclass(frozen=True)
class ViewPair:
    first: Camera
    second: Camera


def view_pairs(root: str | Path, scenes: list[str] | None = None, max_gap: int = 2) -> list[ViewPair]:
    """Pairs of frames of the same sequence under ``root/image/<scene>/<seq>/`` whose positions in
    frame-id order differ by 1 .. ``max_gap`` (neighbouring views overlap). ``scenes``: only these."""
    image_root = Path(root) / "image"
    if not image_root.is_dir():
        raise FileNotFoundError(f"{image_root}: no image folder (expected the threedmatch layout)")
    pairs = []
    for scene_dir in sorted(p for p in image_root.iterdir() if p.is_dir()):
        if scenes is not None and scene_dir.name not in scenes:
            continue
        intrinsics = scene_dir / "camera-intrinsics.txt"
        for seq_dir in sorted(p for p in scene_dir.iterdir() if p.is_dir()):
            ids = sorted(int(m.group(1)) for m in (FRAME.search(p.name) for p in seq_dir.iterdir()) if m)
            if len(ids) < 2:
                continue
            cameras = FragmentViews.from_3dmatch_frames(seq_dir, ids, intrinsics).cameras
            pairs += [ViewPair(cameras[i], cameras[j]) for i in range(len(ids))
                      for j in range(i + 1, min(i + 1 + max_gap, len(ids)))]
    if not pairs:
        raise ValueError(f"{image_root}: no sequence with two or more frames")
    return pairs


def pixel_correspondences(first: Camera, second: Camera, depth_first: np.ndarray, depth_second: np.ndarray,
                          size: tuple[int, int] = FEATURE_SIZE, tolerance: float = 0.03) -> np.ndarray:
    """(M, 2) flat indices into two (rows, cols) = ``size`` feature maps that see the same 3D point:
    pixels of ``first`` with depth, moved into ``second``, in its image and within ``tolerance``
    (m, + 1 % of the depth) of its depth. Depths in metres at ``size``."""
    rows, cols = size
    k1, k2 = first.intrinsics_at(cols, rows), second.intrinsics_at(cols, rows)
    v, u = np.nonzero(depth_first > 0)
    z = depth_first[v, u].astype(np.float64)
    camera = np.stack([(u - k1[0, 2]) * z / k1[0, 0], (v - k1[1, 2]) * z / k1[1, 1], z], axis=1)
    world = camera @ first.camera_to_world[:3, :3].T + first.camera_to_world[:3, 3]
    pose = second.camera_to_world
    other = (world - pose[:3, 3]) @ pose[:3, :3]
    ahead = other[:, 2] > 1e-6
    u2 = np.full(len(z), -1, dtype=np.int64)
    v2 = np.full(len(z), -1, dtype=np.int64)
    u2[ahead] = np.rint(k2[0, 0] * other[ahead, 0] / other[ahead, 2] + k2[0, 2]).astype(np.int64)
    v2[ahead] = np.rint(k2[1, 1] * other[ahead, 1] / other[ahead, 2] + k2[1, 2]).astype(np.int64)
    inside = ahead & (u2 >= 0) & (u2 < cols) & (v2 >= 0) & (v2 < rows)
    seen = np.zeros(len(z), dtype=bool)
    depth_there = depth_second[v2[inside], u2[inside]]
    seen[inside] = (depth_there > 0) & (np.abs(depth_there - other[inside, 2]) < tolerance + 0.01 * other[inside, 2])
    return np.stack([v[seen] * cols + u[seen], v2[seen] * cols + u2[seen]], axis=1)


def info_nce(first: torch.Tensor, second: torch.Tensor, temperature: float) -> torch.Tensor:
    """Symmetric InfoNCE of (M, C) feature pairs: row i of ``first`` should match row i of ``second``."""
    first, second = F.normalize(first, dim=1), F.normalize(second, dim=1)
    logits = first @ second.T / temperature
    target = torch.arange(len(first), device=first.device)
    return (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target)) / 2


@dataclass
class PretrainReport:
    steps: int
    pairs: int
    losses: list[float]
    skipped: int  # pairs with too few correspondences


def pretrain_pixel_encoder(encoder: nn.Module, pairs: list[ViewPair], *, steps: int = 2000, lr: float = 1e-3,
                           samples: int = 1024, temperature: float = 0.07, min_correspondences: int = 64,
                           brightness: float = 0.2, seed: int = 0, device: str | torch.device = "cpu",
                           progress: bool = True) -> PretrainReport:
    """Train ``encoder`` (image_encoder contract: (B, 3, 240, 320) in [0, 1] -> (B, C, 120, 160)) for
    ``steps`` steps, one view pair each, drawn with ``seed``; each image's brightness is scaled by a
    factor in [1 - ``brightness``, 1 + ``brightness``] so features do not hinge on exposure."""
    from tqdm import tqdm

    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    encoder.to(device).train().requires_grad_(True)
    optimizer = torch.optim.Adam(encoder.parameters(), lr=lr)
    losses, skipped = [], 0
    bar = tqdm(range(steps), desc="pixel encoder pre-training", unit="step", disable=not progress)
    for _ in bar:
        pair = pairs[int(rng.integers(len(pairs)))]
        if rng.random() < 0.5:
            pair = ViewPair(pair.second, pair.first)
        depths = [resize_depth(c.read_depth(), FEATURE_SIZE).numpy() for c in (pair.first, pair.second)]
        matches = pixel_correspondences(pair.first, pair.second, *depths)
        if len(matches) < min_correspondences:
            skipped += 1
            continue
        matches = matches[rng.choice(len(matches), min(samples, len(matches)), replace=False)]
        scale = torch.from_numpy(1 + rng.uniform(-brightness, brightness, size=(2, 1, 1, 1)).astype(np.float32))
        images = torch.stack([preprocess_color(c.read_color(), IMAGE_SIZE) for c in (pair.first, pair.second)])
        features = encoder((images * scale).clamp(0, 1).to(device)).flatten(2)  # (2, C, rows * cols)
        index = torch.from_numpy(matches).to(device)
        loss = info_nce(features[0][:, index[:, 0]].T, features[1][:, index[:, 1]].T, temperature)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
        bar.set_postfix(loss=f"{np.mean(losses[-50:]):.3f}")
    encoder.eval().requires_grad_(False)
    return PretrainReport(steps=steps, pairs=len(pairs), losses=losses, skipped=skipped)


def correspondence_accuracy(encoder: nn.Module, pairs: list[ViewPair], samples: int = 1024, seed: int = 0,
                            device: str | torch.device = "cpu") -> float:
    """How often a sampled pixel's nearest feature among the sampled partners is its own partner
    (chance: 1 / ``samples``), averaged over ``pairs``: a check that pre-training learnt something."""
    rng = np.random.default_rng(seed)
    hits, total = 0, 0
    encoder.to(device).eval()
    with torch.no_grad():
        for pair in pairs:
            depths = [resize_depth(c.read_depth(), FEATURE_SIZE).numpy() for c in (pair.first, pair.second)]
            matches = pixel_correspondences(pair.first, pair.second, *depths)
            if len(matches) < 2:
                continue
            matches = matches[rng.choice(len(matches), min(samples, len(matches)), replace=False)]
            images = torch.stack([preprocess_color(c.read_color(), IMAGE_SIZE) for c in (pair.first, pair.second)])
            features = F.normalize(encoder(images.to(device)).flatten(2), dim=1)
            index = torch.from_numpy(matches).to(device)
            similarity = features[0][:, index[:, 0]].T @ features[1][:, index[:, 1]]
            hits += int((similarity.argmax(dim=1) == torch.arange(len(matches), device=device)).sum())
            total += len(matches)
    return hits / max(total, 1)
