"""Multi-view selection phi: one pixel feature per point from the features of its valid views
(SPEC 5.5, 17.9-17.11; registry kind ``view_selector``).

A selector is called with ``view_feats`` (V, N, C) float32 (rows of invalid views are ignored) and
``valid`` (V, N) bool, views in the pipeline's order (``order_views`` gives that order for a fragment),
and returns a ``Selection``. Every selector ends with the official fill rule: NaN -> 1, then every
all-zero row -> all ones, so points without a valid view carry ones.

View order (``view_order``, SPEC 17.9): ``fixed_official`` keeps the views as given (3DMatch /
ScanNet++ [first, last, middle], IndoorLRS [first, middle, last]); ``by_camera_distance`` sorts them
by the distance of the camera centre from the fragment origin (stable, so ties keep the official
order) - what the paper describes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from coff.data.cameras import FragmentViews
from coff.registry import register

VIEW_ORDERS = ("fixed_official", "by_camera_distance")


@dataclass
class Selection:
    """``feats`` (N, C) float32 after the fill rule; ``view`` (N,) int64, the view each point's feature
    came from, -1 where none (None for selectors that mix views)."""

    feats: torch.Tensor
    view: torch.Tensor | None


def fill_missing(feats: torch.Tensor) -> torch.Tensor:
    """The official fill rule: NaN -> 1.0, then all-zero rows -> all ones (in place on a copy)."""
    feats = torch.nan_to_num(feats, nan=1.0)
    feats[(feats == 0).all(dim=1)] = 1.0
    return feats


class ViewSelector:
    def __init__(self, view_order: str = "fixed_official"):
        if view_order not in VIEW_ORDERS:
            raise ValueError(f"view_order must be one of {', '.join(VIEW_ORDERS)}, got {view_order!r}")
        self.view_order = view_order

    def order_views(self, views: FragmentViews) -> list[int]:
        """The order in which ``views`` are used (indices into them)."""
        if self.view_order == "fixed_official":
            return list(range(len(views)))
        distance = np.linalg.norm(views.camera_positions(), axis=1)
        return [int(i) for i in np.argsort(distance, kind="stable")]

    def __call__(self, view_feats: torch.Tensor, valid: torch.Tensor) -> Selection:
        if view_feats.ndim != 3 or valid.shape != view_feats.shape[:2]:
            raise ValueError(f"expected view_feats (V, N, C) and valid (V, N); got {tuple(view_feats.shape)} "
                             f"and {tuple(valid.shape)}")
        feats, view = self.combine(view_feats, valid.bool())
        return Selection(fill_missing(feats), view)

    def combine(self, view_feats: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        raise NotImplementedError


def _lowest_valid_view(valid: torch.Tensor) -> torch.Tensor:
    v = valid.shape[0]
    index = torch.arange(v, device=valid.device)[:, None].expand_as(valid)
    lowest = torch.where(valid, index, torch.full_like(index, v)).min(dim=0).values
    return torch.where(lowest < v, lowest, torch.full_like(lowest, -1))


def _take(view_feats: torch.Tensor, view: torch.Tensor) -> torch.Tensor:
    """Row ``p`` of view ``view[p]`` (zeros where ``view[p] == -1``), an exact copy."""
    out = view_feats.new_zeros(view_feats.shape[1:])
    has = view >= 0
    points = torch.nonzero(has).squeeze(1)
    out[points] = view_feats[view[points], points]
    return out


@register("view_selector", "complement")
class ComplementSelector(ViewSelector):
    """The lowest-index valid view's feature (priority first > last > middle in the official order;
    OFF's choice for 3DMatch and IndoorLRS)."""

    def combine(self, view_feats, valid):
        view = _lowest_valid_view(valid)
        return _take(view_feats, view), view


@register("view_selector", "mean")
class MeanSelector(ViewSelector):
    """The official "average": float32 sum of the valid views in view order, divided by their number
    (0/0 = NaN for unseen points, filled with ones). OFF's choice for ScanNet++."""

    def combine(self, view_feats, valid):
        acc = view_feats.new_zeros(view_feats.shape[1:])
        for v in range(view_feats.shape[0]):
            acc[valid[v]] = acc[valid[v]] + view_feats[v][valid[v]]
        return acc / valid.sum(dim=0).to(acc.dtype)[:, None], None


@register("view_selector", "random")
class RandomSelector(ViewSelector):
    """A uniformly drawn valid view per point.

    Draw order (reproduces the official streams): one ``torch.randint(n, (1,))`` per point with
    ``n >= 2`` valid views, in ascending point index, picking the k-th of its valid views in view
    order; fragments consume the stream in the order they are processed. ``seed`` seeds a private
    generator once, at construction (the fixture: ``seed=0``, then cloud_bin_0, then cloud_bin_6 =
    OFF under ``torch.manual_seed(0)``); ``seed=None`` draws from torch's global CPU generator, as
    OFF does. ``official_single_view_quirk`` (SPEC 17.11): points seen by exactly one view get no
    draw and no feature (ones, although they are in ``valid_index``); False gives them that view.
    """

    def __init__(self, view_order: str = "fixed_official", official_single_view_quirk: bool = True,
                 seed: int | None = None, generator: torch.Generator | None = None):
        super().__init__(view_order)
        if seed is not None and generator is not None:
            raise ValueError("give the random selector a seed or a generator, not both")
        self.official_single_view_quirk = bool(official_single_view_quirk)
        if seed is not None:
            generator = torch.Generator().manual_seed(int(seed))
        self.generator = generator

    def combine(self, view_feats, valid):
        mask = valid.cpu().numpy()
        n = mask.sum(axis=0)
        # column p lists p's valid views first, ascending
        valid_first = np.argsort(~mask, axis=0, kind="stable")
        view = np.full(mask.shape[1], -1, dtype=np.int64)
        for p in np.flatnonzero(n >= 2).tolist():
            k = int(torch.randint(int(n[p]), (1,), generator=self.generator))
            view[p] = valid_first[k, p]
        if not self.official_single_view_quirk:
            view[n == 1] = valid_first[0, n == 1]
        view = torch.from_numpy(view).to(valid.device)
        return _take(view_feats, view), view
