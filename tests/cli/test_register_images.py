"""``coff register`` with RGB-D views: the shipped CoFF model (trained by this project on the
synthetic benchmark, docs/results.md) is the default, on the bundled synthetic pair with images."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from coff.api import DEFAULT_IMAGE_MODEL
from coff.checkpoints import embedded_config, load_checkpoint
from coff.registry import build
from tests.cli.test_register import rotation_error_deg, run_cli
from tests.conftest import REPO_ROOT

EXAMPLE = REPO_ROOT / "examples" / "synthetic_pair"


def test_the_shipped_model_is_small_self_contained_and_loads():
    assert DEFAULT_IMAGE_MODEL.stat().st_size <= 20 * 2**20
    config = embedded_config(DEFAULT_IMAGE_MODEL)
    assert config["name"] == "coff" and config["select"] == "all_valid"  # never the ground-truth path
    assert config["pixel_encoder"]["checkpoint"] is None  # its weights are inside
    model = build("model", config)
    load_checkpoint(model, DEFAULT_IMAGE_MODEL)
    encoder = torch.load(DEFAULT_IMAGE_MODEL, weights_only=True)["model"]
    assert any(k.startswith("pixel_encoder.") for k in encoder)


def test_register_with_views_uses_the_shipped_coff_model_and_draws_the_result(tmp_path):
    out, picture = tmp_path / "r.json", tmp_path / "r.png"
    proc = run_cli("register", EXAMPLE / "ref.npz", EXAMPLE / "src.npz", "--ref-views", EXAMPLE / "ref_views.json",
                   "--src-views", EXAMPLE / "src_views.json", "--out", out, "--plot", picture)
    assert proc.returncode == 0, proc.stderr
    assert "[coff" in proc.stdout.lower() or "coff" in json.loads(out.read_text())["pipeline"].lower()
    result = json.loads(out.read_text())
    transform, gt = np.array(result["transform"]), np.loadtxt(EXAMPLE / "gt.txt")
    assert result["success"] is True
    assert rotation_error_deg(transform, gt) < 5.0 and np.linalg.norm(transform[:3, 3] - gt[:3, 3]) < 0.2
    assert picture.stat().st_size > 10_000


def test_views_with_a_geometry_only_model_are_refused():
    proc = run_cli("register", EXAMPLE / "ref.npz", EXAMPLE / "src.npz", "--ref-views", EXAMPLE / "ref_views.json",
                   "--src-views", EXAMPLE / "src_views.json", "model=feature_matching")
    assert proc.returncode == 2 and "does not use images" in proc.stderr


@pytest.mark.parametrize("flag", ["--plot"])
def test_picture_must_be_png(tmp_path, flag):
    proc = run_cli("register", EXAMPLE / "ref.npz", EXAMPLE / "src.npz", flag, tmp_path / "r.jpg")
    assert proc.returncode == 2 and "must end in .png" in proc.stderr
