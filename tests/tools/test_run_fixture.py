"""The fixture-runner contract: ``python -m coff.tools.run_fixture FIXTURE_DIR OUT.npz`` reproduces the
official outputs of every model fixture, GeoTransformer, CoFF or Predator layout (SPEC 18)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import REPO_ROOT, SHARED_DIR
from tests.fixture_utils import model_fixture_dirs, relative_error

FIXTURE_DIRS = model_fixture_dirs(SHARED_DIR / "fixtures") if (SHARED_DIR / "fixtures").is_dir() else []
# Correspondence sets and index tensors must be identical; these are compared exactly.
EXACT_FLOAT_KEYS = {"ref_points_c", "src_points_c", "ref_points_f", "src_points_f", "ref_node_corr_knn_points",
                    "src_node_corr_knn_points", "ref_corr_points", "src_corr_points"}
# Estimated transforms: 1e-5 absolute, or for RANSAC's (a random search) 2 degrees / 5 cm.
TRANSFORM_KEYS = {"estimated_transform"}
RANSAC_KEYS = {"ransac_transform", "ransac_transform_run2"}
# Not outputs: the fixture's record of the draw Predator's circle loss made (tests/losses feed it in).
LOSS_INPUT_PREFIX = "loss_"


def rotation_translation_error(actual: np.ndarray, expected: np.ndarray) -> tuple[float, float]:
    """Angle (degrees) between the rotations and distance between the translations of two 4x4 transforms."""
    cos = (np.trace(actual[:3, :3].T @ expected[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1)))), float(np.linalg.norm(actual[:3, 3] - expected[:3, 3]))


@pytest.fixture(scope="module", params=FIXTURE_DIRS or [None], ids=lambda p: p.name if p else "no-fixture")
def fixture_run(request, shared_path, tmp_path_factory):
    folder = request.param or shared_path("fixtures", "geotransformer_3dmatch")
    out = tmp_path_factory.mktemp("run_fixture") / "out.npz"
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-m", "coff.tools.run_fixture", str(folder), str(out)],
                          capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr
    with np.load(out) as ours, np.load(folder / "outputs.npz") as official:
        return {k: ours[k] for k in ours.files}, {k: official[k] for k in official.files}


def test_every_official_output_is_written(fixture_run):
    ours, official = fixture_run
    missing = [k for k in official if not k.startswith(("dbg_", LOSS_INPUT_PREFIX)) and k not in ours]
    assert not missing


def test_outputs_match_official(fixture_run):
    ours, official = fixture_run
    failures = []
    for key, expected in official.items():
        if key.startswith(("dbg_", LOSS_INPUT_PREFIX)):
            continue
        actual = ours[key]
        if actual.shape != expected.shape:
            failures.append(f"{key}: shape {actual.shape} vs {expected.shape}")
        elif expected.dtype.kind in "biu" or key in EXACT_FLOAT_KEYS:
            if not np.array_equal(actual, expected):
                failures.append(f"{key}: {np.count_nonzero(actual != expected)} entries differ")
        elif key in TRANSFORM_KEYS:
            if np.abs(actual - expected).max() > 1e-5:
                failures.append(f"{key}: max abs error {np.abs(actual - expected).max():.3g}")
        elif key in RANSAC_KEYS:
            angle, distance = rotation_translation_error(actual, expected)
            if angle > 2.0 or distance > 0.05:
                failures.append(f"{key}: {angle:.3g} deg / {distance:.3g} m from the official RANSAC")
        elif (err := relative_error(actual, expected)) > 1e-5:
            failures.append(f"{key}: relative error {err:.3g}")
    assert not failures, "\n".join(failures)


def test_bad_fixture_folder_is_a_clear_error(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "coff.tools.run_fixture", str(tmp_path), str(tmp_path / "o.npz")],
                          capture_output=True, text=True, cwd=REPO_ROOT, timeout=300)
    assert proc.returncode == 2
    assert "missing config.json" in proc.stderr and "Traceback" not in proc.stderr
