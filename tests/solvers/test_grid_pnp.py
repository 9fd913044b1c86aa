"""GridPnPSolver: poses from grid cells by RANSAC EPnP, and the failures it flags."""

import torch

from deepi2p.geometry import grid_labels, registration_errors
from deepi2p.solvers import GridPnPSolver, PoseSolver
from tests.solvers.helpers import SIZE, kitti_batch, success, synthetic_scene

# The 2 cores are shared: one thread avoids OpenMP spin-waits under load.
torch.set_num_threads(1)


def test_grid_pnp_recovers_the_pose_from_exact_grid_labels(kitti_sample):
    batch = kitti_batch(kitti_sample, 2, seed=1)
    solver = GridPnPSolver()
    assert isinstance(solver, PoseSolver) and solver.label_kind == "grid"
    result = solver(batch["points"], batch["grid_label"], batch["K"], SIZE)
    errors = registration_errors(result.pose, batch["G_gt"])
    assert result.success.all()
    assert (errors["rte"] < 1.0).all() and (errors["rre"] < 3.0).all(), errors
    again = solver(batch["points"], batch["grid_label"], batch["K"], SIZE)
    assert torch.equal(result.pose, again.pose)


def test_grid_pnp_rejects_wrong_cells_by_ransac():
    # 30% of the inside points moved to a random wrong cell: RANSAC keeps the rest
    points, G_gt, K, _ = synthetic_scene(2, n=4096, seed=21)
    cells = grid_labels(points, G_gt, K, SIZE)
    g = torch.Generator().manual_seed(0)
    num_cells = (SIZE[0] // 32) * (SIZE[1] // 32)
    moved = (cells >= 0) & (torch.rand(cells.shape, generator=g) < 0.3)
    shifted = (cells + torch.randint(1, num_cells, cells.shape, generator=g)) % num_cells
    wrong = torch.where(moved, shifted, cells)
    assert (wrong != cells).sum() > 0.25 * (cells >= 0).sum()
    result = GridPnPSolver()(points, wrong, K, SIZE)
    assert result.success.all() and success(result, G_gt).all(), registration_errors(result.pose, G_gt)
    assert (result.cost > 0.2).all()  # the moved cells are counted as outliers


def test_grid_pnp_flags_a_camera_outside_the_cloud():
    # cells that only a camera far beyond the cloud explains: every point in
    # one cell (EPnP answers with a distant camera); flagged, not returned
    points, G_gt, K, _ = synthetic_scene(1, n=1024, seed=22)
    cells = torch.full((1, 1024), 7)
    result = GridPnPSolver()(points, cells, K, SIZE)
    assert not result.success.any() and torch.isinf(result.cost).all()
    assert torch.equal(result.pose, torch.eye(4)[None])


def test_grid_pnp_keeps_the_reference_settings_and_fails_on_non_finite_points():
    # the reference code's RANSAC: 0.6 cells, 500 iterations, 0.99 confidence, at least 6 points, seed 0
    assert GridPnPSolver().config["init_args"] == {
        "reprojection_threshold": 0.6,
        "iterations": 500,
        "confidence": 0.99,
        "min_points": 6,
        "seed": 0,
    }
    points, G_gt, K, _ = synthetic_scene(1, n=2048, seed=23)
    cells = grid_labels(points, G_gt, K, SIZE)
    inside = (cells[0] >= 0).nonzero()[:, 0]
    broken = points.clone()
    assert GridPnPSolver()(points, cells, K, SIZE).success.all()
    broken[0, inside[:20]] = float("nan")  # labelled inside, but no position: a failed solve, not a guess
    result = GridPnPSolver()(broken, cells, K, SIZE)
    assert not result.success.any() and torch.isinf(result.cost).all() and torch.equal(result.pose, torch.eye(4)[None])


def test_grid_pnp_flags_too_few_points():
    points, G_gt, K, _ = synthetic_scene(2, n=512, seed=5)
    cells = grid_labels(points, G_gt, K, SIZE)
    cells[0] = -1
    cells[1, :] = torch.where(torch.arange(512) < 3, cells[1], torch.full_like(cells[1], -1))
    result = GridPnPSolver()(points, cells, K, SIZE)
    assert not result.success.any()
    assert torch.equal(result.pose, torch.eye(4).expand(2, 4, 4)) and torch.isinf(result.cost).all()
