"""``dataset.subset``'s steps in their order: the pairs, every N-th, then the planar (or non-planar)
ones among those, then the first K; planar_min and planar_max at one threshold split the pairs."""

from __future__ import annotations

import pytest

from coff.data.subset import PairSubset, SubsetError

KEYS = [("scene", 0, k) for k in range(1, 9)]
SCORES = [0.9, 0.1, 0.8, 0.75, 0.2, 0.95, 0.3, 0.7]


def chosen(**config) -> list[int]:
    return PairSubset.from_config(config).select(KEYS, SCORES, "the test pairs")


def test_every_nth_pair_first_then_its_planar_ones():
    assert chosen(stride=2) == [0, 2, 4, 6]
    assert chosen(stride=2, planar_min=0.7) == [0, 2]  # of the 1st, 3rd, 5th, 7th pairs
    assert chosen(stride=2, planar_max=0.7) == [4, 6]
    assert chosen(stride=2, planar_min=0.7, limit=1) == [0]


def test_one_threshold_splits_the_pairs():
    planar, nonplanar = chosen(planar_min=0.7), chosen(planar_max=0.7)
    assert sorted(planar + nonplanar) == list(range(8)) and not set(planar) & set(nonplanar)
    assert 7 in planar  # a score at the threshold is planar, as coff planar-subset counts it


def test_the_label_names_the_steps_in_their_order():
    assert PairSubset.from_config({"stride": 4, "planar_max": 0.7}).label == "stride4_nonplanar0.7"


@pytest.mark.parametrize("config, message", [
    ({"planar_max": 2}, r"dataset.subset.planar_max: expected a number in \[0, 1\]"),
    ({"planar_min": True}, r"dataset.subset.planar_min: expected a number in \[0, 1\]"),
    ({"stride": 4, "planar_min": 0.99}, "keeps none of the 8 pairs of the test pairs"),
])
def test_bad_subsets_are_named(config, message):
    with pytest.raises(SubsetError, match=message):
        chosen(**config)
