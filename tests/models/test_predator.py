"""Model ``predator``: the pipeline (sampling + RANSAC) on analytic cases, official checkpoints through
the checkpoint layer, the success rule, and ``coff register`` with Predator weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from coff.checkpoints import CheckpointError, export_official_state_dict, load_checkpoint
from coff.data.io import PointCloudError
from coff.models.predator import PredatorModel
from coff.registry import build
from tests.cli.test_register import EXAMPLE, run_cli

SMALL = {"backbone": {"name": "predator", "init_dim": 16, "gnn_dim": 32, "voxel_size": 0.05},
         "matcher": {"name": "predator_sampling", "num_points": 2000},
         "estimator": {"name": "ransac", "confidence": 1.0, "max_iterations": 5000, "refine_iterations": 0,
                       "seed": 0, "min_inlier_ratio": 0.05},
         "pyramid": {"voxel_size": 0.05, "neighbor_limits": [30, 30, 30, 30]}}


@pytest.fixture(scope="module")
def small_model():
    torch.manual_seed(0)
    return build("model", {"name": "predator", **SMALL}).eval()


def test_a_copy_registers_near_the_identity_even_with_random_weights(small_model):
    """Identical clouds get identical descriptors, so the samples drawn on both sides match exactly;
    RANSAC scores hypotheses by how many sampled src points land near any sampled ref point (the
    official rule), which leaves it a few tenths of a degree from the identity on 2000 samples."""
    points = np.load(EXAMPLE / "ref.npy")[::4]
    with torch.no_grad():
        out = small_model.register_points(points, points.copy())
    assert out.estimate.success, out.estimate.reason
    transform = out.estimate.transform.numpy()
    angle = np.degrees(np.arccos(np.clip((np.trace(transform[:3, :3]) - 1) / 2, -1, 1)))
    assert angle < 1.5 and np.linalg.norm(transform[:3, 3]) < 0.03
    exact = torch.linalg.norm(out.correspondences.ref_points - out.correspondences.src_points, dim=1) < 1e-9
    assert float(exact.float().mean()) > 0.3  # a src sample whose point was drawn on the ref side finds it


def test_random_weights_on_a_real_pair_give_a_failed_registration_with_its_reason(small_model):
    ref, src = np.load(EXAMPLE / "ref.npy"), np.load(EXAMPLE / "src.npy")
    with torch.no_grad():
        out = small_model.register_points(ref, src)
    assert not out.estimate.success and "agree with the RANSAC estimate" in out.estimate.reason


def test_too_few_points_is_a_clear_error(small_model):
    with pytest.raises(PointCloudError, match="too few points for this model: \\d+ nodes at the coarsest level"):
        small_model.register_points(np.random.default_rng(0).uniform(0, 0.3, (300, 3)), np.load(EXAMPLE / "src.npy"))


def test_official_checkpoint_layouts_load_through_the_checkpoint_layer(tmp_path, small_model):
    state = export_official_state_dict(small_model, "predator")
    assert "encoder_blocks.0.KPConv.weights" in state and "epsilon" in state
    snapshot = tmp_path / "snapshot.pth"
    torch.save({"epoch": 3, "state_dict": state, "best_loss": 1.0}, snapshot)  # the official trainer's snapshot
    bare = tmp_path / "bare.pth"
    torch.save(state, bare)
    for path in (snapshot, bare):
        model = build("model", {"name": "predator", **SMALL})
        load_checkpoint(model, path)
        assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), small_model.state_dict().values()))


def test_a_checkpoint_of_another_architecture_names_what_differs(shared_path, small_model):
    with pytest.raises(CheckpointError) as error:
        load_checkpoint(small_model, shared_path("fixtures", "geotransformer_3dmatch") / "weights.pt")
    message = str(error.value)
    assert "looks like an official GeoTransformer checkpoint" in message and "needs model=geotransformer" in message
    assert "missing from the checkpoint:" in message and "encoder_blocks.0.KPConv.weights" in message  # official names


def test_output_fields_and_sampling_record(small_model):
    ref, src = np.load(EXAMPLE / "ref.npy"), np.load(EXAMPLE / "src.npy")
    with torch.no_grad():
        out = small_model(small_model.build_pyramid(ref, src))
    assert out.ref_sample_index.shape == (2000,) and out.src_sample_index.shape == (2000,)
    assert torch.equal(out.src_corr_points, out.src_points[out.src_sample_index])
    assert out.estimated_transform.shape == (4, 4) and out.ref_feats_c.shape[1] == 32
    training = small_model(small_model.build_pyramid(ref, src), estimate=False)
    assert training.estimated_transform is None and not training.registration_success


def test_register_with_an_untrained_official_checkpoint_reports_a_failure(tmp_path):
    torch.manual_seed(0)
    checkpoint = tmp_path / "predator_untrained.pth"
    torch.save({"state_dict": export_official_state_dict(PredatorModel(), "predator")}, checkpoint)
    out = tmp_path / "r.json"
    proc = run_cli("register", EXAMPLE / "ref.npy", EXAMPLE / "src.npy", "--checkpoint", checkpoint, "model=predator",
                   "matcher.num_points=1000", "--out", out)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(out.read_text())
    assert result["success"] is False and "agree with the RANSAC estimate" in result["reason"]
    assert result["pipeline"] == "predator" and result["num_correspondences"] == 1000
    for key in ("transform", "num_inliers", "inlier_ratio", "fitness", "inlier_rmse"):
        assert key in result


def test_register_with_a_wrong_architecture_checkpoint_is_one_line_and_exit_2(shared_path):
    proc = run_cli("register", EXAMPLE / "ref.npy", EXAMPLE / "src.npy", "--checkpoint",
                   shared_path("fixtures", "geotransformer_3dmatch") / "weights.pt", "model=predator", "--quiet")
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: checkpoint") and "needs model=geotransformer" in lines[0]
