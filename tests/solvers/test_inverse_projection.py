"""InverseProjectionSolver with the paper's cost: poses, starts, local search, traces, determinism, bad input."""

import math
from dataclasses import asdict

import pytest
import torch

from deepi2p.geometry import frustum_labels, pose_from_centre, registration_errors, yaw_translation_pose
from deepi2p.solvers import (
    PAPER_COST,
    ROBUST_OPTIONS,
    FrustumCost,
    GridPnPSolver,
    InverseProjectionSolver,
    PoseSolver,
    SolverSchedule,
    flip_random,
)
from deepi2p.upgrade import as_instance
from tests.solvers.helpers import SIZE, kitti_batch, paper_solver, success, synthetic_scene

# The 2 cores are shared: one thread avoids OpenMP spin-waits under load.
torch.set_num_threads(1)


@pytest.mark.parametrize("dof", ["2d", "4dof", "3d"])
def test_inverse_projection_recovers_synthetic_pose(dof):
    points, G_gt, K, labels = synthetic_scene(2)
    result = paper_solver(dof=dof)(points, labels, K, SIZE)
    errors = registration_errors(result.pose, G_gt)
    assert result.success.all()
    assert result.pose.shape == (2, 4, 4) and result.cost.shape == (2,)
    assert (errors["rte"] < 0.5).all() and (errors["rre"] < 2.0).all(), errors


def test_inverse_projection_2d_keeps_the_2d_family():
    points, G_gt, K, labels = synthetic_scene(2)
    pose = paper_solver(dof="2d")(points, labels, K, SIZE).pose
    assert torch.allclose(pose[:, 1, 3], torch.zeros(2), atol=1e-5)
    assert torch.allclose(pose[:, 1, :3], torch.tensor([0.0, 1.0, 0.0]).expand(2, 3), atol=1e-5)


def test_inverse_projection_on_real_kitti(kitti_sample):
    batch = kitti_batch(kitti_sample, 2)
    args = (batch["points"], batch["frustum_label"], batch["K"], SIZE)
    for dof in ("2d", "3d"):
        result = paper_solver(dof=dof)(*args)
        assert success(result, batch["G_gt"]).all(), dof
        assert registration_errors(result.pose, batch["G_gt"])["rte"].median() < 0.3


def test_probabilities_are_thresholded_at_one_half():
    points, G_gt, K, labels = synthetic_scene(2, seed=1)
    probability = torch.where(labels, 0.8, 0.3)
    solver = paper_solver(num_inits=10, schedule=SolverSchedule(coarse_iterations=10, iterations=10))
    result = solver(points, probability, K, SIZE)
    assert torch.equal(result.pose, solver(points, labels, K, SIZE).pose) and success(result, G_gt).all()


def test_init_pose_is_used_as_a_start():
    points, G_gt, K, labels = synthetic_scene(2, seed=2)
    # One random start and no grid rarely finds the basin; the given pose does.
    solver = paper_solver(num_inits=1, schedule=SolverSchedule(grid_size=0, refine_top=1))
    near_truth = yaw_translation_pose(torch.full((2,), 0.05), torch.zeros(2, 3)) @ G_gt
    assert success(solver(points, labels, K, SIZE, init_pose=near_truth), G_gt).all()


def test_a_local_solver_searches_only_near_the_identity():
    full = paper_solver()
    local = full.local(2.0)
    # the coarse grid's 1 m spacing and the starts' density per metre kept
    assert (local.translation_range, local.schedule.grid_size, local.num_inits) == ((2.0, 0.0, 2.0), 5, 12)
    assert (full.translation_range, full.schedule.grid_size, full.num_inits) == ((10.0, 0.0, 10.0), 21, 60)
    assert local.schedule.iterations == full.schedule.iterations  # the rest of the schedule kept
    assert local.name == full.name
    assert full.local(10.0) is full and full.local(0.5).schedule.grid_size == 3 and full.local(0.5).num_inits == 5
    pnp = GridPnPSolver()
    assert pnp.local(2.0) is pnp  # nothing to narrow
    with pytest.raises(ValueError, match="radius"):
        full.local(0.0)
    # the same street seen from a camera 1.4 m and one 8.5 m from the cloud's origin
    points, G_gt, K, _ = synthetic_scene(1, seed=3)
    cloud = points @ G_gt[:, :3, :3].transpose(1, 2) + G_gt[:, None, :3, 3]  # camera frame
    G = pose_from_centre(torch.tensor([0.1, -0.2]), torch.tensor([[1.0, -1.0], [6.0, 6.0]]))
    moved = (cloud.expand(2, -1, -1) - G[:, None, :3, 3]) @ G[:, :3, :3]  # inv(G) applied: G maps them back
    labels = frustum_labels(moved, G, K.expand(2, 3, 3), SIZE)
    near, far = success(local(moved, labels, K.expand(2, 3, 3), SIZE), G).tolist()
    assert near and not far  # the far camera lies beyond 2 m + the 2 m margin of the start range
    assert success(full(moved, labels, K.expand(2, 3, 3), SIZE), G).all()


def test_trace_keeps_every_iteration_and_matches_the_batch_solve():
    points, G_gt, K, labels = synthetic_scene(1, n=2048, seed=5)
    noisy = flip_random(labels, 0.03, torch.Generator().manual_seed(0))
    solver = paper_solver(dof="3d", num_inits=12, schedule=SolverSchedule(coarse_iterations=8, iterations=6))
    batch = solver(points, noisy, K, SIZE)
    trace = solver.trace(points[0], noisy[0], K[0], SIZE)
    # the same solve: the traced result is the batch-of-one result
    assert torch.equal(trace.result.pose, batch.pose[0]) and torch.equal(trace.result.cost, batch.cost[0])
    assert [stage.cost.shape[1] for stage in trace.stages] == [12, 5, 5]
    for stage, iterations in zip(trace.stages, (8, 6, 6)):
        assert stage.poses.shape == (*stage.cost.shape, 4, 4)
        assert 2 <= stage.cost.shape[0] <= 1 + iterations
        # LM only keeps steps that lower the cost
        assert (stage.cost[1:] <= stage.cost[:-1]).all()
    last = trace.stages[-1]
    assert torch.allclose(last.poses[-1, last.chosen].to(batch.pose.dtype), batch.pose[0])
    assert math.isclose(float(last.cost[-1, last.chosen]), float(batch.cost[0]), rel_tol=1e-6)
    # each stage starts where the previous one's chosen init ended (the refined
    # inits are the best of the subsample stage, in 2D, and the 2D result seeds 3D)
    first, second = trace.stages[0], trace.stages[1]
    assert torch.allclose(second.poses[0, second.chosen], first.poses[-1, first.chosen])
    assert torch.allclose(last.poses[0, last.chosen], second.poses[-1, second.chosen])
    # and the solve moved the chosen init towards the truth
    start = registration_errors(first.poses[0, first.chosen][None].float(), G_gt)["rte"]
    end = registration_errors(trace.result.pose[None], G_gt)["rte"]
    assert end < start and end < 1.0


def test_solver_is_deterministic_given_its_seed():
    points, _, K, labels = synthetic_scene(1, n=2048, seed=3)
    noisy = flip_random(labels, 0.05, torch.Generator().manual_seed(0))
    solver = dict(seed=7, num_inits=10, schedule=SolverSchedule(coarse_iterations=10, iterations=10))
    first = paper_solver(**solver)(points, noisy, K, SIZE)
    second = paper_solver(**solver)(points, noisy, K, SIZE)
    assert torch.equal(first.pose, second.pose) and torch.equal(first.cost, second.cost)


@pytest.mark.parametrize("options", [PAPER_COST, ROBUST_OPTIONS], ids=["paper", "robust"])
def test_an_items_pose_does_not_depend_on_its_batch(options):
    # every item is solved as it would be alone, whatever else shares its batch
    points, _, K, labels = synthetic_scene(3, n=2048, seed=4)
    noisy = flip_random(labels, 0.05, torch.Generator().manual_seed(1))
    # few random starts and no grid: the result depends on the draws
    schedule = SolverSchedule(grid_size=0, refine_top=2, coarse_iterations=10, iterations=10)
    solver = InverseProjectionSolver(num_inits=4, schedule=schedule, **options)
    batch = solver(points, noisy, K, SIZE)
    reordered = solver(points.flip(0), noisy.flip(0), K, SIZE)
    for b in range(3):
        alone = solver(points[b : b + 1], noisy[b : b + 1], K[:1], SIZE)
        assert torch.allclose(batch.pose[b], alone.pose[0], atol=1e-5)
        assert torch.allclose(reordered.pose[2 - b], alone.pose[0], atol=1e-5)
        assert math.isclose(float(batch.cost[b]), float(alone.cost[0]), rel_tol=1e-5, abs_tol=1e-6)
    # and the three items do not all land on one pose (the draws are shared, not the results)
    assert not torch.allclose(batch.pose[0], batch.pose[1], atol=1e-3)


def test_the_settings_are_recorded_as_mappings_and_rebuilt():
    solver = paper_solver(
        grid_cells=True, schedule=SolverSchedule(iterations=7), frustum_cost=FrustumCost(loss_scale=2.0)
    )
    init_args = solver.config["init_args"]
    # plain values, as a checkpoint keeps them and `deepi2p register` parses them
    assert init_args["schedule"] == asdict(SolverSchedule(iterations=7))
    assert init_args["frustum_cost"] == asdict(FrustumCost(loss_scale=2.0)) and init_args["grid_cells"] is True
    rebuilt = as_instance(solver.config, PoseSolver)
    assert (rebuilt.schedule, rebuilt.frustum_cost) == (SolverSchedule(iterations=7), FrustumCost(loss_scale=2.0))
    assert rebuilt.config == solver.config
    for option in ("boundary_top", "boundary_iterations", "boundary_weight"):
        with pytest.raises(ValueError, match=option):
            SolverSchedule(**{option: -1})


def test_degenerate_inputs_are_flagged_failures():
    points, G_gt, K, labels = synthetic_scene(5, n=2048, seed=4)
    labels = labels.clone()
    labels[0] = False  # no point inside
    labels[1] = True  # every point inside
    points = points.clone()
    points[2, 7] = float("nan")
    result = paper_solver()(points, labels, K, SIZE)
    assert result.success.tolist() == [False, False, False, True, True]
    assert torch.isfinite(result.pose).all()
    assert torch.equal(result.pose[:3], torch.eye(4).expand(3, 4, 4))
    assert torch.isinf(result.cost[:3]).all() and torch.isfinite(result.cost[3:]).all()
    assert success(result, G_gt)[3:].all()

    few = paper_solver()(points[3:, :9], labels[3:, :9], K[3:], SIZE)
    assert not few.success.any() and torch.isfinite(few.pose).all()


@pytest.mark.slow
def test_oracle_success_on_the_whole_real_sample(kitti_sample):
    # 8 frames x 2 perturbations; the targets: 2d >= 98%, 3d >= 95%.
    batches = [kitti_batch(kitti_sample, 8, seed=seed) for seed in (10, 11)]
    for dof, target in (("2d", 0.98), ("3d", 0.95)):
        solver = paper_solver(dof=dof)
        ok = torch.cat([success(solver(b["points"], b["frustum_label"], b["K"], SIZE), b["G_gt"]) for b in batches])
        assert ok.double().mean() >= target, (dof, ok)
