"""`deepi2p report`: two runs rendered, an earlier report kept, a missing run named."""

import json

import pytest

from deepi2p.cli import report


def _write_run(folder, success_curve):
    log = folder / "csv" / "version_0"
    log.mkdir(parents=True)
    rows = ["epoch,step,train/loss,val/InverseProjectionSolver/success,val/frustum_acc"]
    for i, success in enumerate(success_curve):
        rows.append(f"{i},{10 * i},{1.0 / (i + 1)},,")
        rows.append(f"{i},{10 * i + 9},,{success},{0.8 + 0.05 * i}")
    (log / "metrics.csv").write_text("\n".join(rows) + "\n")


def test_report_renders_two_runs(tmp_path):
    _write_run(tmp_path / "attention", [0.1, 0.4, 0.7])
    _write_run(tmp_path / "no_attention", [0.1, 0.2, 0.3])
    (tmp_path / "no_attention" / "metrics.json").write_text(
        json.dumps(
            {"solvers": {"InverseProjectionSolver": {"success_rate": 0.25, "rte_mean": 3.5}}, "frustum_accuracy": 0.9}
        )
    )
    out = tmp_path / "report"
    assert report.main([str(tmp_path / "attention"), str(tmp_path / "no_attention"), "--output", str(out)]) == 0
    table = (out / "report.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| val/InverseProjectionSolver/success"))
    assert row.split("|")[2].strip() == "0.7" and row.split("|")[3].strip() == "0.3"
    assert "eval/InverseProjectionSolver/success_rate" in table and "0.25" in table
    assert "<table>" in (out / "report.html").read_text()
    assert (out / "curves.png").stat().st_size > 1000


def test_report_keeps_an_earlier_report(tmp_path, capsys):
    _write_run(tmp_path / "a", [0.1, 0.4])
    out = tmp_path / "report"
    out.mkdir()
    (out / "report.md").write_text("earlier")
    with pytest.raises(SystemExit) as exit_info:
        report.main([str(tmp_path / "a"), "--output", str(out)])
    assert exit_info.value.code == 2 and "--overwrite" in capsys.readouterr().err
    assert (out / "report.md").read_text() == "earlier" and not (out / "curves.png").exists()
    assert report.main([str(tmp_path / "a"), "--output", str(out), "--overwrite"]) == 0
    assert "val/InverseProjectionSolver/success" in (out / "report.md").read_text()


def test_report_names_a_missing_run(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        report.main([str(tmp_path / "nope")])
    assert exit_info.value.code == 2
    assert "nope" in capsys.readouterr().err
