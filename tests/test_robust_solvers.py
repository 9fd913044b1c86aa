import math

import pytest
import torch
from scipy.spatial.transform import Rotation
from test_solvers import SIZE, paper_solver, success, synthetic_scene

from deepi2p.geometry import (
    frustum_labels,
    grid_labels,
    make_pose,
    project_points_masked,
    registration_errors,
    transform_points,
    yaw_translation_pose,
)
from deepi2p.solvers import (
    PAPER_COST,
    ROBUST_OPTIONS,
    FrustumCost,
    InverseProjectionSolver,
    SolverSchedule,
    flip_far_edges,
    flip_near_boundary,
    flip_random,
    grid_from_frustum,
    shift_cells,
)
from deepi2p.solvers.core import FrustumProblem, cauchy, cell_bounds, frustum_residuals

torch.set_num_threads(1)


def test_cauchy_kernel_known_values():
    s = torch.tensor([0.0, 4.0, 25.0, 100.0])
    rho, w = cauchy(s, 2.0)
    assert torch.allclose(rho, 4 * torch.log1p(s / 4)) and torch.allclose(w, 1 / (1 + s / 4))


def test_behind_camera_term_is_alpha_times_the_depth_behind():
    X = torch.tensor([[0.0, 0.0, -5.0], [0.0, 0.0, -500.0]])
    K = torch.tensor([[360.0, 0.0, 256.0], [0.0, 360.0, 80.0], [0.0, 0.0, 1.0]])
    (r1, c1), (r0, _) = frustum_residuals(X, K, SIZE, alpha=10.0, z_min=0.1, grad=True)
    assert r1.tolist() == pytest.approx([51.0, 5001.0])
    assert c1.tolist() == [[0.0, 0.0, -10.0], [0.0, 0.0, -10.0]]  # only the depth pulls
    assert r0.tolist() == [0.0, 0.0]  # a point behind the camera is outside


def test_agreement_counts_the_labels_a_pose_reproduces():
    points, G_gt, K, labels = synthetic_scene(1, n=2048, seed=8)
    problem = FrustumProblem(points, labels, K, SIZE, 10.0, 0.1, 1.0)
    away = yaw_translation_pose(torch.tensor(math.pi / 2), torch.zeros(3)) @ G_gt[0]
    count = problem.agreement(torch.stack([G_gt[0], away])[None].double())
    assert count[0, 0] == 2048 and count[0, 1] < 2048


NOISE = {
    "random 5%": lambda labels, *geometry, g: flip_random(labels, 0.05, g),
    "network-like": lambda labels, *geometry, g: flip_far_edges(labels, *geometry, SIZE, 0.5, generator=g),
}

# each variant: what it changes in the paper's cost
VARIANTS = {
    "paper": {},
    "consensus": {"selection": "consensus"},
    "cauchy 5 px": {"frustum_cost": FrustumCost(loss_scale=5.0), "selection": "consensus"},
    "min outside + consensus": {"outside_residual": "min", "selection": "consensus"},
    "boundary 2 m": {"outside_residual": "min", "selection": "consensus", "boundary_margin": 2.0},
    "robust default": ROBUST_OPTIONS,
}


@pytest.mark.parametrize("noise", list(NOISE))
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_variant_recovers_the_pose_under_fixed_noise(variant, noise):
    points, G_gt, K, labels = synthetic_scene(2, seed=9)
    noisy = NOISE[noise](labels, points, G_gt, K, g=torch.Generator().manual_seed(0))
    result = paper_solver(**VARIANTS[variant])(points, noisy, K, SIZE)
    assert success(result, G_gt).all()


def test_consensus_beats_the_truth_under_boundary_flips():
    # Flips within 2 m of the side planes are biased where the bottom plane
    # grazes the ground (a 2 m band there is ~17 m long): a wrong pose then
    # explains more labels than the truth. Consensus must find at least the
    # truth's count, which is all a label-driven solver can promise.
    points, G_gt, K, labels = synthetic_scene(2, seed=9)
    noisy = flip_near_boundary(labels, points, G_gt, K, SIZE, 2.0, generator=torch.Generator().manual_seed(0))
    solver = paper_solver(outside_residual="min", selection="consensus")
    result = solver(points, noisy, K, SIZE)
    problem = solver._problem(points, noisy, K, SIZE)
    count = problem.agreement(torch.stack([G_gt.double(), result.pose.double()], 1))
    assert (count[:, 1] >= count[:, 0]).all()


def test_min_outside_residual_is_the_nearest_border_distance():
    K = torch.tensor([[360.0, 0.0, 256.0], [0.0, 360.0, 80.0], [0.0, 0.0, 1.0]])
    # Projects to (u, v) = (10, 40): 10 px from the left border, 40 px from the top.
    X = torch.tensor([[(10 - 256) / 360 * 2, (40 - 80) / 360 * 2, 2.0]])
    for outside, expected in (("sum", 50.0), ("min", 10.0)):
        _, (r0, c0) = frustum_residuals(X, K, SIZE, 10.0, 0.1, outside, grad=True)
        assert r0.item() == pytest.approx(expected, abs=1e-3)
    # "min": only the u border pulls (the gradient has no v part through y).
    assert c0[..., 1].item() == 0.0


def test_metric_residuals_are_distances_to_the_side_planes():
    # (the boundary hypothesis's residuals, `boundary_margin`)
    K = torch.tensor([[360.0, 0.0, 256.0], [0.0, 360.0, 80.0], [0.0, 0.0, 1.0]])
    # 1 m past the right side plane (u = W) at depth 10, and one inside the
    # image, 0.5 m from the top side plane (v = 0) and far from the others.
    right = torch.tensor([512.0 - 256.0, 360.0]) / math.hypot(256.0, 360.0)  # unit normal (x, z) of u = W
    x_on_plane = 10 * 256.0 / 360.0
    top = torch.tensor([360.0, 80.0]) / math.hypot(360.0, 80.0)  # unit normal (y, z) of v = 0, pointing inside
    X = torch.tensor(
        [[x_on_plane + right[1].item(), 0.0, 10.0 - right[0].item()], [0.0, -10 * 80 / 360 + 0.5 / top[0].item(), 10.0]]
    )
    (r1, _), (r0, _) = frustum_residuals(X, K, SIZE, 1.0, 0.1, "min", metres=True)
    assert r1[0].item() == pytest.approx(1.0, rel=1e-4)
    assert r0[1].item() == pytest.approx(0.5, rel=1e-3)
    # In pixels the same points are tens of pixels away.
    (p1, _), (p0, _) = frustum_residuals(X, K, SIZE, 10.0, 0.1, "min")
    assert p1[0].item() > 20 and p0[1].item() > 10


@pytest.mark.parametrize(
    "metres, outside, margin",
    [(False, "sum", 0.0), (False, "min", 0.0), (True, "sum", 0.0), (True, "min", 0.0), (True, "min", 0.5)],
)
def test_residual_gradients_match_finite_differences(metres, outside, margin):
    K = torch.tensor([[360.0, 0.0, 256.0], [0.0, 360.0, 80.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    X = (torch.rand(300, 3, generator=g, dtype=torch.float64) - 0.5) * 20 + torch.tensor(
        [0.0, 0.0, 8.0], dtype=torch.float64
    )

    def residuals(X, grad=False):
        alpha = 1.0 if metres else 10.0
        return frustum_residuals(X, K, SIZE, alpha, 0.1, outside, metres=metres, margin=margin, grad=grad)

    (_, c1), (_, c0) = residuals(X, grad=True)
    for k in range(3):
        step = torch.zeros(3, dtype=torch.float64)
        step[k] = 1e-6
        (r1p, _), (r0p, _) = residuals(X + step)
        (r1m, _), (r0m, _) = residuals(X - step)
        assert torch.allclose((r1p - r1m) / 2e-6, c1[..., k], atol=1e-5)
        assert torch.allclose((r0p - r0m) / 2e-6, c0[..., k], atol=1e-5)


def test_margin_is_a_dead_zone_that_counts_as_explained():
    # (the boundary hypothesis's problem)
    points, G_gt, K, labels = synthetic_scene(1, n=2048, seed=8)
    nudged = yaw_translation_pose(torch.tensor(0.0), torch.tensor([0.3, 0.0, 0.0])) @ G_gt[0]
    poses = torch.stack([G_gt[0], nudged])[None].double()
    for margin, zero in ((0.0, False), (1.0, True)):
        problem = FrustumProblem(points, labels, K, SIZE, 1.0, 0.1, 1.0, "min", metres=True, margin=margin)
        cost, count = problem.cost(poses), problem.agreement(poses)
        assert cost[0, 0] == 0 and count[0, 0] == 2048
        # 0.3 m sideways contradicts some labels by less than 1 m
        assert (cost[0, 1] == 0) == zero and (count[0, 1] == 2048) == zero


def test_boundary_margin_recovers_the_pose_under_boundary_flips_and_keeps_clean_labels_exact():
    # The configs' default: the exact pixel solution and a 2 m dead-zone one,
    # chosen by the graded consensus. Boundary flips: the exact solution backs
    # off (the default without the margin fails), the dead-zone one wins.
    points, G_gt, K, labels = synthetic_scene(2, seed=9)
    noisy = flip_near_boundary(labels, points, G_gt, K, SIZE, 2.0, generator=torch.Generator().manual_seed(0))
    exact = paper_solver(outside_residual="min", selection="consensus")
    robust = paper_solver(outside_residual="min", selection="consensus", boundary_margin=2.0)
    assert not success(exact(points, noisy, K, SIZE), G_gt).any()
    assert success(robust(points, noisy, K, SIZE), G_gt).all()
    # Clean labels: the exact solution reproduces every label at both
    # tolerances and is kept (the dead-zone one stops anywhere within 2 m).
    clean = robust(points, labels, K, SIZE)
    assert registration_errors(clean.pose, G_gt)["rte"].max() < 0.1
    assert torch.allclose(clean.pose, exact(points, labels, K, SIZE).pose)


def test_boundary_margin_trace_has_the_dead_zone_stage():
    points, G_gt, K, labels = synthetic_scene(1, seed=9)
    noisy = flip_near_boundary(labels, points, G_gt, K, SIZE, 2.0, generator=torch.Generator().manual_seed(0))
    solver = paper_solver(outside_residual="min", selection="consensus", boundary_margin=2.0)
    trace = solver.trace(points[0], noisy[0], K[0], SIZE)
    refined, dead_zone = trace.stages[-2:]
    assert dead_zone.name == "2D, 2 m dead zone"
    assert torch.allclose(trace.result.pose, solver(points, noisy, K, SIZE).pose[0])
    # under boundary flips the dead-zone pose wins; it started from a refined pose
    assert dead_zone.chosen is not None
    assert torch.allclose(dead_zone.poses[-1, dead_zone.chosen].to(trace.result.pose.dtype), trace.result.pose)
    assert torch.allclose(dead_zone.poses[0, dead_zone.chosen], refined.poses[-1, refined.chosen])
    # clean labels: the exact pose wins and the dead-zone stage is off the path
    clean = solver.trace(points[0], labels[0], K[0], SIZE)
    assert clean.stages[-1].chosen is None
    assert torch.allclose(
        clean.stages[-2].poses[-1, clean.stages[-2].chosen].to(clean.result.pose.dtype), clean.result.pose
    )


def test_coarse_outside_residual_is_the_subsample_problems():
    points, G_gt, K, labels = synthetic_scene(1, seed=9)
    solver = paper_solver(outside_residual="min", coarse_outside_residual="sum")
    sub, _ = solver.starts(points, labels, K, SIZE, torch.Generator().manual_seed(0))
    full = solver._problem(points, labels, K, SIZE)
    assert sub.outside == "sum" and full.outside == "min"
    assert (
        InverseProjectionSolver(outside_residual="min", coarse_outside_residual=None)
        .starts(points, labels, K, SIZE, torch.Generator())[0]
        .outside
        == "min"
    )
    with pytest.raises(ValueError, match="coarse_outside_residual"):
        InverseProjectionSolver(coarse_outside_residual="max")


def test_the_solvers_defaults_are_the_robust_options_and_paper_cost_the_papers():
    # a config naming the class alone gets the label-noise-robust solver;
    # PAPER_COST is the paper's (Eq. 13-14, lowest cost, no dead zone)
    robust, paper = InverseProjectionSolver(), InverseProjectionSolver(**PAPER_COST)
    assert {name: getattr(robust, name) for name in ROBUST_OPTIONS} == ROBUST_OPTIONS
    assert ROBUST_OPTIONS == {
        "outside_residual": "min",
        "coarse_outside_residual": "sum",
        "selection": "consensus",
        "boundary_margin": 2.0,
    }
    assert (paper.outside_residual, paper.coarse_outside_residual, paper.selection, paper.boundary_margin) == (
        "sum",
        None,
        "cost",
        0.0,
    )
    assert robust.name == paper.name == "InverseProjection2D"
    # the defaults add the dead-zone stage; the paper's solve has none
    points, _, K, labels = synthetic_scene(1, n=1024, seed=9)
    quick = SolverSchedule(coarse_iterations=2, iterations=2, boundary_iterations=2)
    stages = [
        len(
            InverseProjectionSolver(num_inits=4, schedule=quick, **options)
            .trace(points[0], labels[0], K[0], SIZE)
            .stages
        )
        for options in ({}, PAPER_COST)
    ]
    assert stages[0] == stages[1] + 1


def test_boundary_margin_is_validated():
    with pytest.raises(ValueError, match="consensus"):
        InverseProjectionSolver(boundary_margin=2.0, selection="cost")
    with pytest.raises(ValueError, match="boundary_margin"):
        InverseProjectionSolver(boundary_margin=-1.0, selection="consensus")
    for option in ("boundary_top", "boundary_iterations"):
        with pytest.raises(ValueError, match=option):
            SolverSchedule(**{option: 0})


def test_cell_bounds_are_the_cells_and_the_image_without_a_cell():
    # a 160 x 512 image has 16 columns of 32 px: cell 17 is row 1, column 1
    u0, u1, v0, v1 = cell_bounds(torch.tensor([[17, 0, -1]]), SIZE, 32)
    assert [u0[0, 0].item(), u1[0, 0].item(), v0[0, 0].item(), v1[0, 0].item()] == [32.0, 64.0, 32.0, 64.0]
    assert [u0[0, 1].item(), u1[0, 1].item(), v0[0, 1].item(), v1[0, 1].item()] == [0.0, 32.0, 0.0, 32.0]
    assert [u0[0, 2].item(), u1[0, 2].item(), v0[0, 2].item(), v1[0, 2].item()] == [0.0, 512.0, 0.0, 160.0]


def test_grid_cells_constrain_the_pose_more_than_the_frustum():
    points, G_gt, K, labels = synthetic_scene(1, n=4096, seed=12)
    cells = grid_labels(points, G_gt, K, SIZE)
    # 3 deg of yaw keeps most points in the image but moves many across cells
    turned = yaw_translation_pose(torch.tensor(0.05), torch.zeros(3)) @ G_gt[0]
    poses = torch.stack([G_gt[0], turned])[None].double()
    plain = InverseProjectionSolver(**PAPER_COST)
    gridded = InverseProjectionSolver(grid_cells=True, **PAPER_COST)
    frustum_cost = plain._problem(points, labels, K, SIZE).cost(poses)
    cell_cost = gridded._problem(points, labels, K, SIZE, cells).cost(poses)
    assert frustum_cost[0, 0] == 0 and cell_cost[0, 0] == 0
    assert cell_cost[0, 1] > 3 * frustum_cost[0, 1] > 0
    assert gridded.name == "InverseProjectionCells2D" and gridded.label_kind == "grid"


def test_grid_cells_recover_the_pose_under_noisy_cells():
    points, G_gt, K, labels = synthetic_scene(2, seed=13)
    cells = grid_labels(points, G_gt, K, SIZE)
    g = torch.Generator().manual_seed(0)
    # a classifier that gets the frustum right but a third of the cells wrong (a neighbour)
    wrong = (torch.rand(cells.shape, generator=g) < 0.33) & (cells >= 0)
    noisy = torch.where(
        wrong, (cells + torch.where(torch.rand(cells.shape, generator=g) < 0.5, 1, -1)).clamp(0, 79), cells
    )
    result = paper_solver(grid_cells=True, outside_residual="min", selection="consensus")(points, noisy, K, SIZE)
    assert success(result, G_gt).all()


def test_shift_cells_moves_to_a_neighbouring_cell_at_the_given_rate():
    # 160 x 512 in 32 px cells: 5 rows x 16 columns; cell 35 is row 2, column 3 (interior)
    cells = torch.full((1, 20000), 35)
    cells[0, :1000] = -1
    moved = shift_cells(cells, SIZE, 0.4, generator=torch.Generator().manual_seed(0))
    assert (moved[0, :1000] == -1).all()
    changed = moved[0, 1000:] != 35
    assert 0.38 < changed.float().mean() < 0.42
    row, col = torch.div(moved[0, 1000:][changed], 16, rounding_mode="floor"), moved[0, 1000:][changed] % 16
    assert ((row - 2).abs() <= 1).all() and ((col - 3).abs() <= 1).all()
    assert len(set(zip(row.tolist(), col.tolist()))) == 8  # every neighbour is drawn
    # a corner cell moves only onto the grid
    corner = shift_cells(torch.zeros(1, 500, dtype=torch.long), SIZE, 1.0, generator=torch.Generator().manual_seed(1))
    assert set(corner[0].tolist()) <= {0, 1, 16, 17}
    assert (shift_cells(cells, SIZE, 0.0) == cells).all()


def test_grid_from_frustum_keeps_true_cells_and_gives_flipped_points_the_nearest():
    points, G_gt, K, labels = synthetic_scene(1, n=2048, seed=5)
    truth = grid_labels(points, G_gt, K, SIZE)
    noisy = flip_random(labels, 0.1, torch.Generator().manual_seed(2))
    grid = grid_from_frustum(noisy, truth, points, G_gt, K, SIZE)
    assert ((grid >= 0) == noisy).all()
    kept, flipped_in = noisy & labels, noisy & ~labels
    assert (grid[kept] == truth[kept]).all()
    assert flipped_in.sum() > 50 and (grid[flipped_in] >= 0).all() and (grid[flipped_in] < 80).all()
    # the nearest cell of a point flipped in lies on the image border when it projects outside
    uv, front = project_points_masked(transform_points(G_gt, points), K)
    beside = flipped_in & front & (uv[..., 0] > 512) & (uv[..., 1] > 0) & (uv[..., 1] < 160)
    assert beside.any() and (grid[beside] % 16 == 15).all()


def test_grid_cells_recover_the_pose_under_flips_and_shifted_cells():
    points, G_gt, K, labels = synthetic_scene(2, seed=14)
    g = torch.Generator().manual_seed(3)
    noisy = flip_random(labels, 0.05, g)
    cells = shift_cells(
        grid_from_frustum(noisy, grid_labels(points, G_gt, K, SIZE), points, G_gt, K, SIZE), SIZE, 0.4, generator=g
    )
    result = paper_solver(grid_cells=True, outside_residual="min", selection="consensus")(points, cells, K, SIZE)
    assert success(result, G_gt).all()


def test_coherent_shift_moves_every_cell_of_an_item_the_same_way():
    cells = torch.full((6, 3000), 35)  # interior: no clamping
    moved = shift_cells(cells, SIZE, 0.5, generator=torch.Generator().manual_seed(4), coherent=True)
    directions = []
    for item in moved:
        changed = item[item != 35]
        assert 0.45 < len(changed) / 3000 < 0.55 and len(set(changed.tolist())) == 1
        directions.append(changed[0].item())
    assert len(set(directions)) > 1  # drawn per item


@pytest.mark.parametrize(
    "options",
    [PAPER_COST, {**PAPER_COST, "outside_residual": "min", "selection": "consensus"}],
    ids=["paper", "min-consensus"],
)
def test_grid_cells_in_3d_recover_a_tilted_camera_under_flips_and_shifted_cells(options):
    # the camera pitched 3 deg and rolled 2 deg: outside the 2D family, which
    # the 3D stage's six degrees of freedom must leave; "paper": the paper's cost on
    # the cells, configs/solver_3d.yaml's 3D solver
    points, G_gt, K, _ = synthetic_scene(2, seed=15)
    tilt = torch.tensor(Rotation.from_euler("xz", [3.0, -2.0], degrees=True).as_matrix(), dtype=torch.float32)
    G_gt = make_pose(tilt, torch.zeros(3)) @ G_gt
    labels = frustum_labels(points, G_gt, K, SIZE)
    g = torch.Generator().manual_seed(4)
    noisy = flip_random(labels, 0.05, g)
    cells = shift_cells(
        grid_from_frustum(noisy, grid_labels(points, G_gt, K, SIZE), points, G_gt, K, SIZE), SIZE, 0.4, generator=g
    )
    options = {"grid_cells": True, **options}
    tilted = registration_errors(InverseProjectionSolver(dof="3d", **options)(points, cells, K, SIZE).pose, G_gt)
    level = registration_errors(InverseProjectionSolver(dof="2d", **options)(points, cells, K, SIZE).pose, G_gt)
    assert (tilted["rte"] < 0.4).all() and (tilted["rre_geodesic"] < 1.0).all(), tilted
    assert (level["rre_geodesic"] > 3.0).all()  # a level camera cannot explain the tilt


@pytest.mark.slow
def test_the_robust_default_keeps_its_published_real_kitti_numbers(kitti_sample):
    # the numbers the README and the KITTI / Oxford configs quote: on the
    # shared real sample (8 frames x 4 perturbations, 20480 points, oracle
    # labels) the robust default registers every clean pair and >= 90% with
    # 5% random flips or with flips within 2 m of the frustum's sides
    from test_solvers import kitti_batch

    from deepi2p.solvers import corrupt_labels

    batches = [kitti_batch(kitti_sample, 8, seed=seed) for seed in range(4)]
    solver = InverseProjectionSolver()  # its defaults
    rates = {}
    for name, noise in {
        "clean": {},
        "random 5%": {"flip_rate": 0.05},
        "boundary 2 m": {"boundary_distance": 2.0},
    }.items():
        generator = torch.Generator().manual_seed(0)
        ok = []
        for b in batches:
            labels = corrupt_labels(
                b["frustum_label"], b["points"], b["G_gt"], b["K"], SIZE, generator=generator, **noise
            )
            ok.append(success(solver(b["points"], labels, b["K"], SIZE), b["G_gt"]))
        rates[name] = torch.cat(ok).float().mean().item()
    assert rates["clean"] == 1.0 and rates["random 5%"] >= 0.9 and rates["boundary 2 m"] >= 0.9, rates


# A camera with skew and an off-centre principal point: the metric residuals'
# side planes then differ left from right and top from bottom.
SKEW_K = torch.tensor([[300.0, 40.0, 200.0], [0.0, 280.0, 70.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _plane_distance(X: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
    return (X @ normal).abs() / normal.norm()


def _camera_point(u: float, v: float, z: float) -> torch.Tensor:
    """The camera-frame point at depth z that SKEW_K projects to pixel (u, v)."""
    return z * torch.linalg.solve(SKEW_K, torch.tensor([u, v, 1.0], dtype=torch.float64))


def test_metric_residuals_are_the_distances_to_the_frustum_side_planes_with_skew():
    H, W = SIZE
    k0, k1, k2 = SKEW_K
    planes = {"left": k0, "right": k0 - W * k2, "top": k1, "bottom": k1 - H * k2}
    # labelled inside but projecting outside one border: the distance to that border's plane
    outside = {"left": (-30.0, 80.0), "right": (W + 40.0, 80.0), "top": (250.0, -20.0), "bottom": (250.0, H + 25.0)}
    X = torch.stack([_camera_point(u, v, 7.0) for u, v in outside.values()])
    (r1, _), (r0, _) = frustum_residuals(X, SKEW_K, SIZE, alpha=10.0, z_min=0.1, metres=True)
    expected = torch.stack([_plane_distance(x, planes[side]) for x, side in zip(X, outside)])
    assert torch.allclose(r1, expected, rtol=1e-6), (r1, expected)
    assert r0.tolist() == [0.0, 0.0, 0.0, 0.0]
    # labelled outside but seen: the distance to the nearer plane of each axis, summed;
    # u = 200 and 300 lie either side of the middle (W / 2 = 256), u = 256 on it
    seen = {
        (200.0, 30.0): ("left", "top"),
        (300.0, 130.0): ("right", "bottom"),
        (W / 2, H / 2): ("right", "bottom"),
        (150.0, 65.0): ("left", "top"),
    }
    X = torch.stack([_camera_point(u, v, 5.0) for u, v in seen])
    (_, _), (r0, _) = frustum_residuals(X, SKEW_K, SIZE, alpha=10.0, z_min=0.1, outside="sum", metres=True)
    expected = torch.stack(
        [_plane_distance(x, planes[a]) + _plane_distance(x, planes[b]) for x, (a, b) in zip(X, seen.values())]
    )
    assert torch.allclose(r0, expected, rtol=1e-6), (r0, expected)


def test_pixel_residuals_use_the_skewed_projection_and_the_depth_limit():
    H, W = SIZE
    X = torch.stack([_camera_point(W + 40.0, 80.0, 6.0), _camera_point(-25.0, H + 10.0, 3.0)])
    (r1, c1), _ = frustum_residuals(X, SKEW_K, SIZE, alpha=10.0, z_min=0.1)
    assert c1 is None  # no gradient unless asked for
    assert r1.tolist() == pytest.approx([40.0, 35.0])
    # a point exactly at z_min counts as behind the camera: only the depth term (0 there)
    at_limit = torch.tensor([[50.0, 0.0, 0.1]], dtype=torch.float64)
    (r1, _), (r0, _) = frustum_residuals(at_limit, SKEW_K, SIZE, alpha=10.0, z_min=0.1)
    assert r1.tolist() == [0.0] and r0.tolist() == [0.0]


def test_pose_jacobian_columns_match_finite_differences_of_the_left_increment():
    from deepi2p.geometry import se3_exp
    from deepi2p.solvers.core import pose_jacobian

    g = torch.Generator().manual_seed(3)
    X = torch.randn(5, 3, generator=g, dtype=torch.float64) * 4
    c = torch.randn(5, 3, generator=g, dtype=torch.float64)
    J = pose_jacobian(X, c, (0, 1, 2, 3, 4, 5))
    eps = 1e-6
    for k in range(6):
        xi = torch.zeros(6, dtype=torch.float64)
        xi[k] = eps
        moved = transform_points(se3_exp(xi[None])[0], X)
        # residuals linear in X with gradient c: r(X') - r(X) = c . (X' - X)
        numeric = ((moved - X) * c).sum(-1) / eps
        assert torch.allclose(J[:, k], numeric, atol=1e-5), k
    assert torch.equal(pose_jacobian(X, c, (4, 0, 2)), J[:, [4, 0, 2]])


def test_cell_bounds_follow_the_cell_size():
    u0, u1, v0, v1 = cell_bounds(torch.tensor([[33]]), SIZE, 16)  # 512 / 16 = 32 columns: row 1, column 1
    assert [u0.item(), u1.item(), v0.item(), v1.item()] == [16.0, 32.0, 16.0, 32.0]


def test_frustum_problem_defaults_to_the_papers_sum_and_reports_in_float64():
    # one point labelled outside, seen at the image centre: the paper's sum of
    # both axes' border distances, not the nearer one; the cost is Ceres' 0.5 sum rho
    H, W = SIZE
    K = torch.tensor([[[100.0, 0.0, W / 2], [0.0, 100.0, H / 2], [0.0, 0.0, 1.0]]])
    points = torch.tensor([[[0.0, 0.0, 5.0], [50.0, 0.0, 5.0]]])
    inside = torch.tensor([[False, True]])
    problem = FrustumProblem(points, inside, K, SIZE, 10.0, 0.1, 1.0)
    r, _ = problem.residual(problem._camera_points(torch.eye(4)[None, None]))
    assert r[0, 0, 0].item() == pytest.approx(W / 2 + H / 2)
    (_, _), (r0, _) = frustum_residuals(points[0], K[0], SIZE, 10.0, 0.1)
    assert r0[0].item() == pytest.approx(W / 2 + H / 2)
    G = torch.eye(4, dtype=torch.float64)[None, None]
    cost = problem.cost(G)
    expected = 0.5 * cauchy(r * r, 1.0)[0].sum(-1)
    assert cost.dtype == torch.float64 and torch.allclose(cost, expected.double())
    energy, JtJ, JtR = problem.normal_equations(G, (0, 2, 4))
    assert torch.allclose(energy, cost) and JtJ.dtype == JtR.dtype == energy.dtype == torch.float64
    count = problem.agreement(G)
    assert count.dtype == torch.float64 and count.item() == 0.0  # both labels contradicted at the identity


def test_residual_gradients_match_finite_differences_with_skew():
    H, W = SIZE
    # inside-labelled points outside each border, outside-labelled points seen in the image
    X = torch.stack(
        [
            _camera_point(u, v, z)
            for u, v, z in (
                (-30.0, 80.0, 7.0),
                (W + 40.0, 60.0, 4.0),
                (250.0, -20.0, 6.0),
                (220.0, H + 25.0, 5.0),
                (200.0, 30.0, 5.0),
                (330.0, 120.0, 3.0),
            )
        ]
    )
    for outside in ("sum", "min"):
        for metres in (False, True):
            (r1, c1), (r0, c0) = frustum_residuals(X, SKEW_K, SIZE, 10.0, 0.1, outside, metres=metres, grad=True)
            eps = 1e-6
            for k in range(3):
                step = torch.zeros(3, dtype=torch.float64)
                step[k] = eps
                (p1, _), (p0, _) = frustum_residuals(X + step, SKEW_K, SIZE, 10.0, 0.1, outside, metres=metres)
                assert torch.allclose((p1 - r1) / eps, c1[:, k], rtol=1e-4, atol=1e-4), (outside, metres, k)
                assert torch.allclose((p0 - r0) / eps, c0[:, k], rtol=1e-4, atol=1e-4), (outside, metres, k)
