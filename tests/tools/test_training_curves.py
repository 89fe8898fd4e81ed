"""``python -m coff.tools.training_curves RUN...``: windowed means of a run's logged step values."""

from __future__ import annotations

import pytest

from coff.tools.training_curves import main, read_curves, windowed


def _run(tmp_path, rows: list[tuple[int, float, float]], version: int = 0):
    log = tmp_path / "run" / "logs" / f"version_{version}" / "metrics.csv"
    log.parent.mkdir(parents=True)
    lines = ["epoch,step,train/loss_epoch,train/loss_step,train/pir_step"]
    lines += [f"0,{step},,{loss},{pir}" for step, loss, pir in rows]
    lines.append("0,99,2.5,,")  # an epoch row: no step values
    log.write_text("\n".join(lines) + "\n")
    return tmp_path / "run"


def test_windows_average_the_logged_steps_and_a_resume_continues_the_curve(tmp_path, capsys):
    run = _run(tmp_path, [(0, 3.0, 0.0), (5, 2.0, 0.5), (10, 1.0, 1.0)])
    resumed = run / "logs" / "version_1" / "metrics.csv"
    resumed.parent.mkdir()
    resumed.write_text("epoch,step,train/loss_step,train/pir_step\n0,12,0.5,1.0\n")
    curves = read_curves(run, ["loss", "pir"])
    assert sorted(curves) == [0, 5, 10, 12]
    rows = windowed(curves, ["loss", "pir"], 10)
    assert rows == [(0, 9, {"loss": 2.5, "pir": 0.25}), (10, 19, {"loss": 0.75, "pir": 1.0})]
    assert main([str(run), "--window", "10", "--keys", "loss,pir"]) == 0
    assert "| 0-9 | 2.5000 | 0.2500 |" in capsys.readouterr().out


def test_a_folder_without_logs_is_one_line(tmp_path, capsys):
    assert main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no logs/version_*/metrics.csv" in err
    with pytest.raises(SystemExit):
        main([str(tmp_path), "--window", "0"])
