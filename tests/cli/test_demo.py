"""`deepi2p demo`: trains, evaluates and writes its metrics into the run folder."""

import json
from pathlib import Path

import pytest
import torch

from deepi2p.cli import main
from tests.conftest import tiny_fit_args


@pytest.mark.slow
def test_demo_trains_evaluates_and_writes_metrics_into_the_run_folder(tiny_world, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["demo", *tiny_fit_args(tiny_world, tmp_path / "runs")]) == 0
    run = tmp_path / "runs" / "synthetic" / "csv" / "version_0"
    metrics = json.loads((run / "metrics.json").read_text())
    assert {"InverseProjectionCells2D", "GridPnPSolver"} == set(metrics["solvers"])
    baselines = metrics["baselines"]
    assert 0.5 < baselines["all_outside_accuracy"] < 1.0
    assert abs(baselines["all_outside_accuracy"] + baselines["inside_fraction"] - 1) < 1e-9
    assert 0.0 <= baselines["identity_success_rate"] <= 1.0
    out = capsys.readouterr().out
    assert "trivial answers" in out and "synthetic/csv/version_0" in out
    # the checkpoint named in metrics.json holds the weights the demo evaluated
    final = Path(metrics["checkpoint"])
    assert final.name == "final.ckpt" and final.is_file()
    # the weights scored are those of the last step, chosen by no metric, on a
    # test sequence that validation never saw
    assert torch.load(final, weights_only=False)["global_step"] == 3  # tiny_fit_args' max_steps
    assert metrics["sequences"] == {"train": ["00"], "val": ["01"], "test": ["02"]} and metrics["split"] == "test"
    assert (
        main(
            [
                "evaluate",
                "--config",
                str(run / "config.yaml"),
                "--ckpt_path",
                str(final),
                "--output",
                str(tmp_path / "again"),
            ]
        )
        == 0
    )
    again = json.loads((tmp_path / "again" / "metrics.json").read_text())
    for name, entry in metrics["solvers"].items():
        assert {k: v for k, v in again["solvers"][name].items() if k != "time_per_frame"} == {
            k: v for k, v in entry.items() if k != "time_per_frame"
        }
