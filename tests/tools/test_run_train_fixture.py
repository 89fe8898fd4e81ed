"""The training-parity contract (issue H): ``python -m coff.tools.run_train_fixture FIXTURE_DIR OUT_DIR``
runs the project's own training step (the Lightning module, the registered losses, plain Adam) on the
official GeoTransformer training fixture and reproduces its step-0 losses and gradients and its Adam
trajectory."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import REPO_ROOT


@pytest.mark.slow  # nine full-size GeoTransformer training steps on CPU: ~3 min
def test_the_training_step_follows_the_official_trajectory(shared_path, tmp_path):
    fixture = shared_path("fixtures", "geotransformer_train_3dmatch")
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    subprocess.run([sys.executable, "-m", "coff.tools.run_train_fixture", str(fixture), str(tmp_path)], check=True,
                   env=env, capture_output=True, text=True, timeout=1800)

    official = json.loads((fixture / "losses.json").read_text())
    ours = json.loads((tmp_path / "losses.json").read_text())
    for key in ("loss", "c_loss", "f_loss"):
        assert abs(ours[key] - official[key]) <= 1e-6 * abs(official[key]), key

    with np.load(fixture / "grads.npz") as expected, np.load(tmp_path / "grads.npz") as actual:
        assert set(actual.files) == set(expected.files)
        for key in expected.files:
            norm = np.linalg.norm(expected[key])
            if norm > 1e-5:
                assert np.linalg.norm(actual[key] - expected[key]) <= 1e-4 * norm, key

    expected_steps = json.loads((fixture / "trajectory.json").read_text())
    steps = json.loads((tmp_path / "trajectory.json").read_text())
    assert [s["step"] for s in steps] == [s["step"] for s in expected_steps]
    for got, want in zip(steps, expected_steps):
        for key in ("loss", "c_loss", "f_loss"):
            assert abs(got[key] - want[key]) <= 1e-4 * abs(want[key]), (got["step"], key, got[key], want[key])
        # the feature spreads (a std over superpoints) amplify Adam's float32 drift most: measured 4e-4
        # relative at step 5 while the losses stay within 5e-5; the fixture's README expects the growth
        spread_tolerance = 1e-4 if got["step"] <= 2 else 1e-3
        for key in ("ref_spread", "src_spread"):
            assert abs(got[key] - want[key]) <= spread_tolerance * abs(want[key]), (got["step"], key, got[key], want[key])
