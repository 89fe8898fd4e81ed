"""``coff.report.settings``: the config keys that tell runs apart, with short values."""

from __future__ import annotations

from coff.report.runs import flatten
from coff.report.settings import differing_settings, label, short_values


def test_only_the_differing_keys_are_shown_and_absent_keys_are_left_out():
    configs = [flatten({"model": {"name": "coff", "select": "oracle_gt"}, "seed": 1}),
               flatten({"model": {"name": "coff", "select": "all_valid"}, "seed": 1}),
               flatten({"model": {"name": "coff"}, "seed": 1})]
    assert differing_settings(configs) == [{"model.select": "oracle_gt"}, {"model.select": "all_valid"}, {}]


def test_a_key_null_wherever_it_is_set_does_not_tell_runs_apart():
    """An older run's config lacks a key added since (``data.curriculum``): null in the newer runs
    is what the older one ran with; a value that is set still shows."""
    old = flatten({"optim": {"lr": 1e-4}})
    new = flatten({"optim": {"lr": 1e-4}, "data": {"curriculum": None}})
    curriculum = flatten({"optim": {"lr": 1e-4}, "data": {"curriculum": {"pairs": 1000}}})
    assert differing_settings([old, new]) == [{}, {}]
    assert differing_settings([old, new, curriculum]) == [{}, {}, {"data.curriculum.pairs": "1000"}]


def test_a_swapped_plugin_hides_its_arguments_and_interpolated_copies_are_shown_once():
    configs = [flatten({"estimator": {"name": "lgr", "acceptance_radius": 0.1}, "matcher": {"topk": 3},
                        "model": {"estimator": {"name": "lgr", "acceptance_radius": 0.1}, "matcher": {"topk": 3}}}),
               flatten({"estimator": {"name": "ransac", "max_iterations": 5000}, "matcher": {"topk": 2},
                        "model": {"estimator": {"name": "ransac", "max_iterations": 5000}, "matcher": {"topk": 2}}})]
    assert differing_settings(configs) == [{"estimator.name": "lgr", "matcher.topk": "3"},
                                           {"estimator.name": "ransac", "matcher.topk": "2"}]


def test_paths_are_cut_to_the_parts_that_tell_them_apart():
    assert short_values(["screen/E16/model.pth", "screen/E14/model.pth", None, "x"]) == \
        ["E16/model.pth", "E14/model.pth", None, "x"]
    assert short_values(["/data/RK", "/data/MINI"]) == ["RK", "MINI"]
    assert label("E16", {"checkpoint": "E16/model.pth", "device": "cpu"}) == "E16 [checkpoint=E16/model.pth, device=cpu]"
    assert label("E16", {}) == "E16"


def test_flatten_keeps_lists_and_nulls_as_json():
    assert flatten({"a": {"b": [1, 2], "c": None, "d": "text", "e": {}}}) == \
        {"a.b": "[1, 2]", "a.c": "null", "a.d": "text", "a.e": "{}"}
