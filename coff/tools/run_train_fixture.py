"""Run the project's own training step on the official GeoTransformer training fixture.

    python -m coff.tools.run_train_fixture FIXTURE_DIR OUT_DIR [--steps K]

FIXTURE_DIR (``shared/fixtures/geotransformer_train_3dmatch``) holds ``trajectory.json`` (each step's
fine-matching targets, replayed from the official RNG) and, when present, ``weights.pt`` /
``pyramid.npz`` / ``config.json``; otherwise these come from the sibling ``geotransformer_3dmatch``.
The Lightning module's ``training_step`` runs under a real ``lightning.Trainer`` with the registered
GeoTransformer loss and plain Adam as the fixture says (lr 1e-4, weight decay 1e-6, no clipping);
only the pair's inputs (the official pyramid) and each step's fine targets are the fixture's.
Writes to OUT_DIR: ``losses.json`` (``loss``, ``c_loss``, ``f_loss`` at step 0), ``grads.npz``
(step-0 gradients under the fixture's official names) and ``trajectory.json`` (per step ``step``,
``loss``, ``c_loss``, ``f_loss``, ``ref_spread``, ``src_spread``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

# Adam as the official trainval.py (SPEC 10): no clipping, one pair per step, the lr constant here
FIXTURE_OPTIM = {"optimizer": "adam", "lr": 1e-4, "weight_decay": 1e-6, "lr_decay": 1.0, "grad_clip": None}


def _fixture_file(folder: Path, name: str) -> Path:
    for candidate in (folder / name, folder.parent / "geotransformer_3dmatch" / name):
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(f"{folder}: no {name} there or in ../geotransformer_3dmatch")


def _fixture_inputs(folder: Path):
    from coff.containers import ModelInputs, PointPyramid

    with np.load(_fixture_file(folder, "pyramid.npz"), allow_pickle=False) as arrays:
        pyramid = PointPyramid.from_arrays(arrays, source=str(folder / "pyramid.npz"))
        transform = torch.from_numpy(np.asarray(arrays["transform"], dtype=np.float32))
    return ModelInputs(pyramid=pyramid, transform=transform)


def fixture_training_module(folder: str | Path):
    """The Lightning module the fixture trains (GeoTransformer at the fixture's configuration, its
    official seeded weights, plain Adam as the fixture says) with the fixture's pair as every step's
    inputs and the replayed fine targets of step k in step k (cycling past the last, for benchmarks).
    Returns (module, trajectory)."""
    from coff.checkpoints import load_official_checkpoint
    from coff.config import compose
    from coff.matchers.targets import NodeCorrespondences
    from coff.models.official_config import geotransformer_model_config
    from coff.training.module import RegistrationModule

    folder = Path(folder)
    trajectory = json.loads(_fixture_file(folder, "trajectory.json").read_text())
    config = json.loads(_fixture_file(folder, "config.json").read_text())
    module = RegistrationModule({"name": "geotransformer", **geotransformer_model_config(config)},
                                compose("train", ["model=geotransformer"]).loss, FIXTURE_OPTIM, {}, seed=7351)
    load_official_checkpoint(module.model, _fixture_file(folder, "weights.pt"))
    inputs = _fixture_inputs(folder)

    # The module's step, fed the fixture's pair and each step's replayed fine targets.
    module.model.prepare = lambda item: inputs

    def fixture_targets(step_inputs, step):
        targets = module.model.training_targets(step_inputs, module.training_options, None)
        entry = trajectory[step % len(trajectory)]
        targets.node_targets = NodeCorrespondences(
            torch.tensor(np.stack([entry["targets_ref"], entry["targets_src"]], axis=1), dtype=torch.long),
            torch.tensor(entry["targets_overlap"], dtype=torch.float32))
        return targets

    module._targets = fixture_targets
    return module, trajectory


def run_train_fixture(folder: str | Path, steps: int | None = None) -> tuple[dict, dict[str, np.ndarray], list[dict]]:
    """(step-0 losses, step-0 gradients by official name, trajectory) of ``steps`` training steps
    (default: as many as the fixture's trajectory)."""
    import lightning as L
    from lightning.pytorch.callbacks import Callback

    from coff.checkpoints.official import LAYOUTS
    from coff.training.module import feature_spread

    folder = Path(folder)
    torch.use_deterministic_algorithms(True)
    module, trajectory = fixture_training_module(folder)
    steps = len(trajectory) if steps is None else min(int(steps), len(trajectory))
    official_name = LAYOUTS["geotransformer"](module.model).to_official
    records: list[dict] = []
    forward, loss = module.model.training_forward, module.loss.forward

    def recording_forward(*args, **kwargs):
        out = forward(*args, **kwargs)
        records.append({"step": len(records), "ref_spread": float(feature_spread(out.ref_feats_c)),
                        "src_spread": float(feature_spread(out.src_feats_c))})
        return out

    def recording_loss(*args, **kwargs):
        parts = loss(*args, **kwargs)
        records[-1].update({key: float(parts[name].detach()) for key, name in (("loss", "loss"), ("c_loss", "coarse"),
                                                                                  ("f_loss", "fine"))})
        return parts

    module.model.training_forward, module.loss.forward = recording_forward, recording_loss
    wanted = set(np.load(_fixture_file(folder, "grads.npz"), allow_pickle=False).files)
    grads: dict[str, np.ndarray] = {}

    class FirstGradients(Callback):
        def on_before_optimizer_step(self, trainer, pl_module, optimizer):
            if not grads:
                for name, param in pl_module.model.named_parameters():
                    key = official_name(name)
                    if key in wanted and param.grad is not None:
                        grads[key] = param.grad.detach().cpu().numpy().copy()

    trainer = L.Trainer(max_steps=steps, max_epochs=1, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                        callbacks=[FirstGradients()])
    trainer.fit(module, torch.utils.data.DataLoader(range(steps), batch_size=1, collate_fn=list))
    first = {key: records[0][key] for key in ("loss", "c_loss", "f_loss")}
    return first, grads, records[:steps]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m coff.tools.run_train_fixture", description=__doc__.split("\n\n")[0])
    parser.add_argument("fixture", metavar="FIXTURE_DIR")
    parser.add_argument("out", metavar="OUT_DIR")
    parser.add_argument("--steps", type=int, help="training steps (default: the fixture's trajectory length)")
    args = parser.parse_args(argv)
    from coff.utils.atomic import atomic_savez, atomic_write_text

    torch.set_num_threads(2)
    first, grads, trajectory = run_train_fixture(args.fixture, args.steps)
    out = Path(args.out)
    atomic_write_text(out / "losses.json", json.dumps(first, indent=2) + "\n")
    atomic_savez(out / "grads.npz", **grads)
    atomic_write_text(out / "trajectory.json", json.dumps(trajectory, indent=2) + "\n")
    print(f"step 0: loss {first['loss']:.10f} (coarse {first['c_loss']:.10f}, fine {first['f_loss']:.10f}); "
          f"{len(trajectory)} steps -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
