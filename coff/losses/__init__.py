"""Training losses (registry kind ``loss``, SPEC 9): ``weighted_circle`` (L_coarse), ``patch_circle``
(L_img), ``point_nll`` (L_fine) and their weighted ``total``. Every loss takes a model output and the
``TrainingTargets`` that ``training_targets`` computes from the ground truth outside the model."""

from coff.losses.circle import CircleSettings, CoarseCircleLoss, PatchCircleLoss, weighted_circle_loss
from coff.losses.combined import TotalLoss, TrainingTargets, training_targets
from coff.losses.fine import PointNLLLoss, point_match_labels, point_nll_loss

__all__ = ["CircleSettings", "CoarseCircleLoss", "PatchCircleLoss", "PointNLLLoss", "TotalLoss", "TrainingTargets",
           "point_match_labels", "point_nll_loss", "training_targets", "weighted_circle_loss"]
