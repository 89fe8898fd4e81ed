"""A minimal ``coff train`` run folder, as the training app leaves it."""

from __future__ import annotations

import json

from omegaconf import OmegaConf


def make_training_run(folder, lr):
    """A ``coff train`` folder: resolved config, a CSV log of 20 steps, metrics.json, model.pth, app.log."""
    (folder / "logs" / "version_0").mkdir(parents=True)
    lines = ["epoch,step,train/loss_epoch,train/loss_step,train/feat_spread_step,train/pir_step"]
    lines += [f"0,{step},,{3.0 - 0.1 * step},{0.01 + 0.001 * step},0.5" for step in range(20)]
    (folder / "logs" / "version_0" / "metrics.csv").write_text("\n".join(lines) + "\n")
    (folder / "config.yaml").write_text(OmegaConf.to_yaml({"optim": {"lr": lr}, "seed": 0}))
    (folder / "metrics.json").write_text(json.dumps({"train/loss": 1.1}))
    (folder / "model.pth").write_bytes(b"weights")
    (folder / "app.log").write_text("[2026-01-01 10:00:00,000][x][INFO] - start\nno time here\n"
                                    "[2026-01-01 11:02:03,500][x][INFO] - end\n")
    return folder
