"""The success-flag calibration of evaluated runs (docs/results.md 5), on hand-made run folders."""

import json

import numpy as np
import pytest
import yaml

from coff.tools import success_calibration as sc


def write_run(folder, benchmark, estimator, pairs):
    """A ``coff eval`` run folder: its saved config and one npz per pair. ``pairs``: (inliers,
    correspondences, correct) of each pair; every pair is flagged, as under a rule that asks nothing."""
    (folder / "config").mkdir(parents=True)
    (folder / "config" / f"{benchmark}.yaml").write_text(yaml.safe_dump({"model": {"estimator": estimator}}))
    rng = np.random.default_rng(0)
    for index, (inliers, total, correct) in enumerate(pairs):
        src = rng.normal(size=(total, 3))
        ref = src.copy()
        ref[inliers:] += 1.0                                  # the others miss the estimate by 1 m
        estimate = np.eye(4)
        if not correct:
            estimate[:3, 3] = [1.0, 0.0, 0.0]                 # RMSE 1 m against the identity ground truth
            ref = src + [1.0, 0.0, 0.0]
            ref[inliers:] += 1.0
        path = folder / "features" / benchmark / "scene" / f"0_{index + 1}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, scene=np.array("scene"), ref_id=np.array(0), src_id=np.array(index + 1),
                 estimated_transform=estimate, transform=np.eye(4), ref_corr_points=ref, src_corr_points=src,
                 src_points=src, registration_success=np.array(True))


LGR = {"name": "lgr", "min_inliers": 3, "min_inlier_ratio": 0.0}
RANSAC = {"name": "ransac", "min_inliers": 10, "min_inlier_ratio": 0.0}


@pytest.fixture
def sweep(tmp_path):
    """A sweep of two LGR models and FPFH + RANSAC, val and test rows."""
    right, wrong = (100, 200, True), (20, 200, False)          # 50 % and 10 % of the correspondences agree
    write_run(tmp_path / "a_val", "val", LGR, [right, right, wrong])
    write_run(tmp_path / "b_val", "val", LGR, [wrong, wrong])
    write_run(tmp_path / "a_test", "3DMatch", LGR, [right, wrong, (60, 200, False)])   # a wrong one at 30 %
    write_run(tmp_path / "fpfh_val", "val", RANSAC, [(30, 400, True), (15, 400, False)])
    write_run(tmp_path / "fpfh_test", "3DMatch", RANSAC, [(30, 400, True)])
    (tmp_path / "multirun.yaml").write_text("{}")
    return tmp_path


def test_each_family_is_fitted_on_its_val_runs_and_applied_to_all_of_them(sweep):
    rows, rules = sc.calibration_table(sc.run_folders([sweep]), "val", 0.98)
    lgr, ransac = sorted(rules, key=lambda r: r.family)
    # the lowest thresholds that drop every wrong val pair of both LGR runs (10 % agree) and keep the right ones
    assert lgr.fit_pairs == 5 and lgr.effective == {"min_inliers": 3, "min_inlier_ratio": 0.11}
    assert ransac.fit_pairs == 2 and ransac.effective["min_inliers"] == 10   # the runs' own 10 is the stronger
    by_run = {r["run"].split("/")[-1]: r for r in rows}
    test = by_run["a_test"]
    assert (test["before"]["flagged"], test["before"]["flagged_correct"]) == (3, 1)
    assert (test["fitted"]["flagged"], test["fitted"]["flagged_correct"]) == (2, 1)   # the 30 % one passes the fit
    assert test["fitted"]["precision"] == 0.5 and test["fitted"]["recall"] == 1.0
    # "now": the rule the package ships (conf/estimator/lgr.yaml: 100 inliers, 18 %) drops all three
    assert lgr.shipped == {"min_inliers": 100, "min_inlier_ratio": 0.18} and test["now"]["flagged"] == 1
    assert by_run["b_val"]["fitted"]["flagged"] == 0 and by_run["fpfh_test"]["family"] == "ransac"


def test_the_table_and_its_json(sweep, capsys):
    out = sweep / "calibration.json"
    assert sc.main([str(sweep), "--fit-on", "val", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert ("lgr: shipped rule min_inliers 100, min_inlier_ratio 0.18; fitted min_inliers 3, min_inlier_ratio 0.11 "
            "(on 5 val pairs") in printed
    assert "| a_test | 3DMatch | 3 | 1 | 3 | 0.333 / 1.000 | 1 | 1.000 / 1.000 | 2 | 0.500 / 1.000 |" in printed
    document = json.loads(out.read_text())
    assert {r["family"] for r in document["rules"]} == {"lgr", "ransac"} and len(document["rows"]) == 5


def test_a_family_without_a_fit_run_is_named(sweep):
    with pytest.raises(FileNotFoundError, match="no val run of the ransac family"):
        sc.calibration_table([sweep / "a_val", sweep / "fpfh_test"], "val", 0.98)


def test_a_folder_that_holds_no_run_is_named(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="empty: neither a coff eval run"):
        sc.run_folders([tmp_path / "empty"])


def test_fit_on_refuses_the_per_run_options(sweep):
    with pytest.raises(SystemExit):
        sc.main([str(sweep), "--fit-on", "val", "--rule", "3,0.1"])
