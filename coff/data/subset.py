"""A subset of a dataset's pairs chosen by config (``dataset.subset``), the same for every dataset
plugin that enumerates its pairs (``PairSubsetMixin``)::

    dataset.subset.pairs=FILE                 # these pairs: one "scene ref src" a line (# comments)
    dataset.subset.pairs='["scene 0 2", ...]' # or the list itself
    dataset.subset.stride=4                   # then every 4th pair (the 1st, 5th, ...)
    dataset.subset.planar_min=0.7             # then the pairs whose planar_score (SPEC 13) is at least this
    dataset.subset.planar_max=0.7             # or below this (the non-planar ones)
    dataset.subset.limit=100                  # then the first 100

The steps apply in that order (the planar pairs of every 4th: docs/results.md's subsets) and the pairs stay in the dataset's order. Each pair keeps its position
in the full dataset for its seeded crops and augmentations, so a subset's items are the full
dataset's items: scores of a subset can be computed from a full run's per-pair results
(``coff eval ... reuse=RUN_DIR``). ``coff eval`` names a subset's outputs ``<benchmark>_<label>``
(e.g. ``3DMatch_stride4_planar0.7``, ``3DMatch_stride4_nonplanar0.7``).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

PairKey = tuple[str, int | str, int | str]  # (scene, ref id, src id)
KEYS = ("pairs", "stride", "planar_min", "planar_max", "limit")
EVERY_PAIR = MappingProxyType({"pairs": None, "stride": 1, "planar_min": None, "planar_max": None, "limit": None})  # the keys' defaults


class SubsetError(ValueError):
    """A ``dataset.subset`` that cannot be used; the message names the key, expected vs found."""


def _key_text(key: PairKey) -> str:
    return " ".join(map(str, key))


def _parse_pair(text: Any, where: str) -> tuple[str, str, str]:
    """``"scene ref src"`` (the scene may hold spaces) or a 3-item list, as strings."""
    parts = [str(p) for p in text] if isinstance(text, (list, tuple)) else str(text).rsplit(maxsplit=2)
    if len(parts) != 3 or not all(p.strip() for p in parts):
        raise SubsetError(f"{where}: expected a pair 'scene ref src', got {text!r}")
    return parts[0].strip(), parts[1].strip(), parts[2].strip()


def _read_pairs_file(path: Path, where: str) -> list[tuple[str, str, str]]:
    if not path.is_file():
        raise SubsetError(f"{where}={path}: pairs file not found (one 'scene ref src' a line)")
    lines = [(no, line.strip()) for no, line in enumerate(path.read_text().splitlines(), 1)]
    pairs = [_parse_pair(line, f"{path}:{no}") for no, line in lines if line and not line.startswith("#")]
    if not pairs:
        raise SubsetError(f"{where}={path}: the file names no pair")
    return pairs


def _planar_bound(value: Any, where: str) -> float | None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0):
        raise SubsetError(f"{where}: expected a number in [0, 1] (a plane-inlier ratio), got {value!r}")
    return None if value is None else float(value)


def _positive_int(value: Any, where: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise SubsetError(f"{where}: expected an integer >= 1, got {value!r}")
    return value


@dataclass(frozen=True)
class PairSubset:
    """The checked ``dataset.subset`` keys (module docstring); ``pairs_origin`` names the pairs
    file (its stem labels the subset) or is None for a list given inline."""

    pairs: tuple[tuple[str, str, str], ...] | None = None
    pairs_origin: str | None = None
    stride: int = 1
    planar_min: float | None = None
    planar_max: float | None = None  # exclusive: planar_min and planar_max at one threshold split the pairs
    limit: int | None = None

    @classmethod
    def from_config(cls, config: Mapping[str, Any] | None, where: str = "dataset.subset") -> PairSubset | None:
        """The subset of a config mapping; None when it keeps every pair."""
        if config is None:
            return None
        if not isinstance(config, Mapping):
            raise SubsetError(f"{where}: expected a mapping with keys {', '.join(KEYS)}, got {config!r}")
        unknown = sorted(set(map(str, config)) - set(KEYS))
        if unknown:
            raise SubsetError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(KEYS)}")
        pairs, origin = config.get("pairs"), None
        if isinstance(pairs, (str, Path)):
            origin = str(pairs)
            pairs = _read_pairs_file(Path(pairs), f"{where}.pairs")
        elif isinstance(pairs, Sequence):
            if not pairs:
                raise SubsetError(f"{where}.pairs: the list is empty (null selects every pair)")
            pairs = [_parse_pair(p, f"{where}.pairs[{i}]") for i, p in enumerate(pairs)]
        elif pairs is not None:
            raise SubsetError(f"{where}.pairs: expected a file or a list of 'scene ref src', got {pairs!r}")
        bounds = {key: _planar_bound(config.get(key), f"{where}.{key}") for key in ("planar_min", "planar_max")}
        stride = _positive_int(config.get("stride", 1), f"{where}.stride") or 1
        subset = cls(None if pairs is None else tuple(dict.fromkeys(pairs)), origin, stride, **bounds,
                     limit=_positive_int(config.get("limit"), f"{where}.limit"))
        return None if subset == cls() else subset

    @property
    def label(self) -> str:
        """A name for the subset, from its keys: ``pairs-<file stem>`` (``pairs<N>-<hash>`` for a
        list), ``stride<N>``, ``planar<min>``, ``nonplanar<max>``, ``first<N>``, joined by ``_``."""
        parts = []
        if self.pairs is not None:
            digest = hashlib.sha1("\n".join(map(_key_text, self.pairs)).encode()).hexdigest()[:8]
            parts.append(f"pairs-{Path(self.pairs_origin).stem}" if self.pairs_origin else
                         f"pairs{len(self.pairs)}-{digest}")
        if self.stride > 1:
            parts.append(f"stride{self.stride}")
        if self.planar_min is not None:
            parts.append(f"planar{self.planar_min:g}")
        if self.planar_max is not None:
            parts.append(f"nonplanar{self.planar_max:g}")
        if self.limit is not None:
            parts.append(f"first{self.limit}")
        return "_".join(parts)

    def select(self, keys: Sequence[PairKey], planar_scores: Sequence[float | None], origin: str,
               where: str = "dataset.subset") -> list[int]:
        """Positions of the chosen pairs among ``keys`` (with their ``planar_scores``, None where a
        pair has none), in order; ``origin`` names where the pairs come from, for the messages."""
        positions = list(range(len(keys)))
        if self.pairs is not None:
            wanted = set(self.pairs)
            found = {tuple(map(str, key)): k for k, key in enumerate(keys)}
            missing = [p for p in self.pairs if p not in found]
            if missing:
                raise SubsetError(f"{where}.pairs: {len(missing)} of the {len(self.pairs)} pairs are not pairs of "
                                  f"{origin}, e.g. '{_key_text(missing[0])}'")
            positions = [k for k in positions if tuple(map(str, keys[k])) in wanted]
        positions = positions[::self.stride]
        if self.planar_min is not None or self.planar_max is not None:
            unscored = [k for k in positions if planar_scores[k] is None or math.isnan(planar_scores[k])]
            if unscored:
                key = "planar_min" if self.planar_min is not None else "planar_max"
                raise SubsetError(f"{where}.{key}: {len(unscored)} pairs of {origin} have no planar_score, e.g. "
                                  f"'{_key_text(keys[unscored[0]])}' (the synthetic benchmarks' pkls carry one; "
                                  f"for others use the subsets of coff planar-subset, e.g. dataset.benchmark=3DMatch_planar)")
            positions = [k for k in positions if (self.planar_min is None or planar_scores[k] >= self.planar_min)
                         and (self.planar_max is None or planar_scores[k] < self.planar_max)]
        positions = positions[:self.limit]
        if not positions:
            raise SubsetError(f"{where} ({self.label}) keeps none of the {len(keys)} pairs of {origin}")
        return positions


class PairSubsetMixin:
    """For dataset plugins with a list ``self.pairs`` of metadata entries: ``select_pairs`` cuts it to
    ``dataset.subset`` and keeps each pair's position in the full list (``positions``, which seeds
    its crops and augmentations); ``pair_key`` is a pair's (scene, ref, src) without loading it."""

    pairs: list
    subset: PairSubset | None = None
    positions: list[int]

    def entry_key(self, entry) -> PairKey:
        raise NotImplementedError

    def select_pairs(self, subset: Mapping[str, Any] | None, origin: str) -> None:
        self.subset = PairSubset.from_config(subset)
        self.positions = list(range(len(self.pairs)))
        if self.subset is not None:
            scores = [entry.get("planar_score") for entry in self.pairs]
            self.positions = self.subset.select([self.entry_key(e) for e in self.pairs], scores, origin)
            self.pairs = [self.pairs[k] for k in self.positions]

    def pair_key(self, index: int) -> PairKey:
        return self.entry_key(self.pairs[index])

    def pair_overlap(self, index: int) -> float | None:
        """A pair's ground-truth overlap from its metadata, without loading it (None where it has none)."""
        overlap = self.pairs[index].get("overlap")
        return None if overlap is None else float(overlap)

    def __len__(self) -> int:
        return len(self.pairs)
