"""Training losses (registry kind ``loss``): GeoTransformer / CoFF (SPEC 9) ``weighted_circle``
(L_coarse), ``patch_circle`` (L_img), ``point_nll`` (L_fine), the unofficial ``point_circle`` and
their weighted ``total``; Predator (SPEC_PREDATOR 4) ``predator_circle``, ``overlap_bce``,
``saliency_bce`` and ``predator_total``. Every loss takes a model output and the targets its model's
``training_targets`` computes from the ground truth outside the model."""

from coff.losses.circle import CircleSettings, CoarseCircleLoss, PatchCircleLoss, weighted_circle_loss
from coff.losses.combined import TotalLoss, TrainingTargets, training_targets
from coff.losses.fine import PointNLLLoss, point_match_labels, point_nll_loss
from coff.losses.point_circle import PointCircleLoss
from coff.losses.predator import (OverlapLoss, PredatorCircleLoss, PredatorTargets, PredatorTotalLoss, SaliencyLoss,
                                  predator_targets)

__all__ = ["CircleSettings", "CoarseCircleLoss", "OverlapLoss", "PatchCircleLoss", "PointCircleLoss", "PointNLLLoss",
           "PredatorCircleLoss", "PredatorTargets", "PredatorTotalLoss", "SaliencyLoss", "TotalLoss", "TrainingTargets",
           "point_match_labels", "point_nll_loss", "predator_targets", "training_targets", "weighted_circle_loss"]
