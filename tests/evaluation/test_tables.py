"""The results tables as configs (``+table=NAME``, coff/conf/table): a tiny variant of the synthetic
table end to end, its rows as one ``coff eval -m`` and ``coff report`` the table: one folder per row
and benchmark, the planar / non-planar rows scored from each row's own run, numbers equal to the jobs'
summaries; a row whose checkpoint is not given is named before any job runs."""

from __future__ import annotations

import json

import torch

from coff.checkpoints import save_checkpoint
from coff.cli.main import main
from coff.models.geotransformer import GeoTransformerModel
from tests.evaluation.test_eval_app import summary_rows
from tests.evaluation.test_evaluate import TINY
from tests.evaluation.test_sweep_report import SCORES, run_coff


def test_the_synthetic_table_runs_end_to_end_on_the_tiny_data(synthetic_tiny, tmp_path):
    root = synthetic_tiny[0]
    torch.manual_seed(0)
    save_checkpoint(GeoTransformerModel(**TINY), tmp_path / "twin.pth", config={"name": "geotransformer", **TINY})
    table = tmp_path / "table"
    done = run_coff("eval", "-m", "+table=synthetic", f"dataset.root={root}", "dataset.benchmark=3DMatch",
                    "dataset.subset.stride=1", "row=fpfh_ransac,geometry", f"checkpoints.geometry={tmp_path / 'twin.pth'}",
                    f"out={table}", "quiet=true")
    assert done.returncode == 0, done.stderr[-3000:]
    assert sorted(p.name for p in table.iterdir() if p.is_dir()) == ["fpfh_ransac_3DMatch", "geometry_3DMatch"]
    for job in table.iterdir():
        if job.is_dir():
            rows = summary_rows(job)
            assert set(rows) == {"3DMatch", "3DMatch_planar", "3DMatch_nonplanar"}  # the tiny data: 1 pair each
            assert rows["3DMatch_planar"]["num_pairs"] + rows["3DMatch_nonplanar"]["num_pairs"] == rows["3DMatch"]["num_pairs"]
            assert sorted(p.name for p in (job / "features").iterdir()) == ["3DMatch"]  # each pair run once

    assert run_coff("report", str(table), "--out", str(tmp_path / "table.md")).returncode == 0
    reported = json.loads((tmp_path / "table.json").read_text())["evaluated"]
    assert {(row["method"], row["benchmark"]) for row in reported} == {
        (method, benchmark) for method in ("fpfh_ransac", "geometry")
        for benchmark in ("3DMatch", "3DMatch_planar", "3DMatch_nonplanar")}
    for row in reported:
        summary = summary_rows(table / f"{row['method']}_3DMatch")[row["benchmark"]]
        assert {key: row[key] for key in SCORES} == {key: summary[key] for key in SCORES}


def test_a_row_without_its_checkpoint_is_named_before_any_job_runs(synthetic_tiny, tmp_path, capsys):
    assert main(["eval", "-m", "+table=synthetic", f"dataset.root={synthetic_tiny[0]}", "row=geometry",
                 f"out={tmp_path / 'table'}"]) == 2
    assert "row geometry needs checkpoints.geometry: give it on the command line" in capsys.readouterr().err
    assert not (tmp_path / "table").exists()


def test_a_key_both_a_row_and_the_command_line_set_is_an_error(synthetic_tiny, tmp_path, capsys):
    """A table's row is what its config says (Table F's dataset.root per selector): a command line
    that would silently replace it is refused before any job runs."""
    assert main(["eval", "-m", "+table=synthetic", f"dataset.root={synthetic_tiny[0]}", "row=fpfh_ransac",
                 "backbone.voxel_size=0.05", f"out={tmp_path / 'table'}"]) == 2
    assert ("row fpfh_ransac sets backbone.voxel_size=0.04 and the command line sets backbone.voxel_size=0.05"
            in capsys.readouterr().err)
    assert not (tmp_path / "table").exists()


def test_every_table_config_names_its_rows_and_what_each_row_needs():
    from omegaconf import OmegaConf

    from coff.config import compose
    from coff.evaluation.app import row_overrides

    tables = {"synthetic": ("checkpoints",), "redkitchen": ("checkpoints", "roots"), "ablation_fusion": ("checkpoints",),
              "backbones": ("checkpoints",),
              "ablation_views": ("checkpoints", "roots"), "calibration": ("checkpoints", "roots"),
              "fpfh_normals": ("roots",)}
    for table, needs in tables.items():
        cfg = compose("eval", [f"+table={table}"], return_hydra_config=True)
        rows = cfg.hydra.sweeper.params.row.split(",")
        assert rows == list(cfg.rows)
        subdir = OmegaConf.to_container(cfg.hydra.sweep)["subdir"]
        assert subdir in ("${row}_${dataset.benchmark}", "${row}")  # resumable folders
        given = [f"{group}.{name}=/given/{group}/{name}" for group in needs for name in cfg[group]]
        for row in rows:
            cfg = compose("eval", [f"+table={table}", f"row={row}", *given])
            overrides = row_overrides(cfg)
            assert all("${" not in o and "???" not in o for o in overrides), (table, row, overrides)
            assert any(o.startswith("checkpoint=/given/") for o in overrides) or row.startswith("fpfh")
            # a row per folder pins its benchmark (calibration: synthetic and redkitchen rows differ in more)
            assert subdir != "${row}" or any(o.startswith("dataset.benchmark=") for o in overrides), (table, row)
