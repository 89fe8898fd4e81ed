"""`coff train` on the tiny synthetic benchmark: a multirun sweep over two fusion modes, and an exact
resume (the steps after a resume repeat the uninterrupted run's losses bit for bit on CPU)."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from hydra import compose, initialize_config_module

from coff.checkpoints import embedded_config, load_checkpoint
from coff.registry import build
from coff.training.app import run_training
from coff.training.module import feature_spread

REPO_ROOT = Path(__file__).resolve().parents[2]


def _losses(run_dir: Path) -> dict[int, float]:
    """step -> training loss, from the run's CSV log."""
    (path,) = (run_dir / "logs").glob("version_*/metrics.csv")
    with open(path) as f:
        return {int(row["step"]): float(row["train/loss_step"]) for row in csv.DictReader(f) if row.get("train/loss_step")}


def _multirun(root: Path, sweep: Path, *overrides: str) -> list[Path]:
    """``coff train -m experiment=tiny_synthetic`` for 3 steps (one epoch of the 3 training pairs, then
    validation) with ``overrides``; the run folders, in job order."""
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-m", "coff.cli.main", "train", "-m", "experiment=tiny_synthetic",
                           f"data.train.root={root}", *overrides, "trainer.max_steps=3",
                           "trainer.enable_progress_bar=false", f"hydra.sweep.dir={sweep}"],
                          env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    return sorted(p for p in sweep.iterdir() if p.is_dir() and not p.name.startswith("."))


def test_multirun_over_two_fusion_modes_leaves_a_checkpoint_config_and_metrics_per_run(synthetic_tiny, tmp_path):
    runs = _multirun(synthetic_tiny[0], tmp_path / "sweep", "fusion=none,linear_concat")
    assert len(runs) == 2 and "fusion=none" in runs[0].name and "fusion=linear_concat" in runs[1].name
    for run, fusion in zip(runs, ("none", "linear_concat")):
        config = yaml.safe_load((run / "config.yaml").read_text())  # resolved
        assert config["fusion"]["name"] == fusion and config["model"]["fusion"]["name"] == fusion
        assert config["model"]["pyramid"]["neighbor_limits"]  # calibrated on the training pairs
        assert (run / "checkpoints" / "last.ckpt").is_file()
        metrics = json.loads((run / "metrics.json").read_text())
        assert metrics["train/loss_step"] > 0 and "val/rr" in metrics
        assert 0 < metrics["train/feat_spread_step"] < 1  # the collapse diagnostic is logged
        assert 0 <= metrics["train/pir_step"] <= 1  # and the share of coarse matches that are right
        assert sorted(_losses(run)) == [0, 1, 2]  # one epoch of the 3 training pairs, then validation
        model = build("model", embedded_config(run / "model.pth"))  # the final model carries its config
        load_checkpoint(model, run / "model.pth")
        assert type(model.fusion).__name__ == {"none": "NoFusion", "linear_concat": "LinearConcatFusion"}[fusion]


def test_multirun_trains_predator_and_coff_in_predator_with_their_official_recipes(synthetic_tiny, tmp_path):
    """``coff train -m experiment=tiny_synthetic model=predator,coff_predator``: the same Lightning
    module trains both, each with its family's loss and optimiser (Predator's SGD, no clipping)."""
    runs = _multirun(synthetic_tiny[0], tmp_path / "sweep", "model=predator,coff_predator")
    assert len(runs) == 2 and "model=predator" in runs[0].name and "model=coff_predator" in runs[1].name
    for run, name in zip(runs, ("predator", "coff_predator")):
        config = yaml.safe_load((run / "config.yaml").read_text())
        assert config["model"]["name"] == name and config["model"]["backbone"]["name"] == "predator"
        assert config["loss"]["name"] == "predator_total" and config["optim"]["optimizer"] == "sgd"
        assert config["optim"]["grad_clip"] is None and config["optim"]["momentum"] == 0.98
        assert config["model"]["backbone"]["init_dim"] == 32  # model_scale/mini_predator
        metrics = json.loads((run / "metrics.json").read_text())
        assert {"train/circle_step", "train/overlap_step", "train/saliency_weight_step", "val/recall", "val/rr"} <= set(metrics)
        assert 0 < metrics["train/feat_spread_step"] < 1
        assert ("train/img_step" in metrics) == (name == "coff_predator")
        model = build("model", embedded_config(run / "model.pth"))
        load_checkpoint(model, run / "model.pth")


@pytest.mark.parametrize("overrides, optimizer, clip", [
    (["model=geotransformer"], "adam", None),                 # the official GeoTransformer trainer does not clip
    (["experiment=mini_synthetic_geometry"], "adam", None),   # the geometry-only CPU preset neither
    (["model=coff"], "adam", 10.0),                           # CoFF's trainer clips at 10 (SPEC 10)
    (["experiment=mini_synthetic"], "adam", 10.0),
    (["model=predator"], "sgd", None),                        # Predator: SGD, no clipping (SPEC_PREDATOR 6)
    (["experiment=mini_synthetic_coff_predator"], "sgd", None),
])
def test_each_model_family_trains_with_its_official_optimiser(overrides, optimizer, clip):
    from coff.config import compose as compose_config

    optim = compose_config("train", overrides).optim
    assert optim.optimizer == optimizer and optim.grad_clip == clip


def test_feature_spread_is_zero_for_collapsed_features_and_positive_otherwise():
    generator = torch.Generator().manual_seed(0)
    spread = torch.nn.functional.normalize(torch.randn(50, 16, generator=generator), dim=1)
    collapsed = spread[:1].expand(50, 16)  # every superpoint the same feature
    assert feature_spread(collapsed) == 0.0
    assert feature_spread(spread) == pytest.approx(0.25, abs=0.02)  # ~1/sqrt(16) per channel for random unit rows
    assert feature_spread(spread[:1]) == 0.0  # one superpoint: nothing to spread


def _config(root: Path, *overrides: str):
    with initialize_config_module(version_base=None, config_module="coff.conf"):
        return compose("train", overrides=["experiment=tiny_synthetic", f"data.train.root={root}",
                                           "trainer.max_epochs=3", "trainer.limit_val_batches=0",
                                           "trainer.enable_progress_bar=false", *overrides])


def test_a_resumed_run_repeats_the_uninterrupted_losses(synthetic_tiny, tmp_path):
    root, _ = synthetic_tiny
    torch.set_num_threads(1)
    run_training(_config(root, "trainer.max_steps=4"), tmp_path / "whole")
    run_training(_config(root, "trainer.max_steps=2"), tmp_path / "stopped")  # stops mid-epoch (3 pairs per epoch)
    last = tmp_path / "stopped" / "checkpoints" / "last.ckpt"
    run_training(_config(root, "trainer.max_steps=4", f"ckpt_path={last}"), tmp_path / "resumed")
    whole, stopped, resumed = (_losses(tmp_path / name) for name in ("whole", "stopped", "resumed"))
    assert sorted(whole) == [0, 1, 2, 3] and sorted(resumed) == [2, 3]
    assert stopped == {k: whole[k] for k in (0, 1)}
    assert resumed == {k: whole[k] for k in (2, 3)}  # bit-identical: same pairs, crops, draws and weights


def _step_gradients(root: Path, batch_size: int, steps: int) -> list[dict[str, torch.Tensor]]:
    """The gradient each optimiser step applies, training the tiny CoFF preset with ``batch_size``
    pairs per step at lr 0 (the weights stay the initial ones) and without clipping."""
    import lightning as L
    from lightning.pytorch.callbacks import Callback

    from coff.training.data import PairDataModule
    from coff.training.module import RegistrationModule

    cfg = _config(root, f"data.batch_size={batch_size}", "optim.lr=0.0", "optim.grad_clip=null", "optim.weight_decay=0.0")
    grads: list[dict[str, torch.Tensor]] = []

    class RecordGradients(Callback):
        def on_before_optimizer_step(self, trainer, pl_module, optimizer):
            grads.append({name: p.grad.detach().clone() for name, p in pl_module.model.named_parameters()
                          if p.grad is not None})

    L.seed_everything(int(cfg.seed), workers=True, verbose=False)
    data = PairDataModule(cfg.data.train, None, int(cfg.seed), 0, batch_size)
    module = RegistrationModule({**cfg.model, "pyramid": {**cfg.model.pyramid, "neighbor_limits": [20, 20, 20, 20]}},
                                cfg.loss, cfg.optim, cfg.training, int(cfg.seed))
    L.Trainer(max_steps=steps, max_epochs=1, accelerator="cpu", logger=False, enable_checkpointing=False,
              enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0,
              callbacks=[RecordGradients()]).fit(module, data)
    return grads


def test_a_batch_of_two_pairs_steps_with_the_mean_of_their_single_pair_gradients(synthetic_tiny):
    """``data.batch_size=2`` is gradient accumulation: the step's gradient equals the mean of the two
    pairs' own backward passes (same pairs, same draws), to float32 rounding."""
    torch.set_num_threads(1)
    root, _ = synthetic_tiny
    (accumulated,) = _step_gradients(root, batch_size=2, steps=1)
    first, second = _step_gradients(root, batch_size=1, steps=2)
    assert accumulated.keys() == first.keys() == second.keys() and len(accumulated) > 50
    worst = 0.0
    for name, grad in accumulated.items():
        mean = (first[name] + second[name]) / 2
        scale = float(mean.norm())
        if scale > 1e-6:
            worst = max(worst, float((grad - mean).norm()) / scale)
        else:
            assert float(grad.norm()) < 1e-5, name
    assert worst < 1e-6  # measured 0: halving is exact in floating point, so here the two agree bit for bit
    assert any(float((first[n] - second[n]).norm()) > 1e-3 * float(first[n].norm()) for n in first)  # two different pairs


def test_a_batch_size_that_is_not_a_positive_integer_is_one_line():
    from coff.training.data import PairDataModule

    with pytest.raises(ValueError, match=r"data.batch_size must be a positive integer .*got 0"):
        PairDataModule({"name": "threedmatch"}, batch_size=0)


@pytest.mark.slow
def test_ddp_across_two_cpu_processes_on_gloo(synthetic_tiny, tmp_path):
    """Lightning's DDP (spawned, gloo) with 2 CPU processes: each rank trains its share of the pairs
    (padded to equal counts so the ranks step in lockstep), two per step by gradient accumulation
    (only the second backward synchronises), and rank 0 writes the model."""
    root, _ = synthetic_tiny
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-m", "coff.cli.main", "train", "experiment=tiny_synthetic",
                           f"data.train.root={root}", "trainer.max_steps=2", "trainer.devices=2", "data.batch_size=2",
                           "trainer.max_epochs=2",  # each rank has 2 of the 3 pairs: one step per epoch
                           "trainer.strategy=ddp_spawn_find_unused_parameters_true",
                           "trainer.enable_progress_bar=false", f"hydra.run.dir={tmp_path}"],
                          env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (tmp_path / "model.pth").is_file() and sorted(_losses(tmp_path)) == [0, 1]
    assert "val/rr" in json.loads((tmp_path / "metrics.json").read_text())
