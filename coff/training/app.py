"""``coff train``: train a model composed from the config tree (Hydra app; ``-m`` sweeps).

    coff train experiment=mini_synthetic data.train.root=DATA
    coff train -m experiment=mini_synthetic fusion=none,linear_concat view_selector=random,mean,complement

Each run writes into its own folder (Hydra's ``outputs/...`` or ``multirun/...``): the resolved
config (``config.yaml``; Hydra's unresolved one in ``.hydra/``), Lightning checkpoints (``checkpoints/``, every epoch, every
``checkpoint.every_n_train_steps`` steps and on an exception), CSV and TensorBoard logs, the final
model as a coff checkpoint with its config (``model.pth``, for ``coff eval`` / ``coff register``)
and the last metrics (``metrics.json``). ``ckpt_path=...`` resumes a run exactly.
"""

from __future__ import annotations

import json
import math
import sys
import warnings
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf


def run_training(cfg: DictConfig, out_dir: str | Path) -> dict[str, Any]:
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint, OnExceptionCheckpoint
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    from coff.checkpoints import save_checkpoint
    from coff.training.data import PairDataModule
    from coff.training.module import RegistrationModule
    from coff.utils.atomic import atomic_write_text

    # our checkpoints are meant to hold the state after the step (that is what an exact resume needs)
    warnings.filterwarnings("ignore", message="Using ModelCheckpoint with manual optimization")
    from coff.registry import check_config

    check_config("model", cfg.model)  # bad names, keys and value types fail before any data loads
    if cfg.get("ckpt_path") is not None and not Path(cfg.ckpt_path).is_file():
        raise FileNotFoundError(f"ckpt_path={cfg.ckpt_path}: no such checkpoint (a run's checkpoints are in "
                                f"RUN/checkpoints/, e.g. last.ckpt)")
    out_dir = Path(out_dir)
    skip_image_data(cfg)
    L.seed_everything(int(cfg.seed), workers=True, verbose=False)
    data = PairDataModule(cfg.data.train, cfg.data.get("val"), int(cfg.seed), int(cfg.data.num_workers),
                          cfg.data.get("batch_size", 1), cfg.data.get("curriculum"))
    if cfg.model.pyramid.get("neighbor_limits") is None:
        calibrate(cfg, data)
    module = RegistrationModule(cfg.model, cfg.loss, cfg.optim, cfg.training, int(cfg.seed))
    atomic_write_text(out_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))  # what this run trains
    checkpoints = out_dir / "checkpoints"
    trainer = L.Trainer(
        default_root_dir=str(out_dir),
        logger=[CSVLogger(str(out_dir), name="logs"), TensorBoardLogger(str(out_dir), name="tensorboard")],
        callbacks=[
            ModelCheckpoint(dirpath=str(checkpoints), save_last=True, save_top_k=-1,
                            every_n_train_steps=cfg.checkpoint.every_n_train_steps,
                            filename="epoch{epoch:02d}-step{step:06d}", auto_insert_metric_name=False),
            OnExceptionCheckpoint(dirpath=str(checkpoints)),
        ],
        use_distributed_sampler=False,  # our sampler shards by rank itself
        **OmegaConf.to_container(cfg.trainer, resolve=True),
    )
    trainer.fit(module, data, ckpt_path=cfg.get("ckpt_path"))
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if math.isfinite(float(v))}
    if trainer.is_global_zero:
        save_checkpoint(module.model, out_dir / "model.pth", config=OmegaConf.to_container(cfg.model, resolve=True),
                        epoch=trainer.current_epoch, global_step=trainer.global_step)
        atomic_write_text(out_dir / "metrics.json", json.dumps(metrics, indent=2) + "\n")
        print(f"run folder: {out_dir}\nmodel: {out_dir / 'model.pth'} (step {trainer.global_step}; use it with "
              f"coff eval / coff register --checkpoint)")
    return metrics


def skip_image_data(cfg: DictConfig) -> None:
    """A geometry-only model (GeoTransformer, Predator) reads no pixel features or views: the datasets
    are told not to load them."""
    from coff.api import uses_images

    if uses_images(cfg.model):
        return
    for split in ("train", "val"):
        dataset = cfg.data.get(split)
        for key in ("pixel_features", "views"):
            if dataset is not None and key in dataset:
                dataset[key] = False


def calibrate(cfg: DictConfig, data) -> list[int]:
    """Neighbour limits from the training pairs, as the official code calibrates them before training
    (SPEC 3.3); written into ``cfg.model.pyramid`` and so into the saved model config."""
    from coff.data.pyramid import calibrate_neighbor_limits

    data.setup("fit")
    pyramid = cfg.model.pyramid
    pairs = ((item.ref_points, item.src_points) for item in (data.train_set[i] for i in range(len(data.train_set))))
    limits = calibrate_neighbor_limits(pairs, num_stages=int(pyramid.num_stages), voxel_size=float(pyramid.voxel_size),
                                       base_radius=float(pyramid.base_radius))
    OmegaConf.update(cfg, "model.pyramid.neighbor_limits", limits)
    print(f"calibrated neighbour limits on the training pairs: {limits}")
    return limits


@hydra.main(version_base=None, config_path="../conf", config_name="train")
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    from coff.cli.main import USER_ERRORS

    try:
        run_training(cfg, HydraConfig.get().runtime.output_dir)
    except USER_ERRORS as exc:  # one line, as the other commands (Hydra would print a traceback)
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
