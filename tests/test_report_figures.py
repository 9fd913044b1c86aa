import json
import math

import numpy as np
import pytest
import torch

from deepi2p.cli import report
from deepi2p.figures import classification_figure, error_histograms, iterations_figure, projection_figure
from deepi2p.geometry import frustum_labels, yaw_translation_pose
from deepi2p.solvers import PAPER_COST, InverseProjectionSolver, SolverSchedule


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


def test_figures_are_written(tmp_path):
    g = torch.Generator().manual_seed(0)
    points = (torch.rand(2000, 3, generator=g) - 0.5) * torch.tensor([40.0, 4.0, 40.0])
    K = torch.tensor([[200.0, 0.0, 128.0], [0.0, 200.0, 32.0], [0.0, 0.0, 1.0]])
    G = torch.eye(4)
    label = frustum_labels(points, G, K, (64, 256))
    pred = label.clone()
    pred[:100] = ~pred[:100]
    image = torch.rand(3, 64, 256, generator=g)
    for path in (
        classification_figure(image, points, G, K, label, pred, tmp_path / "cls.png"),
        projection_figure(image, points, G, K, tmp_path / "proj.png"),
        error_histograms(
            {"a": {"rte": np.array([0.1, 1.0, math.inf]), "rre": np.array([1.0, 2.0, 90.0])}}, tmp_path / "hist.png"
        ),
    ):
        assert path.stat().st_size > 1000
    assert not list(tmp_path.glob(".*tmp*"))


def test_iterations_figure_is_written(tmp_path):
    g = torch.Generator().manual_seed(1)
    points = (torch.rand(3000, 3, generator=g) - 0.5) * torch.tensor([40.0, 4.0, 40.0])
    K = torch.tensor([[200.0, 0.0, 128.0], [0.0, 200.0, 32.0], [0.0, 0.0, 1.0]])
    G = yaw_translation_pose(torch.tensor(0.3), torch.tensor([1.0, 0.0, -2.0]))
    label = frustum_labels(points, G, K, (64, 256))
    paper = InverseProjectionSolver(
        num_inits=8, schedule=SolverSchedule(coarse_iterations=5, iterations=5), **PAPER_COST
    )
    trace = paper.trace(points, label, K, (64, 256))
    with_truth = iterations_figure(trace, points, label, G, tmp_path / "it.png")
    without = iterations_figure(trace, points, label, None, tmp_path / "it_nogt.png")
    assert with_truth.stat().st_size > 1000 and without.stat().st_size > 1000
    # a dead-zone stage off the chosen path (clean labels: the exact pose wins)
    robust = InverseProjectionSolver(
        num_inits=8,
        schedule=SolverSchedule(coarse_iterations=5, iterations=5),
        selection="consensus",
        boundary_margin=2.0,
    )
    trace = robust.trace(points, label, K, (64, 256))
    assert trace.stages[-1].chosen is None
    assert iterations_figure(trace, points, label, G, tmp_path / "it_robust.png").stat().st_size > 1000
