"""Training any registered learned model with its losses (SPEC 10), as a Lightning module.

One pair per step. The ground truth enters only here, outside the model's inference path: it gives
the loss targets, the <= 128 superpoint pairs fine matching is trained on (SPEC 8.5) and, for CoFF,
the superpoint pairs of the patch loss (and, with ``fusion_selection: gt_pairs``, the pairs fused —
the official training; ``all_valid`` fuses every superpoint with a patch, as at inference).

Optimisation is manual, as the official loop: one backward; if every gradient is finite, clip the
norm to ``grad_clip`` over all parameters and step; Adam with coupled weight decay, the learning
rate x``lr_decay`` after every epoch. ``patchnet_double_step`` reproduces the official second Adam
over PatchNet, stepped every iteration and never decayed (SPEC 17.22).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import lightning as L
import numpy as np
import torch

from coff.containers import PairItem
from coff.losses.combined import training_targets
from coff.matchers.targets import NodeCorrespondences, SuperpointTargetSampler
from coff.models.coff import CoFFModel
from coff.registry import build

DEFAULT_OPTIM = {"lr": 1e-4, "weight_decay": 1e-6, "lr_decay": 0.95, "grad_clip": 10.0,
                 "patchnet_double_step": False, "lr_img": 1e-4}
DEFAULT_TRAINING = {"num_fine_targets": 128, "fine_overlap_threshold": 0.1, "num_patch_pairs": 100,
                    "fusion_selection": "all_valid", "matching_radius": 0.05}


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
        if self.training_options["fusion_selection"] not in ("all_valid", "gt_pairs"):
            raise ValueError(f"training.fusion_selection must be all_valid or gt_pairs, got "
                             f"{self.training_options['fusion_selection']!r}")
        self.seed = int(seed)
        self.save_hyperparameters({"model": model, "loss": loss, "optim": self.optim,
                                   "training": self.training_options, "seed": self.seed})
        self.model = build("model", model)
        self.loss = build("loss", loss)
        self.automatic_optimization = False
        self.pairs_trained = 0  # seeds each step's draws; kept in checkpoints (Lightning's batch_idx restarts at 0 on resume)

    # ------------------------------------------------------------------------------------- optimisers
    def configure_optimizers(self):
        trainable = [p for p in self.model.parameters() if p.requires_grad]  # the pixel encoder is frozen
        main = torch.optim.Adam(trainable, lr=self.optim["lr"], weight_decay=self.optim["weight_decay"])
        schedulers = [torch.optim.lr_scheduler.StepLR(main, step_size=1, gamma=self.optim["lr_decay"])]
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

    def _seed(self, step: int, stream: int) -> list[int]:
        """The seed of one random stream of training step ``step`` (counted over the whole run)."""
        return [self.seed, int(step), stream]

    def _targets(self, inputs, step: int | None):
        """Loss targets from the ground truth; ``step`` (training) also draws the <= 128 fine-matching
        targets and the <= 100 patch pairs (SPEC 8.5, 6.3); validation keeps all."""
        sampler = None
        if step is not None:
            sampler = SuperpointTargetSampler(self.training_options["num_fine_targets"],
                                              self.training_options["fine_overlap_threshold"], seed=self._seed(step, 0))
        targets = training_targets(self.model, inputs, sampler, self.training_options["matching_radius"])
        if isinstance(self.model, CoFFModel) and inputs.patches is not None:
            counts = tuple(int(n) for n in inputs.pyramid.lengths[-1])
            usable = CoFFModel.pairs_with_patches(targets.gt_node_corr, inputs.patches, counts)
            limit = self.training_options["num_patch_pairs"]
            if step is not None and len(usable) > limit:
                chosen = np.sort(np.random.default_rng(self._seed(step, 1)).choice(len(usable), limit, replace=False))
                chosen = torch.from_numpy(chosen).to(usable.indices.device)
                usable = NodeCorrespondences(usable.indices[chosen], usable.scores[chosen])
            targets.patch_pairs = usable
        return targets

    def _run(self, inputs, targets, training: bool):
        kwargs: dict[str, Any] = {}
        if training:
            kwargs["node_targets"] = targets.node_targets
        if isinstance(self.model, CoFFModel):
            if training and self.training_options["fusion_selection"] == "gt_pairs":
                kwargs["fusion_pairs"] = targets.patch_pairs
            return self.model(inputs.pyramid, inputs.pixel_feats, inputs.patches,
                              ground_truth=inputs.transform if self.model.select == "oracle_gt" else None, **kwargs)
        return self.model(inputs.pyramid, **kwargs)

    def training_step(self, item: PairItem, batch_idx: int):
        inputs = self.model.prepare(item).to(self.device)
        targets = self._targets(inputs, self.pairs_trained)
        out = self._run(inputs, targets, training=True)
        parts = self.loss(out, targets)
        optimizers = self.optimizers()
        optimizers = optimizers if isinstance(optimizers, list) else [optimizers]
        for optimizer in optimizers:
            optimizer.zero_grad()
        self.manual_backward(parts["loss"])
        params = [p for p in self.model.parameters() if p.grad is not None]
        finite = all(bool(torch.isfinite(p.grad).all()) for p in params)
        if finite:
            torch.nn.utils.clip_grad_norm_(params, self.optim["grad_clip"])
            optimizers[0].step()
        for optimizer in optimizers[1:]:
            optimizer.step()  # official: the PatchNet optimiser steps even after a non-finite gradient
        self.pairs_trained += 1
        loader = self.trainer.train_dataloader
        if hasattr(loader, "mark_trained"):  # its checkpointed position (ResumableLoader)
            loader.mark_trained()
        self.log("train/skipped_step", float(not finite), on_step=True, on_epoch=True, batch_size=1)
        for name, value in parts.items():
            self.log(f"train/{name}", value.detach(), on_step=True, on_epoch=True, prog_bar=name == "loss", batch_size=1)
        # a collapse of the superpoint features shows here long before it shows in the losses
        self.log("train/feat_spread", feature_spread(out.ref_feats_c), on_step=True, on_epoch=True, batch_size=1)
        if hasattr(out, "ref_feats_c_prefusion"):
            self.log("train/geo_feat_spread", feature_spread(out.ref_feats_c_prefusion), on_step=True, on_epoch=True,
                     batch_size=1)
        return parts["loss"].detach()

    def on_train_epoch_end(self) -> None:
        schedulers = self.lr_schedulers()
        for scheduler in schedulers if isinstance(schedulers, list) else [schedulers]:
            scheduler.step()

    def validation_step(self, item: PairItem, batch_idx: int):
        inputs = self.model.prepare(item).to(self.device)
        targets = self._targets(inputs, None)
        out = self._run(inputs, targets, training=False)
        parts = self.loss(out, targets)
        for name, value in parts.items():
            self.log(f"val/{name}", value, on_epoch=True, prog_bar=name == "loss", batch_size=1)
        for name, value in pair_metrics(out, targets.transform).items():
            self.log(f"val/{name}", value, on_epoch=True, prog_bar=name == "rr", batch_size=1)


def feature_spread(feats: torch.Tensor) -> float:
    """How much the (normalised) superpoint features of one cloud differ: the mean over channels of
    their standard deviation over superpoints. About 0.02 at initialisation; ~0 means the features have
    collapsed to one vector per cloud, a stationary point of the circle loss at which superpoint
    matching is random (docs/results.md, section 3.1)."""
    return float(feats.detach().std(dim=0).mean()) if feats.shape[0] > 1 else 0.0


def pair_metrics(out, transform: torch.Tensor, acceptance_radius: float = 0.1, rmse_threshold: float = 0.2) -> dict[str, float]:
    """The official online evaluator's per-pair numbers (SPEC 11.6): IR of the dense
    correspondences, RRE/RTE, RMSE (mean distance of the src points) and its recall."""
    transform = transform.to(out.estimated_transform)
    residuals = torch.linalg.norm(out.ref_corr_points - (out.src_corr_points @ transform[:3, :3].T + transform[:3, 3]), dim=1)
    ir = float((residuals < acceptance_radius).float().mean()) if residuals.numel() else 0.0
    estimate = out.estimated_transform
    cos = (torch.trace(transform[:3, :3].T @ estimate[:3, :3]) - 1) / 2
    rre = math.degrees(math.acos(float(cos.clamp(-1, 1))))
    rte = float(torch.linalg.norm(transform[:3, 3] - estimate[:3, 3]))
    realigned = (out.src_points @ estimate[:3, :3].T + estimate[:3, 3] - (out.src_points @ transform[:3, :3].T + transform[:3, 3]))
    rmse = float(torch.linalg.norm(realigned, dim=1).mean())
    return {"ir": ir, "rre": rre, "rte": rte, "rmse": rmse, "rr": float(rmse < rmse_threshold)}
