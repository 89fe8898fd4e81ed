"""``coff.api``: which model config a checkpoint gives, checks that come before any model loads, and
registrations that must not be trusted (cameras that see nothing)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

import coff
import coff.api
from coff.api import DEFAULT_IMAGE_MODEL, pipeline_config
from coff.checkpoints import save_checkpoint
from coff.config import ConfigError, compose
from coff.data.cameras import CameraError
from coff.data.io import PointCloudError
from coff.models.cross_modal import MIN_IMAGE_COVERAGE, coverage_warnings
from coff.registry import PluginError, build
from tests.conftest import REPO_ROOT

REDKITCHEN = REPO_ROOT / "examples" / "redkitchen_0_6"
SYNTHETIC = REPO_ROOT / "examples" / "synthetic_pair"


@pytest.fixture
def trained_checkpoint(tmp_path):
    """A checkpoint as ``coff train`` writes it, of a GeoTransformer narrower than the preset."""
    cfg = compose("register", ["model=geotransformer", "backbone.init_dim=32", "backbone.output_dim=128",
                                  "backbone.group_norm=8"])
    torch.manual_seed(0)
    model = build("model", cfg.model)
    path = tmp_path / "model.pth"
    save_checkpoint(model, path, config=OmegaConf.to_container(cfg.model, resolve=True))
    return path


def test_the_checkpoint_config_wins_over_its_own_model_name(trained_checkpoint):
    for overrides in ([], ["model=geotransformer"]):  # what `coff eval --model geotransformer` passes
        cfg = pipeline_config(overrides, trained_checkpoint)
        assert cfg.model.backbone.init_dim == 32 and cfg.model.backbone.output_dim == 128
    cfg = pipeline_config(["model=geotransformer", "model.backbone.init_dim=64"], trained_checkpoint)
    assert cfg.model.backbone.init_dim == 64 and cfg.model.backbone.output_dim == 128
    cfg = pipeline_config(["estimator=svd"], trained_checkpoint)  # a swapped stage applies on top
    assert cfg.model.estimator.name == "svd" and cfg.model.backbone.init_dim == 32
    cfg = pipeline_config(["estimator.acceptance_radius=0.2"], trained_checkpoint)
    assert cfg.model.estimator.acceptance_radius == 0.2 and cfg.model.estimator.name == "lgr"
    assert pipeline_config(["model=predator"], trained_checkpoint).model.name == "predator"  # another model: its preset


def test_a_checkpoint_naming_an_unknown_model_says_so(tmp_path):
    path = tmp_path / "odd.pth"
    torch.save({"model": {}, "config": {"name": "nope"}}, path)
    with pytest.raises(ConfigError, match=r"checkpoint .*odd.pth: its model config names model 'nope'"):
        pipeline_config([], path)


@pytest.fixture
def no_model_loads(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("the model was built before the input was checked")

    monkeypatch.setattr(coff.api, "build_pipeline", refuse)


@pytest.mark.parametrize("args, error, message", [
    ((REDKITCHEN / "absent.npy", REDKITCHEN / "src.npy"), PointCloudError, "absent.npy: no such file"),
    ((REDKITCHEN / "ref.npy", REDKITCHEN / "src.npy", {"overrides": ["estimator.max_iterations=abc"]}), PluginError,
     r"estimator.max_iterations: expected int, got 'abc'"),
    ((REDKITCHEN / "ref.npy", REDKITCHEN / "src.npy", {"overrides": ["model=coff"], "checkpoint": DEFAULT_IMAGE_MODEL}),
     ConfigError, "REF: no camera views given"),
    ((REDKITCHEN / "ref.npy", REDKITCHEN / "src.npy", {"ref_views": SYNTHETIC / "absent.json",
                                                       "src_views": SYNTHETIC / "src_views.json"}),
     CameraError, "absent.json: camera file not found"),
])
def test_bad_input_fails_before_the_model_loads(no_model_loads, args, error, message):
    *clouds, options = args if isinstance(args[-1], dict) else (*args, {})
    with pytest.raises(error, match=message):
        coff.register(*clouds, **options)


def test_coverage_below_the_threshold_is_a_warning_per_cloud_and_stage():
    coverage = {"ref_pixel_coverage": 0.9, "src_pixel_coverage": 0.1, "ref_patch_coverage": 1.0,
                "src_patch_coverage": MIN_IMAGE_COVERAGE}
    (warning,) = coverage_warnings(coverage, ("ref.npz", "src.npz"))
    assert warning.startswith("src.npz: only 10.0% of its points have a pixel feature")


@pytest.mark.slow
def test_cameras_that_see_nothing_give_a_flagged_result(tmp_path):
    """Views whose cameras look away from the points: the shipped CoFF model must not say success."""
    for side in ("ref", "src"):
        views = json.loads((SYNTHETIC / f"{side}_views.json").read_text())
        for view in views["views"]:
            pose = np.array(view["camera_to_world"])
            pose[:3, :3] = pose[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # turned round: looking backwards
            view["camera_to_world"] = pose.tolist()
            for key in ("color", "depth"):
                if view.get(key):
                    view[key] = str((SYNTHETIC / view[key]).resolve())
        views["fragment_to_world"] = json.loads((SYNTHETIC / f"{side}_views.json").read_text())["views"][0]["camera_to_world"]
        (tmp_path / f"{side}_views.json").write_text(json.dumps(views))
    result = coff.register(SYNTHETIC / "ref.npz", SYNTHETIC / "src.npz", ref_views=tmp_path / "ref_views.json",
                           src_views=tmp_path / "src_views.json")
    assert not result.success and result.warnings and "pixel feature" in result.reason
