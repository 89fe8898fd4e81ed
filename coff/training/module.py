"""Training any registered learned model with its losses (SPEC 10), as a Lightning module.

``data.batch_size`` pairs per optimiser step, by gradient accumulation. The ground truth enters
only here, outside the model's inference path: it gives the loss targets, the <= 128 superpoint
pairs fine matching is trained on (SPEC 8.5) and, for CoFF, the superpoint pairs of the patch loss
(and, with ``fusion_selection: gt_pairs``, the pairs fused — the official training; ``all_valid``
fuses every superpoint with a patch, as at inference).

Optimisation is manual, as the official loops: the backward passes of the step's pairs; if every
gradient is finite, clip the norm to ``grad_clip`` over all parameters (``None``: no clipping) and
step; ``optimizer`` Adam (coupled weight decay; GeoTransformer, CoFF) or SGD with ``momentum``
(Predator, SPEC_PREDATOR 6); the learning rate x``lr_decay`` after every epoch (ExponentialLR).
``patchnet_double_step`` reproduces the official second Adam over PatchNet, stepped every iteration
and never decayed (SPEC 17.22). The per-family settings are the ``optim`` config group
(``conf/optim/<model>.yaml``).

After every validation epoch a loss that has ``on_validation_end(metrics)`` sees the validation
metrics (Predator's epoch-wise saliency switch, SPEC_PREDATOR 4.5).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping
from typing import Any

import lightning as L
import torch
from torch import nn

from coff.containers import PairItem
from coff.registry import build

DEFAULT_OPTIM = {"optimizer": "adam", "lr": 1e-4, "momentum": 0.0, "weight_decay": 1e-6, "lr_decay": 0.95,
                 "grad_clip": 10.0, "patchnet_double_step": False, "lr_img": 1e-4}
OPTIMIZERS = ("adam", "sgd")
DEFAULT_TRAINING = {"num_fine_targets": 128, "fine_overlap_threshold": 0.1, "num_patch_pairs": 100,
                    "fusion_selection": "all_valid", "matching_radius": 0.05, "overlap_radius": 0.0375}


def _plain(config: Mapping[str, Any] | None) -> dict[str, Any]:
    if config is None:
        return {}
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(config, DictConfig):
            return OmegaConf.to_container(config, resolve=True)
    except ImportError:  # pragma: no cover
        pass
    return dict(config)


class RegistrationModule(L.LightningModule):
    """``model``: a learned model config (``{name: coff, ...}``); ``loss``: a loss config (``total``);
    ``optim`` and ``training``: see ``DEFAULT_OPTIM`` / ``DEFAULT_TRAINING``; ``seed`` seeds every
    draw per training step (counted over the run) so that a resumed run repeats the uninterrupted one."""

    def __init__(self, model: Mapping[str, Any], loss: Mapping[str, Any] | str = "total",
                 optim: Mapping[str, Any] | None = None, training: Mapping[str, Any] | None = None, seed: int = 7351):
        super().__init__()
        model, loss = _plain(model), loss if isinstance(loss, str) else _plain(loss)
        self.optim = {**DEFAULT_OPTIM, **_plain(optim)}
        self.training_options = {**DEFAULT_TRAINING, **_plain(training)}
        unknown = set(self.optim) - set(DEFAULT_OPTIM) | set(self.training_options) - set(DEFAULT_TRAINING)
        if unknown:
            raise ValueError(f"unknown optim/training options {sorted(unknown)}; known: {sorted(DEFAULT_OPTIM)} / "
                             f"{sorted(DEFAULT_TRAINING)}")
        if self.optim["optimizer"] not in OPTIMIZERS:
            raise ValueError(f"optim.optimizer must be one of {', '.join(OPTIMIZERS)}, got {self.optim['optimizer']!r}")
        if self.training_options["fusion_selection"] not in ("all_valid", "gt_pairs"):
            raise ValueError(f"training.fusion_selection must be all_valid or gt_pairs, got "
                             f"{self.training_options['fusion_selection']!r}")
        self.seed = int(seed)
        self.save_hyperparameters({"model": model, "loss": loss, "optim": self.optim,
                                   "training": self.training_options, "seed": self.seed})
        self.model = build("model", model)
        self.loss = build("loss", loss)
        self.automatic_optimization = False
        self._validation_sums: dict[str, tuple[float, int]] = {}  # name -> (sum, count) over this validation epoch
        self.pairs_trained = 0  # seeds each step's draws; kept in checkpoints (Lightning's batch_idx restarts at 0 on resume)

    # ------------------------------------------------------------------------------------- optimisers
    def configure_optimizers(self):
        trainable = [p for p in self.model.parameters() if p.requires_grad]  # the pixel encoder is frozen
        if self.optim["optimizer"] == "sgd":
            main = torch.optim.SGD(trainable, lr=self.optim["lr"], momentum=self.optim["momentum"],
                                   weight_decay=self.optim["weight_decay"])
        else:
            main = torch.optim.Adam(trainable, lr=self.optim["lr"], weight_decay=self.optim["weight_decay"])
        schedulers = [torch.optim.lr_scheduler.ExponentialLR(main, gamma=self.optim["lr_decay"])]
        optimizers = [main]
        patch_encoder = getattr(self.model, "patch_encoder", None)
        if self.optim["patchnet_double_step"] and patch_encoder is not None:
            optimizers.append(torch.optim.Adam(patch_encoder.parameters(), lr=self.optim["lr_img"],
                                               weight_decay=self.optim["weight_decay"]))
        return optimizers, schedulers

    # ------------------------------------------------------------------------------------------ steps
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["coff_pairs_trained"] = self.pairs_trained

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self.pairs_trained = int(checkpoint.get("coff_pairs_trained", 0))

    def _targets(self, inputs, step: int | None):
        """Loss targets from the ground truth, by the model's own ``training_targets``; ``step`` (the
        training step counted over the run) seeds its random draws (e.g. the <= 128 fine-matching
        targets, SPEC 8.5); validation (``None``) draws nothing."""
        return self.model.training_targets(inputs, self.training_options, None if step is None else [self.seed, int(step)])

    def training_step(self, batch: list[PairItem], batch_idx: int):
        """One optimiser step over ``batch`` (``data.batch_size`` pairs) by gradient accumulation: each
        pair's loss / len(batch) is backpropagated on its own (one pair's graph in memory at a time),
        so the step's gradient is the mean of the single-pair gradients (to rounding); under DDP only
        the last backward synchronises."""
        optimizers = self.optimizers()
        optimizers = optimizers if isinstance(optimizers, list) else [optimizers]
        for optimizer in optimizers:
            optimizer.zero_grad()
        sums: dict[str, float] = {}
        for position, item in enumerate(batch):
            last = position == len(batch) - 1
            with contextlib.nullcontext() if last else _no_gradient_sync(self.trainer.strategy):
                parts, out, targets = self._pair_loss(item)
                self.manual_backward(parts["loss"] / len(batch))
            values = {f"train/{name}": float(value.detach()) for name, value in parts.items()}
            # a collapse of the superpoint features shows here long before it shows in the losses
            values["train/feat_spread"] = feature_spread(out.ref_feats_c)
            if hasattr(out, "ref_feats_c_prefusion"):
                values["train/geo_feat_spread"] = feature_spread(out.ref_feats_c_prefusion)
            if hasattr(out, "ref_feats_c_backbone"):  # the transformer's input: does the backbone collapse too?
                values["train/backbone_feat_spread"] = feature_spread(out.ref_feats_c_backbone, normalize=True)
            pir = superpoint_inlier_ratio(self.model, out, targets)
            if pir is not None:
                values["train/pir"] = pir
            for name, value in values.items():
                sums[name] = sums.get(name, 0.0) + value
        params = [p for p in self.model.parameters() if p.grad is not None]
        finite = all(bool(torch.isfinite(p.grad).all()) for p in params)
        if finite:
            if self.optim["grad_clip"] is not None:
                torch.nn.utils.clip_grad_norm_(params, self.optim["grad_clip"])
            optimizers[0].step()
        for optimizer in optimizers[1:]:
            optimizer.step()  # official: the PatchNet optimiser steps even after a non-finite gradient
        self.log("train/skipped_step", float(not finite), on_step=True, on_epoch=True, batch_size=len(batch))
        for name, total in sums.items():
            self.log(name, total / len(batch), on_step=True, on_epoch=True, prog_bar=name == "train/loss",
                     batch_size=len(batch))
        return torch.tensor(sums["train/loss"] / len(batch))

    def _pair_loss(self, item: PairItem):
        """The loss terms and model output of one training pair; counts it as trained (its index over
        the run seeds its draws, so a pair gets the same draws whatever the batch size)."""
        inputs = self.model.prepare(item).to(self.device)
        targets = self._targets(inputs, self.pairs_trained)
        out = self.model.training_forward(inputs, targets, self.training_options, training=True)
        parts = self.loss(out, targets)
        self.pairs_trained += 1
        loader = self.trainer.train_dataloader
        if hasattr(loader, "mark_trained"):  # its checkpointed position (ResumableLoader)
            loader.mark_trained()
        return parts, out, targets

    def on_train_epoch_end(self) -> None:
        schedulers = self.lr_schedulers()
        for scheduler in schedulers if isinstance(schedulers, list) else [schedulers]:
            scheduler.step()

    def validation_step(self, item: PairItem, batch_idx: int):
        inputs = self.model.prepare(item).to(self.device)
        targets = self._targets(inputs, None)
        out = self.model.training_forward(inputs, targets, self.training_options, training=False)
        parts = self.loss(out, targets)
        for name, value in parts.items():
            self.log(f"val/{name}", value, on_epoch=True, prog_bar=name == "loss", batch_size=1)
            total, count = self._validation_sums.get(name, (0.0, 0))
            self._validation_sums[name] = (total + float(value), count + 1)
        for name, value in pair_metrics(out, targets.transform).items():
            self.log(f"val/{name}", value, on_epoch=True, prog_bar=name == "rr", batch_size=1)

    def on_validation_epoch_start(self) -> None:
        self._validation_sums = {}

    def on_validation_epoch_end(self) -> None:
        """Hand the epoch's mean validation losses and statistics to a loss that adapts to them."""
        hook = getattr(self.loss, "on_validation_end", None)
        if hook is not None and not self.trainer.sanity_checking and self._validation_sums:
            hook({f"val/{name}": total / count for name, (total, count) in self._validation_sums.items()})


def _no_gradient_sync(strategy):
    """DDP's no_sync for the accumulating backward passes (a no-op off DDP)."""
    block = getattr(strategy, "block_backward_sync", None)
    return block() if block is not None else contextlib.nullcontext()


def feature_spread(feats: torch.Tensor, normalize: bool = False) -> float:
    """How much the (normalised; ``normalize``: scaled to unit rows first, e.g. the backbone's)
    superpoint features of one cloud differ: the mean over channels of their standard deviation over
    superpoints. About 0.02 at initialisation; ~0 means the features have
    collapsed to one vector per cloud, a stationary point of the circle loss at which superpoint
    matching is random (docs/results.md, section 3.1)."""
    feats = feats.detach()
    if normalize:
        feats = nn.functional.normalize(feats, dim=1)
    return float(feats.std(dim=0).mean()) if feats.shape[0] > 1 else 0.0


def superpoint_inlier_ratio(model, out, targets, feats: tuple[torch.Tensor, torch.Tensor] | None = None) -> float | None:
    """PIR of a training forward: the share of the superpoint pairs the model's coarse matching picks
    (SPEC 8.4; a training step fine-matches the GT targets instead) that overlap in the ground truth;
    with ``feats`` = (ref, src) the same matching on those superpoint features instead of the model's.
    None for models without superpoint matching (Predator)."""
    gt = getattr(targets, "gt_node_corr", None)
    matcher = getattr(model, "matcher", None)
    if gt is None or not hasattr(matcher, "match_superpoints") or not hasattr(out, "partition"):
        return None
    with torch.no_grad():
        ref_feats, src_feats = (out.ref_feats_c, out.src_feats_c) if feats is None else feats
        found = matcher.match_superpoints(ref_feats, src_feats, out.partition("ref"), out.partition("src"))
        if len(found) == 0:
            return 0.0
        width = int(out.src_feats_c.shape[0])
        true_pairs = gt.indices[:, 0] * width + gt.indices[:, 1]
        return float(torch.isin(found.indices[:, 0] * width + found.indices[:, 1], true_pairs).float().mean())


def pair_metrics(out, transform: torch.Tensor, acceptance_radius: float = 0.1, rmse_threshold: float = 0.2) -> dict[str, float]:
    """The official online evaluator's per-pair numbers (SPEC 11.6): IR of the dense
    correspondences, RRE/RTE, RMSE (mean distance of the src points) and its recall."""
    transform = transform.to(out.src_points)
    residuals = torch.linalg.norm(out.ref_corr_points - (out.src_corr_points @ transform[:3, :3].T + transform[:3, 3]), dim=1)
    ir = float((residuals < acceptance_radius).float().mean()) if residuals.numel() else 0.0
    estimate = out.estimated_transform.to(out.src_points)
    cos = (torch.trace(transform[:3, :3].T @ estimate[:3, :3]) - 1) / 2
    rre = math.degrees(math.acos(float(cos.clamp(-1, 1))))
    rte = float(torch.linalg.norm(transform[:3, 3] - estimate[:3, 3]))
    realigned = (out.src_points @ estimate[:3, :3].T + estimate[:3, 3] - (out.src_points @ transform[:3, :3].T + transform[:3, 3]))
    rmse = float(torch.linalg.norm(realigned, dim=1).mean())
    return {"ir": ir, "rre": rre, "rte": rte, "rmse": rmse, "rr": float(rmse < rmse_threshold)}
