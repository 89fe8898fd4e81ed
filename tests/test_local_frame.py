"""Georeferenced coordinates: a pair and its copies moved by 100 m and by 500 km (UTM-like offsets,
where float32 has ~6 cm resolution) register the same, for every model family (``coff.register``
works in each cloud's local frame, in float64, and composes the transform back)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import coff
from coff.api import DEFAULT_IMAGE_MODEL, LocalFrame
from coff.checkpoints import save_checkpoint
from coff.config import compose
from coff.data.cameras import FragmentViews
from coff.registry import build
from tests.conftest import REPO_ROOT

REDKITCHEN = REPO_ROOT / "examples" / "redkitchen_0_6"
SYNTHETIC = REPO_ROOT / "examples" / "synthetic_pair"
# (ref offset, src offset): the source alone moved by 100 m, both by 500 km (UTM easting / northing).
# Whole metres: the local coordinates are then bit-identical; other offsets round them differently
# in float32 (sub-micrometre), which RANSAC's consensus may turn into slightly different inliers.
OFFSETS = [(np.zeros(3), np.array([100.0, 0.0, 0.0])),
           (np.array([512_345.0, 4_201_337.0, 110.0]), np.array([512_345.0, 4_201_337.0, 110.0]))]


def _move(offset: np.ndarray) -> np.ndarray:
    move = np.eye(4)
    move[:3, 3] = offset
    return move


def _assert_same_registration(base, moved, src, ref_offset, src_offset):
    """``moved`` (of the clouds moved by the offsets) equals ``base`` seen in the moved frames: the
    same rotation to 1e-6 and the same place for every src point to 1 mm. (The translation vector
    itself is not compared: at 4e6 m from the origin a 1e-9 rotation difference moves it by 4 mm.)"""
    expected = _move(ref_offset) @ base.transform @ _move(-src_offset)
    assert moved.success == base.success and moved.num_inliers == base.num_inliers
    np.testing.assert_allclose(moved.transform[:3, :3], expected[:3, :3], rtol=0, atol=1e-6)
    placed = (src + src_offset) @ moved.transform[:3, :3].T + moved.transform[:3, 3]
    expected_placed = src @ base.transform[:3, :3].T + base.transform[:3, 3] + ref_offset
    assert np.abs(placed - expected_placed).max() < 1e-3


def _check_family(ref, src, **kwargs):
    base = coff.register(ref, src, **kwargs)
    for ref_offset, src_offset in OFFSETS:
        extra = {}
        if "ref_views" in kwargs:
            extra = {"ref_views": kwargs["ref_views"].shifted(-ref_offset),
                     "src_views": kwargs["src_views"].shifted(-src_offset)}
        moved = coff.register(ref + ref_offset, src + src_offset, **{**kwargs, **extra})
        _assert_same_registration(base, moved, src, ref_offset, src_offset)
    return base


def _seeded_checkpoint(tmp_path, model_name):
    cfg = compose("register", [f"model={model_name}"])
    torch.manual_seed(0)
    model = build("model", cfg.model)
    from omegaconf import OmegaConf

    path = tmp_path / f"{model_name}.pth"
    save_checkpoint(model, path, config=OmegaConf.to_container(cfg.model, resolve=True))
    return path


def _redkitchen():
    return (np.load(REDKITCHEN / "ref.npy").astype(np.float64), np.load(REDKITCHEN / "src.npy").astype(np.float64))


def test_local_frame_composes_back_exactly():
    rng = np.random.default_rng(0)
    ref, src = rng.normal(size=(100, 3)) + 5e5, rng.normal(size=(80, 3)) - 3e5
    frame = LocalFrame.of(ref, src)
    local = np.eye(4)
    local[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    local[:3, 3] = [1, 2, 3]
    transform = frame.to_input_frame(local)
    src_local = src - frame.src_origin
    np.testing.assert_allclose(src @ transform[:3, :3].T + transform[:3, 3],
                               src_local @ local[:3, :3].T + local[:3, 3] + frame.ref_origin, atol=1e-8)


def test_classical_pipeline_is_offset_invariant():
    base = _check_family(*_redkitchen())
    assert base.success


def test_moved_views_see_the_same_pixels():
    views = FragmentViews.from_json(SYNTHETIC / "ref_views.json")
    points = np.load(SYNTHETIC / "ref.npz")["xyz"].astype(np.float64)
    offset = np.array([512_345.25, 4_201_337.5, 110.0])  # any offset, for the views
    for view in range(len(views)):
        np.testing.assert_allclose(views.shifted(-offset).to_camera(points + offset, view),
                                   views.to_camera(points, view), atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("model_name", ["geotransformer", "predator"])
def test_learned_geometry_models_are_offset_invariant(tmp_path, model_name):
    ref, src = _redkitchen()
    _check_family(ref, src, checkpoint=_seeded_checkpoint(tmp_path, model_name), overrides=[f"model={model_name}"])


@pytest.mark.slow
def test_coff_with_views_is_offset_invariant():
    ref = np.load(SYNTHETIC / "ref.npz")["xyz"].astype(np.float64)
    src = np.load(SYNTHETIC / "src.npz")["xyz"].astype(np.float64)
    views = {"ref_views": FragmentViews.from_json(SYNTHETIC / "ref_views.json"),
             "src_views": FragmentViews.from_json(SYNTHETIC / "src_views.json")}
    base = _check_family(ref, src, checkpoint=DEFAULT_IMAGE_MODEL, **views)
    assert base.success
