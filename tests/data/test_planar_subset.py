"""Planar subsets (SPEC 13) on the 3DMatch-layout redkitchen tree (see tests/data/datasets/test_threedmatch.py).

Reference: the released 3DLoMatch_planar holds 147 redkitchen pairs over all 60 fragments, of which
exactly 4 have both fragments among the 20 here: (2, 15), (13, 18), (14, 16), (14, 17); the released
3DMatch_planar (21 redkitchen pairs) has none among them.
"""

from __future__ import annotations

import argparse
import pickle

import numpy as np
import pytest

from coff.cli.planar_subset import add_parser
from coff.data.benchmark import read_gt_info, read_gt_log
from coff.data.datasets import ThreeDMatchDataset
from coff.data.datasets.metadata import load_pairs, pair_transform
from coff.data.planar_subset import make_planar_subset
from tests.data.datasets.test_threedmatch import SCENE, build_3dmatch_tree

OFFICIAL_3DLOMATCH_PLANAR = [(2, 15), (13, 18), (14, 16), (14, 17)]


@pytest.fixture(scope="module")
def tree(shared_path, tmp_path_factory):
    return build_3dmatch_tree(tmp_path_factory.mktemp("planar") / "3DMatch", shared_path("data", "redkitchen_fragments"))


def test_3dlomatch_planar_matches_the_released_subset(tree):
    result = make_planar_subset(tree, "3DLoMatch")
    assert result.num_pairs == 42 and result.per_scene() == {SCENE: (4, 42)}
    assert [(e["frag_id0"], e["frag_id1"]) for e in result.kept] == OFFICIAL_3DLOMATCH_PLANAR
    assert all(r["planar"] == (r["score"] >= 0.7) for r in result.scores)

    with open(tree / "metadata" / "3DLoMatch_planar.pkl", "rb") as f:
        written = pickle.load(f)  # GeoTransformer format: a list of plain dicts
    assert [sorted(e) for e in written] == [sorted(["pcd0", "pcd1", "rotation", "translation", "overlap", "scene_name",
                                                    "frag_id0", "frag_id1"])] * 4
    assert written[0]["pcd0"] == f"test/{SCENE}/cloud_bin_2.pth" and written[0]["rotation"].shape == (3, 3)

    bench = tree / "metadata" / "benchmarks" / "3DLoMatch_planar" / SCENE
    log = read_gt_log(bench / "gt.log")
    assert [(e.i, e.j, e.n) for e in log] == [(i, j, n) for n, (i, j) in enumerate(OFFICIAL_3DLOMATCH_PLANAR, 1)]
    assert all(np.allclose(e.matrix, pair_transform(p), atol=1e-8) for e, p in zip(log, written))
    original = {(b.i, b.j): b for b in read_gt_info(tree / "metadata" / "benchmarks" / "3DLoMatch" / SCENE / "gt.info")}
    info = read_gt_info(bench / "gt.info")
    assert [(b.i, b.j, b.n) for b in info] == [(i, j, 60) for i, j in OFFICIAL_3DLOMATCH_PLANAR]
    assert all(np.allclose(b.matrix, original[(b.i, b.j)].matrix) for b in info)

    dataset = ThreeDMatchDataset(tree, "3DLoMatch_planar", views=False)
    assert len(dataset) == 4 and dataset[3].benchmark == "3DLoMatch_planar" and dataset[3].src_id == 17
    with pytest.raises(FileExistsError, match="3DLoMatch_planar"):
        make_planar_subset(tree, "3DLoMatch")
    with pytest.raises(ValueError, match="would overwrite the benchmark"):
        make_planar_subset(tree, "3DLoMatch", name="3DLoMatch")


def test_cli_presets(tree, capsys):
    pairs = [p for p in load_pairs(tree / "metadata" / "3DMatch.pkl") if (p["frag_id0"], p["frag_id1"]) in {(0, 1), (8, 19)}]
    with open(tree / "metadata" / "small.pkl", "wb") as f:
        pickle.dump(pairs, f)
    parser = argparse.ArgumentParser(prog="coff")
    add_parser(parser.add_subparsers(dest="command"))

    def run(*argv):
        args = parser.parse_args(["planar-subset", "--root", str(tree), "--benchmark", "small", *argv])
        assert args.func(args) == 0
        return capsys.readouterr().out

    assert "small_planar: 0 of 2 pairs are planar" in run()  # the released 3DMatch_planar has neither
    out = run("--tau2", "0.6", "--dataset", "scannetpp", "--name", "small_sp", "--scores", str(tree / "scores.csv"))
    assert "small_sp: 1 of 2 pairs are planar" in out
    log = read_gt_log(tree / "metadata" / "benchmarks" / "small_sp" / SCENE / "gt.log")
    assert [(e.i, e.j, e.n) for e in log] == [(19, 8, 1)]  # ScanNet++ headers: src ref count
    assert (tree / "scores.csv").read_text().splitlines()[0] == "scene,ref,src,score,planar"
    pairs[1]["overlap"] = 1.0  # the IndoorLRS script drops pairs with overlap exactly 1
    with open(tree / "metadata" / "small.pkl", "wb") as f:
        pickle.dump(pairs, f)
    assert "small_lrs: 0 of 2 pairs are planar" in run("--tau2", "0.6", "--dataset", "indoorlrs", "--name", "small_lrs")
