"""The one registry mechanism: registration, lookup errors, argument checks, entry-point plugins."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from coff.config import compose
from coff.registry import KINDS, PluginError, Registry, build, check_config, registry, reload_entry_points
from tests.conftest import REPO_ROOT


def test_register_get_and_build():
    reg = Registry("estimator")

    @reg.register("scaled")
    class Scaled:
        def __init__(self, factor: float = 1.0):
            self.factor = factor

    assert reg.get("scaled") is Scaled
    assert reg.build({"name": "scaled", "factor": 2.0}).factor == 2.0
    assert reg.build("scaled").factor == 1.0
    with pytest.raises(PluginError, match="estimator 'scaled' got unknown argument\\(s\\) facto; it accepts: factor"):
        reg.build({"name": "scaled", "facto": 2.0})
    with pytest.raises(PluginError, match="config has no 'name' key"):
        reg.build({"factor": 2.0})


def test_argument_types_come_from_the_signature():
    reg = Registry("estimator")

    @reg.register("typed")
    class Typed:
        def __init__(self, iterations: int = 10, threshold: float = 0.1, limit: int | None = None,
                     mode: str = "a", axes: list[int] | None = None, anything=None):
            pass

    reg.build({"name": "typed", "iterations": 5, "threshold": 1, "limit": None, "axes": [1, 2], "anything": "x"})
    for key, value, expected in (("iterations", "abc", "int"), ("iterations", 2.5, "int"), ("iterations", True, "int"),
                                 ("threshold", "0.1", "float"), ("limit", "x", "int or null"), ("mode", 3, "str"),
                                 ("axes", 3, "list")):
        with pytest.raises(PluginError, match=f"estimator.{key}: expected {expected}"):
            reg.build({"name": "typed", key: value})


def test_a_composed_config_is_checked_before_anything_is_built():
    with pytest.raises(PluginError, match=r"estimator.max_iterations: expected int, got 'abc' \(str\) \[estimator 'ransac'\]"):
        check_config("model", compose("register", ["estimator.max_iterations=abc"]).model)
    with pytest.raises(PluginError, match=r"image_encoder.checkpoint: expected str or null, got 5"):
        check_config("model", compose("register", ["model=coff", "pixel_encoder.checkpoint=5"]).model)
    for model in ("feature_matching", "geotransformer", "coff", "predator", "coff_predator"):
        check_config("model", compose("register", [f"model={model}"]).model)


def test_unknown_names_list_the_known_ones():
    with pytest.raises(PluginError) as info:
        registry("estimator").get("ransak")
    message = str(info.value)
    assert "unknown estimator 'ransak'" in message
    for name in ("lgr", "ransac", "svd"):
        assert name in message
    with pytest.raises(PluginError, match="unknown plugin kind 'estimators'"):
        registry("estimators")


def test_a_name_cannot_be_taken_twice():
    reg = Registry("fusion")
    reg.register("x", lambda: 1)
    with pytest.raises(PluginError, match="already registered"):
        reg.register("x", lambda: 2)


def test_builtin_plugins_are_registered():
    assert {"kpconv_fpn", "fpfh"} <= set(registry("backbone").names())
    assert {"geotransformer", "mutual_nn"} <= set(registry("matcher").names())
    assert {"lgr", "svd", "ransac"} <= set(registry("estimator").names())
    assert {"geotransformer", "feature_matching"} <= set(registry("model").names())
    assert set(KINDS) >= {"backbone", "matcher", "estimator", "image_encoder", "view_selector", "patch_builder",
                          "fusion", "dataset", "loss", "metric"}


@pytest.fixture()
def plugin_distribution(tmp_path, monkeypatch):
    """A throw-away installed distribution: a package plus a dist-info with entry_points.txt."""
    pkg = tmp_path / "coff_test_plugin"
    (pkg / "conf" / "estimator").mkdir(parents=True)
    (pkg / "__init__.py").write_text(textwrap.dedent('''
        import torch
        from coff.containers import TransformEstimate

        class ShiftEstimator:
            """Returns a fixed translation: easy to recognise in a result."""
            def __init__(self, shift: float = 1.0, inlier_threshold: float = 0.1):
                self.shift, self.inlier_threshold = shift, inlier_threshold
            def __call__(self, corr):
                transform = torch.eye(4, dtype=torch.float64)
                transform[0, 3] = self.shift
                return TransformEstimate(transform, success=False, reason="test plugin", num_inliers=0)
    '''))
    (pkg / "more.py").write_text(textwrap.dedent('''
        from coff.registry import register
        from coff.fusion.none import NoFusion

        @register("fusion", "test_identity")
        class TestIdentityFusion(NoFusion):
            pass
    '''))
    (pkg / "conf" / "__init__.py").write_text("")
    (pkg / "conf" / "estimator" / "shift.yaml").write_text("name: shift_test\nshift: 2.5\n")
    dist = tmp_path / "coff_test_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: coff-test-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(
        "[coff.plugins]\nestimator.shift_test = coff_test_plugin:ShiftEstimator\nmore = coff_test_plugin.more\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    reload_entry_points()
    return tmp_path


def test_entry_point_plugins_register(plugin_distribution):
    assert registry("estimator").get("shift_test").__name__ == "ShiftEstimator"
    assert "entry point of coff-test-plugin" in registry("estimator").origin("shift_test")
    assert "test_identity" in registry("fusion").names()  # registered by importing the module entry point
    assert build("estimator", {"name": "shift_test", "shift": 3.0}).shift == 3.0


def test_entry_point_plugin_is_usable_from_a_hydra_config(plugin_distribution):
    from coff.api import build_pipeline

    cfg = compose("register", ["hydra.searchpath=[pkg://coff_test_plugin.conf]", "estimator=shift"])
    assert cfg.estimator.name == "shift_test" and cfg.model.estimator.shift == 2.5
    pipeline = build_pipeline(cfg, device="cpu")
    assert type(pipeline.estimator).__name__ == "ShiftEstimator" and pipeline.estimator.shift == 2.5


def test_coff_plugins_lists_registries_and_entry_points(plugin_distribution):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(plugin_distribution), str(REPO_ROOT)]))
    proc = subprocess.run([sys.executable, "-m", "coff", "plugins"], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    for line in ("backbone:", "matcher:", "estimator:", "kpconv_fpn", "geotransformer", "lgr", "ransac", "svd", "shift_test",
                 "image_encoder:", "pri3d_res50unet", "small_unet", "lcd_patchnet", "view_selector:", "complement",
                 "mean", "random", "patch_builder:", "bbox_largest", "fusion:", "linear_concat", "coff"):
        assert line in proc.stdout
    listed = {}
    for row in proc.stdout.splitlines():
        if row.endswith(":") and not row.startswith(" "):
            kind = row[:-1]
        elif row.strip():
            listed.setdefault(kind, set()).add(row.split()[0])
    assert "predator" in listed["backbone"] and "predator_sampling" in listed["matcher"]
    assert {"predator", "coff_predator"} <= listed["model"]
    assert {"predator_circle", "overlap_bce", "saliency_bce", "predator_total"} <= listed["loss"]


def test_a_broken_entry_point_names_itself(tmp_path, monkeypatch):
    dist = tmp_path / "broken_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[coff.plugins]\nbackbone.nope = no_such_module:Net\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(PluginError, match="could not load plugin entry point 'backbone.nope = no_such_module:Net' of broken-plugin"):
        reload_entry_points()
