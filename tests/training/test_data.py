"""``coff.training.data``'s curriculum: the run's first ``pairs`` training pairs come from the
high-overlap ones, epochs keep their length, the order is seeded and survives a resume, and bad
settings or datasets are named."""

from __future__ import annotations

import pytest

from coff.data.subset import PairSubsetMixin
from coff.training.data import Curriculum, EpochSampler, ResumableLoader


class Pairs(PairSubsetMixin):
    """A dataset of ``overlaps`` (an item is its index)."""

    def __init__(self, overlaps):
        self.pairs = [{"scene": "s", "ref": i, "src": i + 1, "overlap": o} for i, o in enumerate(overlaps)]

    def entry_key(self, entry):
        return entry["scene"], entry["ref"], entry["src"]

    def __getitem__(self, index):
        return index


OVERLAPS = [0.2, 0.8, 0.3, 0.6, 0.1, 0.9, 0.4, 0.55, 0.25, 0.15]
EASY = {1, 3, 5, 7}


def epochs(sampler, count):
    out = []
    for epoch in range(count):
        sampler.set_epoch(epoch)
        out.append(list(sampler))
    return out


def test_the_first_pairs_of_the_run_are_the_easy_ones_and_epochs_keep_their_length():
    easy = Curriculum(0.5, 13).easy_positions(Pairs(OVERLAPS))
    assert set(easy) == EASY
    first, second, third = epochs(EpochSampler(10, 7351, True, easy=easy, easy_pairs=13), 3)
    assert len(first) == len(second) == len(third) == 10
    assert set(first) == EASY and all(first.count(i) in (2, 3) for i in EASY)   # 10 draws from 4 pairs, each permuted
    assert set(second[:3]) <= EASY                                             # pairs 10-12 of the run
    plain_second, plain_third = epochs(EpochSampler(10, 7351, True), 3)[1:]
    assert second[3:] == plain_second[3:] and third == plain_third              # afterwards the usual order


def test_the_curriculum_order_is_seeded_and_a_resume_continues_it():
    easy = sorted(EASY)
    run = epochs(EpochSampler(10, 7351, True, easy=easy, easy_pairs=13), 2)
    assert run == epochs(EpochSampler(10, 7351, True, easy=easy, easy_pairs=13), 2)
    assert run != epochs(EpochSampler(10, 1, True, easy=easy, easy_pairs=13), 2)
    loader = ResumableLoader(Pairs(OVERLAPS), seed=7351, shuffle=True, curriculum=Curriculum(0.5, 13))
    loader.load_state_dict({"epoch": 0, "consumed": 6})
    assert list(loader) == run[0][6:]


def test_bad_curricula_and_datasets_are_named():
    with pytest.raises(ValueError, match=r"data.curriculum.overlap_min: expected a number in \(0, 1\], got 1.5"):
        Curriculum.from_config({"overlap_min": 1.5, "pairs": 10})
    with pytest.raises(ValueError, match="data.curriculum.pairs: expected an integer >= 1"):
        Curriculum.from_config({"overlap_min": 0.5, "pairs": 0})
    with pytest.raises(ValueError, match="data.curriculum: expected"):
        Curriculum.from_config({"overlap": 0.5})
    assert Curriculum.from_config(None) is None
    with pytest.raises(ValueError, match=r"overlap_min=0.95: none of the 10 training pairs overlaps that much \(largest "
                                         r"overlap 0.900\)"):
        Curriculum(0.95, 5).easy_positions(Pairs(OVERLAPS))
    with pytest.raises(ValueError, match=r"1 of the 3 training pairs have no overlap in their metadata, e.g. \('s', 1, 2\)"):
        Curriculum(0.5, 5).easy_positions(Pairs([0.6, None, 0.7]))
    with pytest.raises(ValueError, match="the dataset plugin list tells no pair's overlap"):
        Curriculum(0.5, 5).easy_positions([1, 2, 3])


def test_the_data_module_gives_its_training_loader_the_curriculum():
    from coff.training.data import PairDataModule

    data = PairDataModule({"name": "unused"}, curriculum={"overlap_min": 0.5, "pairs": 4})
    data.train_set = Pairs(OVERLAPS)
    order = [index for batch in data.train_dataloader() for index in batch]   # lists of batch_size pairs
    assert len(order) == 10 and set(order[:4]) <= EASY
