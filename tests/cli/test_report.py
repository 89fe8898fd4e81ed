"""``coff report``: writes the report and says what it wrote; a folder with nothing to report is one
line naming it (exit code 2)."""

from __future__ import annotations

from coff.cli.main import main
from tests.report.training_run import make_training_run


def test_report_of_a_training_run(tmp_path, capsys):
    make_training_run(tmp_path / "run", 1e-4)
    assert main(["report", str(tmp_path / "run"), "--out", str(tmp_path / "REPORT.md"), "--window", "5"]) == 0
    out = capsys.readouterr().out
    for name in ("REPORT.md", "REPORT.csv", "REPORT.json", "REPORT_training.csv", "REPORT_figures/training.png"):
        assert f"wrote {tmp_path / name}\n" in out
    assert "## Training runs" in (tmp_path / "REPORT.md").read_text()


def test_nothing_to_report_is_one_line(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty"), "--out", str(tmp_path / "REPORT.md")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: {tmp_path / 'empty'}: nothing to report below it")
    assert not (tmp_path / "REPORT.md").exists()
    assert main(["report", str(tmp_path / "empty"), "--out", str(tmp_path / "no" / "REPORT.md")]) == 2
    assert "the folder" in capsys.readouterr().err
