"""deepi2p.figures: the classification, histogram, projection and iterations figures are written."""

import math

import numpy as np
import torch

from deepi2p.figures import classification_figure, error_histograms, iterations_figure, projection_figure
from deepi2p.geometry import frustum_labels, yaw_translation_pose
from deepi2p.solvers import PAPER_COST, InverseProjectionSolver, SolverSchedule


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
