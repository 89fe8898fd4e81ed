"""Data for training: dataset plugins behind a resumable loader.

Each epoch's order is a permutation drawn from ``(seed, epoch)`` and every item is drawn from
``(seed, epoch, index)`` by the dataset plugins, so a run is reproducible; the loader's state (epoch
and how many pairs were consumed) goes into Lightning's checkpoints, so a resumed run continues at
the next pair with the same pairs, crops and augmentations as the uninterrupted run. A
``data.curriculum`` draws the first training pairs from the high-overlap ones only.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from coff.registry import build


def _single(item):
    """Validation: one pair at a time; the item passes through as it is."""
    return item


def _pairs(items):
    """Training: ``batch_size`` pairs as a list (they differ in size; the module accumulates over them,
    SPEC 10's batch of one pair per forward)."""
    return list(items)


@dataclass(frozen=True)
class Curriculum:
    """``data.curriculum``: the first ``pairs`` training pairs of the run (counted over the epochs,
    all ranks together; pairs, not optimiser steps) are drawn from the pairs whose ground-truth
    overlap is at least ``overlap_min``, the rest from all (not official: docs/results.md 3.3)."""

    overlap_min: float
    pairs: int

    @classmethod
    def from_config(cls, config: Mapping[str, Any] | None) -> Curriculum | None:
        if config is None:
            return None
        if not isinstance(config, Mapping) or set(config) != {"overlap_min", "pairs"}:
            raise ValueError(f"data.curriculum: expected {{overlap_min: 0 < number <= 1, pairs: integer >= 1}} or null, "
                             f"got {config!r}")
        overlap_min, pairs = config["overlap_min"], config["pairs"]
        if isinstance(overlap_min, bool) or not isinstance(overlap_min, (int, float)) or not 0 < overlap_min <= 1:
            raise ValueError(f"data.curriculum.overlap_min: expected a number in (0, 1], got {overlap_min!r}")
        if isinstance(pairs, bool) or not isinstance(pairs, int) or pairs < 1:
            raise ValueError(f"data.curriculum.pairs: expected an integer >= 1 (training pairs), got {pairs!r}")
        return cls(float(overlap_min), pairs)

    def easy_positions(self, dataset) -> list[int]:
        """The indices of ``dataset``'s pairs the curriculum starts with; an error names a dataset whose
        pairs carry no overlap, or none of them reaching ``overlap_min``."""
        if not hasattr(dataset, "pair_overlap"):
            raise ValueError(f"data.curriculum: the dataset plugin {type(dataset).__name__} tells no pair's overlap "
                             f"(no pair_overlap(index); coff.data.subset.PairSubsetMixin has one)")
        overlaps = [dataset.pair_overlap(index) for index in range(len(dataset))]
        if any(overlap is None for overlap in overlaps):
            missing = overlaps.index(None)
            raise ValueError(f"data.curriculum: {overlaps.count(None)} of the {len(overlaps)} training pairs have no "
                             f"overlap in their metadata, e.g. {dataset.pair_key(missing)}")
        easy = [index for index, overlap in enumerate(overlaps) if overlap >= self.overlap_min]
        if not easy:
            raise ValueError(f"data.curriculum.overlap_min={self.overlap_min:g}: none of the {len(overlaps)} training "
                             f"pairs overlaps that much (largest overlap {max(overlaps):.3f})")
        return easy


class EpochSampler(Sampler[int]):
    """Indices of one epoch: a ``(seed, epoch)`` permutation (or in order), this rank's share when
    distributed, from position ``start`` on. With a curriculum (``easy``: dataset indices,
    ``easy_pairs``: how many of the run's first pairs come from them) an epoch keeps its length:
    its first positions repeat a ``(seed, epoch, 1)`` permutation of the easy pairs."""

    def __init__(self, size: int, seed: int, shuffle: bool, dataset=None, easy: Sequence[int] = (), easy_pairs: int = 0):
        self.size, self.seed, self.shuffle, self.dataset = int(size), int(seed), bool(shuffle), dataset
        self.easy, self.easy_pairs = np.asarray(easy, dtype=np.int64), int(easy_pairs) if len(easy) else 0
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int) -> None:
        if epoch != self.epoch:
            self.start = 0
        self.epoch = int(epoch)
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(self.epoch)

    def indices(self) -> list[int]:
        order = (np.random.default_rng([self.seed, self.epoch]).permutation(self.size) if self.shuffle
                 else np.arange(self.size))
        easy_left = min(self.size, self.easy_pairs - self.epoch * self.size)
        if easy_left > 0:
            easy_order = self.easy[np.random.default_rng([self.seed, self.epoch, 1]).permutation(len(self.easy))]
            order = np.concatenate([np.resize(easy_order, easy_left), order[easy_left:]])
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            # every rank must get as many pairs (DDP steps in lockstep): pad by repeating from the start
            world = torch.distributed.get_world_size()
            order = np.resize(order, -(-self.size // world) * world)[torch.distributed.get_rank()::world]
        return order.tolist()

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices()[self.start:])

    def __len__(self) -> int:
        return len(self.indices()) - self.start


class ResumableLoader(DataLoader):
    """A DataLoader whose position survives a checkpoint (Lightning calls ``state_dict`` /
    ``load_state_dict`` on loaders that have them)."""

    def __init__(self, dataset, *, seed: int, shuffle: bool, num_workers: int = 0, batch_size: int | None = None,
                 curriculum: Curriculum | None = None):
        """``batch_size`` None: single items; k: lists of k pairs (the epoch's last list may be shorter)."""
        easy = curriculum.easy_positions(dataset) if curriculum is not None else ()
        self.epoch_sampler = EpochSampler(len(dataset), seed, shuffle, dataset, easy,
                                          curriculum.pairs if curriculum is not None else 0)
        super().__init__(dataset, batch_size=batch_size, sampler=self.epoch_sampler,
                         collate_fn=_single if batch_size is None else _pairs, num_workers=num_workers,
                         persistent_workers=False)
        self._trained = 0

    def __iter__(self):
        self._trained = self.epoch_sampler.start
        yield from super().__iter__()
        self.epoch_sampler.start = 0

    def mark_trained(self) -> None:
        """Called once a pair has been trained on. Lightning fetches ahead of the step, so what was
        fetched is not what was trained; the position saved in a checkpoint counts trained pairs."""
        self._trained += 1

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch_sampler.epoch, "consumed": self._trained}

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        self.epoch_sampler.set_epoch(int(state["epoch"]))
        self.epoch_sampler.start = int(state["consumed"])


class PairDataModule(L.LightningDataModule):
    """Train / validation dataset plugins built from their configs (``{name: threedmatch, ...}``)."""

    def __init__(self, train: Mapping[str, Any], val: Mapping[str, Any] | None = None, seed: int = 7351,
                 num_workers: int = 0, batch_size: int = 1, curriculum: Mapping[str, Any] | None = None):
        super().__init__()
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"data.batch_size must be a positive integer (pairs per optimiser step), got {batch_size!r}")
        self.curriculum = Curriculum.from_config(curriculum)
        self.train_config, self.val_config = train, val
        self.seed, self.num_workers, self.batch_size = int(seed), int(num_workers), batch_size
        self.train_set = self.val_set = None

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is None:
            self.train_set = build("dataset", self.train_config)
            if len(self.train_set) == 0:
                raise ValueError(f"the training dataset {dict(self.train_config)} has no pairs")
        if self.val_config is not None and self.val_set is None:
            self.val_set = build("dataset", self.val_config)

    def transfer_batch_to_device(self, batch, device, dataloader_idx):
        return batch  # a PairItem of numpy arrays: the model's prepare() builds and moves its tensors

    def train_dataloader(self) -> ResumableLoader:
        return ResumableLoader(self.train_set, seed=self.seed, shuffle=True, num_workers=self.num_workers,
                               batch_size=self.batch_size, curriculum=self.curriculum)

    def val_dataloader(self):
        if self.val_set is None:
            return []
        return ResumableLoader(self.val_set, seed=self.seed, shuffle=False, num_workers=self.num_workers)
