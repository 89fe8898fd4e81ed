"""Predator's training losses (SPEC_PREDATOR 4, official ``MetricLoss``) as ``loss`` plugins, and the
targets they need from the ground truth, computed outside the model (``predator_targets``).

* ``predator_circle``: circle loss on the descriptors of <= 256 GT point correspondences (log scale
  16, as the code runs it: the config's 24 is never passed, discrepancy 1);
* ``overlap_bce``: class-balanced BCE of the overlap scores against "has a GT correspondence";
* ``saliency_bce``: class-balanced BCE of the saliency scores of the overlapping points against
  "its nearest descriptor in the other cloud is within the matchability radius";
* ``predator_total``: their weighted sum, with the epoch-wise saliency switch (w_s = 1 after an epoch
  whose validation feature recall exceeds 0.3, else 0; discrepancy 5), plus CoFF's patch loss for
  CoFF-in-Predator outputs.

Rows are used in the official order: src before tgt (ref), correspondences in src order.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from coff.containers import ModelInputs
from coff.losses.circle import CircleSettings, correspondence_circle_loss
from coff.losses.combined import _loss_config
from coff.matchers.targets import NodeCorrespondences
from coff.registry import build, register


@dataclass
class PredatorTargets:
    """What Predator's losses need from the ground truth of one pair: ``transform`` (4x4 src->ref,
    float32), ``point_corr`` (K, 2) = (ref point, src point) local indices of every pair closer than
    the overlap radius under the GT, in src order; ``rng`` draws the circle loss's subsample (None:
    the first ``max_points``); ``circle_choice`` (optional) fixes it (positions into the filtered
    list, e.g. the official draw of a fixture). ``gt_node_corr`` / ``patch_pairs``: CoFF-in-Predator's
    superpoint pairs (as ``TrainingTargets``)."""

    transform: torch.Tensor
    point_corr: torch.Tensor
    rng: np.random.Generator | None = None
    circle_choice: torch.Tensor | None = None
    gt_node_corr: NodeCorrespondences | None = None
    patch_pairs: NodeCorrespondences | None = None


def ground_truth_point_correspondences(ref_points: np.ndarray, src_points: np.ndarray, transform: np.ndarray,
                                       radius: float) -> np.ndarray:
    """Every (ref, src) pair within ``radius`` once src is moved by ``transform`` (float64), in src
    order, each src point's partners by increasing index (SPEC_PREDATOR 2.1 step 4; the official
    Open3D search returns them by distance, which only the random subsample of the circle loss sees)."""
    from scipy.spatial import cKDTree

    src = np.asarray(src_points, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]
    partners = cKDTree(np.asarray(ref_points, dtype=np.float64)).query_ball_point(src, radius, return_sorted=True)
    counts = np.fromiter((len(p) for p in partners), dtype=np.int64, count=len(partners))
    ref_index = np.fromiter((j for p in partners for j in p), dtype=np.int64, count=int(counts.sum()))
    return np.stack([ref_index, np.repeat(np.arange(len(partners)), counts)], axis=1)


def predator_targets(inputs: ModelInputs, overlap_radius: float = 0.0375, rng: np.random.Generator | None = None,
                     pyramid_level: int = 0) -> PredatorTargets:
    """The targets of ``inputs`` from their GT transform: correspondences of the level-0 points."""
    if inputs.transform is None:
        raise ValueError("training targets need the pair's ground-truth transform (ModelInputs.transform is None)")
    pyramid = inputs.pyramid
    ref, src = (p.detach().cpu().numpy() for p in pyramid.split(pyramid_level, pyramid.points[pyramid_level]))
    transform = inputs.transform.detach().cpu().double().numpy()
    corr = ground_truth_point_correspondences(ref, src, transform, overlap_radius)
    device = pyramid.points[0].device
    return PredatorTargets(inputs.transform.to(device, torch.float32), torch.from_numpy(corr).to(device), rng)


def _moved_src(output, transform: torch.Tensor) -> torch.Tensor:
    """src points in ref's frame, ``(R @ src^T + t)^T`` in float32 as the official loss computes them."""
    transform = transform.to(output.src_points)
    rotation, translation = transform[:3, :3].contiguous(), transform[:3, 3:4].contiguous()
    return (torch.matmul(rotation, output.src_points.transpose(0, 1)) + translation).transpose(0, 1)


def _labelled_sets(point_corr: torch.Tensor) -> tuple[list[int], list[int]]:
    """The src and ref points with a correspondence, in the order of Python sets built in
    correspondence order (what the official loss iterates; it decides the saliency rows' order)."""
    return list(set(point_corr[:, 1].tolist())), list(set(point_corr[:, 0].tolist()))


def _stat(value: float) -> torch.Tensor:
    """A logged statistic (not a loss term)."""
    return torch.tensor(value, dtype=torch.float64)


def balanced_bce(prediction: torch.Tensor, labels: torch.Tensor) -> tuple[torch.Tensor, float, float]:
    """Class-balanced BCE: positives weighted by the fraction of negatives and vice versa (official
    ``get_weighted_bce_loss``); also the precision and recall of the rounded predictions."""
    loss = nn.functional.binary_cross_entropy(prediction, labels, reduction="none")
    negative_weight = labels.sum() / labels.shape[0]
    weights = torch.where(labels >= 0.5, 1 - negative_weight, negative_weight)
    predicted = prediction.detach().round() >= 0.5
    positive = labels >= 0.5
    true_positives = float((predicted & positive).sum())
    precision = true_positives / max(float(predicted.sum()), 1.0)
    recall = true_positives / max(float(positive.sum()), 1.0)
    return torch.mean(weights * loss), precision, recall


@register("loss", "overlap_bce")
class OverlapLoss(nn.Module):
    """Class-balanced BCE of the overlap scores of all points against "appears in the GT
    correspondences" (SPEC_PREDATOR 4.1, discrepancy 11). Returns ``{"overlap", "overlap_precision",
    "overlap_recall"}``."""

    def forward(self, output, targets: PredatorTargets) -> dict[str, torch.Tensor]:
        src_idx, ref_idx = _labelled_sets(targets.point_corr)
        src_labels = output.src_overlap.new_zeros(output.src_points.shape[0])
        ref_labels = output.ref_overlap.new_zeros(output.ref_points.shape[0])
        src_labels[src_idx], ref_labels[ref_idx] = 1.0, 1.0
        loss, precision, recall = balanced_bce(torch.cat([output.src_overlap, output.ref_overlap]),
                                               torch.cat([src_labels, ref_labels]))
        return {"overlap": loss, "overlap_precision": _stat(precision), "overlap_recall": _stat(recall)}


@register("loss", "saliency_bce")
class SaliencyLoss(nn.Module):
    """Class-balanced BCE of the saliency scores of the points with a GT correspondence against
    "its most similar descriptor among the other cloud's such points lies within
    ``matchability_radius``" (SPEC_PREDATOR 4.2). Returns ``{"saliency", "saliency_precision",
    "saliency_recall"}``."""

    def __init__(self, matchability_radius: float = 0.05):
        super().__init__()
        self.matchability_radius = float(matchability_radius)

    def forward(self, output, targets: PredatorTargets) -> dict[str, torch.Tensor]:
        src_idx, ref_idx = _labelled_sets(targets.point_corr)
        src_points, ref_points = _moved_src(output, targets.transform)[src_idx], output.ref_points[ref_idx]
        similarity = torch.matmul(output.src_feats_f[src_idx], output.ref_feats_f[ref_idx].transpose(0, 1))
        src_distance = torch.norm(src_points - ref_points[similarity.max(1)[1]], p=2, dim=1)
        ref_distance = torch.norm(ref_points - src_points[similarity.max(0)[1]], p=2, dim=1)
        labels = torch.cat([(src_distance < self.matchability_radius).float(),
                            (ref_distance < self.matchability_radius).float()])
        scores = torch.cat([output.src_saliency[src_idx], output.ref_saliency[ref_idx]])
        loss, precision, recall = balanced_bce(scores, labels)
        return {"saliency": loss, "saliency_precision": _stat(precision), "saliency_recall": _stat(recall)}


@register("loss", "predator_circle")
class PredatorCircleLoss(nn.Module):
    """Circle loss on the descriptors of <= ``max_points`` GT correspondences closer than
    ``positive_radius - 0.001`` (SPEC_PREDATOR 4.3): positives closer than ``positive_radius``,
    negatives farther than ``safe_radius``; masked entries still add exp(0) to every logsumexp
    (discrepancy 9). Returns ``{"circle", "recall"}``: ``recall`` is the fraction of anchors with a
    positive whose most similar descriptor is a positive (the statistic the saliency switch reads)."""

    def __init__(self, positive_radius: float = 0.0375, safe_radius: float = 0.1, positive_margin: float = 0.1,
                 negative_margin: float = 1.4, positive_optimal: float = 0.1, negative_optimal: float = 1.4,
                 log_scale: float = 16.0, max_points: int = 256):
        super().__init__()
        self.positive_radius, self.safe_radius, self.max_points = float(positive_radius), float(safe_radius), int(max_points)
        self.settings = CircleSettings(positive_margin, negative_margin, positive_optimal, negative_optimal, log_scale)

    def selection(self, output, targets: PredatorTargets, moved: torch.Tensor) -> torch.Tensor:
        """The (ref, src) correspondences the loss runs on (``moved``: the src points in ref's frame)."""
        corr = targets.point_corr
        distance = torch.norm(moved[corr[:, 1]] - output.ref_points[corr[:, 0]], dim=1)
        corr = corr[distance < self.positive_radius - 0.001]
        if targets.circle_choice is not None:
            return corr[targets.circle_choice.to(corr.device)]
        if corr.shape[0] > self.max_points:
            order = targets.rng.permutation(corr.shape[0]) if targets.rng is not None else np.arange(corr.shape[0])
            corr = corr[torch.from_numpy(order[:self.max_points]).to(corr.device)]
        return corr

    def forward(self, output, targets: PredatorTargets) -> dict[str, torch.Tensor]:
        moved = _moved_src(output, targets.transform)
        corr = self.selection(output, targets, moved)
        loss, recall = correspondence_circle_loss(moved[corr[:, 1]], output.ref_points[corr[:, 0]],
                                                  output.src_feats_f[corr[:, 1]], output.ref_feats_f[corr[:, 0]],
                                                  self.positive_radius, self.safe_radius, self.settings)
        return {"circle": loss, "recall": recall}


@register("loss", "predator_total")
class PredatorTotalLoss(nn.Module):
    """``w_c circle + w_o overlap + w_s saliency`` (+ ``w_i img`` for CoFF-in-Predator outputs: the
    patch loss on the bottleneck nodes). ``saliency_switch`` (official): ``w_s`` starts at 0 and, after
    every validation epoch, becomes ``weight_saliency`` if the validation ``recall`` exceeds
    ``saliency_recall_threshold``, else 0 (re-decided each epoch; ``coff train`` calls
    ``on_validation_end``); without it ``w_s = weight_saliency`` throughout. The current weight is a
    buffer, so it is checkpointed and resumes. Returns the total under ``loss``, every part and
    statistic under its name."""

    def __init__(self, circle: Mapping[str, Any] | str = "predator_circle", overlap: Mapping[str, Any] | str = "overlap_bce",
                 saliency: Mapping[str, Any] | str = "saliency_bce", img: Mapping[str, Any] | str = "patch_circle",
                 weight_circle: float = 1.0, weight_overlap: float = 1.0, weight_saliency: float = 1.0,
                 weight_img: float = 1.0, saliency_switch: bool = True, saliency_recall_threshold: float = 0.3):
        super().__init__()
        self.circle = build("loss", _loss_config(circle))
        self.overlap = build("loss", _loss_config(overlap))
        self.saliency = build("loss", _loss_config(saliency))
        self.img = build("loss", _loss_config(img))
        self.weights = {"circle": float(weight_circle), "overlap": float(weight_overlap), "img": float(weight_img)}
        self.weight_saliency_on = float(weight_saliency)
        self.saliency_switch = bool(saliency_switch)
        self.saliency_recall_threshold = float(saliency_recall_threshold)
        self.register_buffer("weight_saliency", torch.tensor(0.0 if self.saliency_switch else self.weight_saliency_on))

    def on_validation_end(self, metrics: Mapping[str, Any]) -> None:
        """The epoch-wise switch: decide ``w_s`` from this validation's feature ``recall``."""
        recall = metrics.get("val/recall")
        if self.saliency_switch and recall is not None:
            on = float(recall) > self.saliency_recall_threshold
            self.weight_saliency.fill_(self.weight_saliency_on if on else 0.0)

    def forward(self, output, targets: PredatorTargets) -> dict[str, torch.Tensor]:
        parts = {**self.circle(output, targets), **self.overlap(output, targets), **self.saliency(output, targets)}
        total = (self.weights["circle"] * parts["circle"] + self.weights["overlap"] * parts["overlap"]
                 + self.weight_saliency * parts["saliency"])
        if hasattr(output, "fusion_pairs"):
            parts["img"] = self.img(output, targets)
            total = total + self.weights["img"] * parts["img"]
        return {"loss": total, **parts, "saliency_weight": self.weight_saliency.detach().clone()}
