"""``coff register`` and ``coff.register``: the default pipeline on real data, outputs, and clear
errors for bad input (never a traceback, never a silently wrong result)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import coff
from coff.data.io import PointCloudError
from tests.conftest import REPO_ROOT

EXAMPLE = REPO_ROOT / "examples" / "redkitchen_0_6"


def run_cli(*args, timeout=300):
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "coff", *map(str, args)], capture_output=True, text=True, env=env,
                          timeout=timeout)


def rotation_error_deg(a, b):
    cos = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1))))


def test_default_pipeline_registers_the_demo_pair(shared_path, tmp_path):
    demo = shared_path("data", "geotransformer_demo")
    out = tmp_path / "r.json"
    proc = run_cli("register", demo / "ref.npy", demo / "src.npy", "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert "registration success" in proc.stdout and "maps SRC into REF" in proc.stdout
    result = json.loads(out.read_text())
    for key in ("transform", "success", "reason", "num_correspondences", "inlier_ratio", "fitness"):
        assert key in result
    transform, gt = np.array(result["transform"]), np.load(demo / "gt.npy")
    assert transform.shape == (4, 4) and result["success"] is True
    assert rotation_error_deg(transform, gt) < 5.0
    assert np.linalg.norm(transform[:3, 3] - gt[:3, 3]) < 0.10


def test_npz_output_holds_the_correspondences(tmp_path):
    out = tmp_path / "r.npz"
    proc = run_cli("register", EXAMPLE / "ref.npy", EXAMPLE / "src.npy", "--out", out, "estimator.max_iterations=5000")
    assert proc.returncode == 0, proc.stderr
    with np.load(out) as result:
        assert result["transform"].shape == (4, 4) and result["transform"].dtype == np.float64
        assert result["ref_corr_points"].shape == result["src_corr_points"].shape
        assert result["corr_scores"].shape[0] == int(result["num_correspondences"])


def test_rotated_copy_registers_to_its_exact_transform():
    points = np.load(EXAMPLE / "ref.npy")
    truth = np.eye(4)
    truth[:3, :3] = Rotation.from_euler("zyx", [40, -20, 10], degrees=True).as_matrix()
    truth[:3, 3] = [0.3, -0.2, 0.5]
    src = (points - truth[:3, 3]) @ truth[:3, :3]  # src = T^-1 ref, so T maps src onto ref
    result = coff.register(points, src, voxelize=False)
    assert result.success, result.reason
    # float32 inputs, and RANSAC refits on every correspondence within 5 cm (a few are near-misses)
    assert np.abs(result.transform - truth).max() < 1e-4
    assert result.inlier_ratio > 0.9 and result.fitness > 0.99 and result.inlier_rmse < 1e-4


def test_estimator_is_swappable_by_config():
    points = np.load(EXAMPLE / "ref.npy")
    shift = np.eye(4)
    shift[:3, 3] = [0.05, 0.0, 0.0]
    result = coff.register(points, points - shift[:3, 3], overrides=["estimator=svd", "matcher.mutual=true"], voxelize=False)
    assert np.abs(result.transform - shift).max() < 1e-4


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda d: d / "absent.ply", "no such file"),
        (lambda d: (d / "cloud.xyz").write_text("0 0 0\n") and d / "cloud.xyz", "unsupported file type '.xyz'"),
        (lambda d: np.save(d / "empty.npy", np.zeros((0, 3))) or d / "empty.npy", "empty"),
        (lambda d: np.save(d / "nan.npy", np.r_[np.random.rand(50, 3), [[np.nan, 0, 0]]]) or d / "nan.npy", "NaN"),
        (lambda d: np.save(d / "mm.npy", np.random.rand(500, 3) * 3000.0) or d / "mm.npy", "millimetres"),
        (lambda d: np.save(d / "flat.npy", np.random.rand(20, 2)) or d / "flat.npy", "shape"),
    ],
    ids=["missing", "extension", "empty", "nan", "millimetres", "shape"],
)
def test_bad_input_is_one_clear_line(tmp_path, make, message):
    bad = make(tmp_path)
    proc = run_cli("register", bad, EXAMPLE / "src.npy", timeout=120)
    assert proc.returncode == 2
    assert message in proc.stderr and str(bad) in proc.stderr
    assert "Traceback" not in proc.stderr


def test_unknown_plugins_list_the_known_ones():
    proc = run_cli("register", EXAMPLE / "ref.npy", EXAMPLE / "src.npy", "estimator=nope", timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "lgr" in proc.stderr and "ransac" in proc.stderr and "svd" in proc.stderr
    proc = run_cli("register", EXAMPLE / "ref.npy", EXAMPLE / "src.npy", "estimator.name=nope", timeout=120)
    assert proc.returncode == 2 and "unknown estimator 'nope'; known estimator plugins: " in proc.stderr


def test_learned_model_needs_weights_and_a_fitting_checkpoint(shared_path, tmp_path):
    proc = run_cli("register", EXAMPLE / "ref.npy", EXAMPLE / "src.npy", "model=geotransformer", timeout=120)
    assert proc.returncode == 2 and "needs weights: pass --checkpoint" in proc.stderr
    coff_weights = shared_path("fixtures", "coff_3dmatch") / "weights_partial.pt"
    proc = run_cli("register", EXAMPLE / "ref.npy", EXAMPLE / "src.npy", "--checkpoint", coff_weights, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "does not fit this model (geotransformer layout)" in proc.stderr and "model=coff" in proc.stderr


def test_learned_model_runs_from_an_official_checkpoint(shared_path):
    weights = shared_path("fixtures", "geotransformer_3dmatch") / "weights.pt"  # seeded random weights
    result = coff.register(EXAMPLE / "ref.npy", EXAMPLE / "src.npy", checkpoint=weights)
    assert result.pipeline == "geotransformer" and result.transform.shape == (4, 4)
    assert result.num_correspondences > 0 and isinstance(result.success, bool) and result.reason
    # the transform is meaningless with random weights, but it is a rigid motion
    assert np.allclose(result.transform[:3, :3] @ result.transform[:3, :3].T, np.eye(3), atol=1e-5)


def test_too_few_points_for_the_learned_model(shared_path):
    weights = shared_path("fixtures", "geotransformer_3dmatch") / "weights.pt"
    small = np.random.default_rng(0).random((300, 3)) * 0.12  # at most 27 cells of 5 cm
    with pytest.raises(PointCloudError, match="REF: too few points for this model"):
        coff.register(small, np.load(EXAMPLE / "src.npy"), checkpoint=weights)


def test_degenerate_correspondences_give_a_failed_result():
    line = np.zeros((400, 3))
    line[:, 0] = np.linspace(0.0, 4.0, 400)
    result = coff.register(line, line + [0.0, 0.0, 0.01], overrides=["estimator=svd"], voxelize=False)
    assert result.success is False and result.reason


def test_cuda_request_without_a_gpu_is_a_clear_error():
    if __import__("torch").cuda.is_available():
        pytest.skip("a CUDA device is present")
    proc = run_cli("register", EXAMPLE / "ref.npy", EXAMPLE / "src.npy", "--device", "cuda", timeout=120)
    assert proc.returncode == 2 and "no CUDA device is available" in proc.stderr
