"""Estimators (registry kind ``estimator``): from correspondences to a src->ref transform.

Importing a module registers its estimators.
"""

from coff.estimators import lgr  # noqa: F401
from coff.estimators import ransac  # noqa: F401
from coff.estimators import svd  # noqa: F401
from coff.estimators.procrustes import apply_transform, weighted_procrustes

__all__ = ["apply_transform", "weighted_procrustes"]
