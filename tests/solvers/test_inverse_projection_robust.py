"""InverseProjectionSolver's label-noise-robust options and grid cells: poses under flipped labels and shifted cells."""

import pytest
import torch
from scipy.spatial.transform import Rotation

from deepi2p.geometry import frustum_labels, grid_labels, make_pose, registration_errors, yaw_translation_pose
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
from tests.solvers.helpers import SIZE, paper_solver, success, synthetic_scene

torch.set_num_threads(1)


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


def test_grid_cells_recover_the_pose_under_flips_and_shifted_cells():
    points, G_gt, K, labels = synthetic_scene(2, seed=14)
    g = torch.Generator().manual_seed(3)
    noisy = flip_random(labels, 0.05, g)
    cells = shift_cells(
        grid_from_frustum(noisy, grid_labels(points, G_gt, K, SIZE), points, G_gt, K, SIZE), SIZE, 0.4, generator=g
    )
    result = paper_solver(grid_cells=True, outside_residual="min", selection="consensus")(points, cells, K, SIZE)
    assert success(result, G_gt).all()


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
    from deepi2p.solvers import corrupt_labels
    from tests.solvers.helpers import kitti_batch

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
