import math
from dataclasses import asdict

import pytest
import torch

from deepi2p.components import as_instance
from deepi2p.datasets import KittiOdometry, Preprocessing
from deepi2p.geometry import (
    frustum_labels,
    grid_labels,
    invert,
    nearest_grid_cells,
    pose_from_centre,
    random_yaw_pose,
    registration_errors,
    registration_success,
    transform_points,
    yaw_translation_pose,
)
from deepi2p.solvers import (
    PAPER_COST,
    ROBUST_OPTIONS,
    FrustumCost,
    GridPnPSolver,
    InverseProjectionSolver,
    PoseSolver,
    Reclassified,
    SolverResult,
    SolverSchedule,
    corrupt_labels,
    flip_far_edges,
    flip_near_boundary,
    flip_random,
    frustum_boundary_distance,
)

# The 2 cores are shared: one thread avoids OpenMP spin-waits under load.
torch.set_num_threads(1)

SIZE = (160, 512)
K_SYNTH = torch.tensor([[360.0, 0.0, 256.0], [0.0, 360.0, 80.0], [0.0, 0.0, 1.0]])


def synthetic_scene(batch: int, n: int = 4096, seed: int = 0):
    """A street-like cloud (ground plus two facades) in the camera frame, moved by
    random yaw + x, z perturbations: ``points (B, N, 3)``, ``G_gt (B, 4, 4)``,
    ``K (B, 3, 3)``, ``labels (B, N)``."""
    g = torch.Generator().manual_seed(seed)
    r = 2 + 40 * torch.rand(batch, n, generator=g)
    angle = 2 * math.pi * torch.rand(batch, n, generator=g)
    x, z = r * torch.sin(angle), r * torch.cos(angle)
    wall = -4 * torch.rand(batch, n, generator=g)
    y = torch.where(torch.rand(batch, n, generator=g) < 0.5, torch.full_like(x, 1.7), wall)
    cloud = torch.stack([x, y, z], -1)
    G_r = random_yaw_pose(batch, generator=g)
    points = cloud @ G_r[:, :3, :3].transpose(1, 2) + G_r[:, None, :3, 3]
    G_gt = invert(G_r)
    K = K_SYNTH.expand(batch, 3, 3)
    return points, G_gt, K, frustum_labels(points, G_gt, K, SIZE)


def kitti_batch(root, count: int, seed: int = 0) -> dict:
    """``count`` test-split ``same_frame`` samples of the shared real sample, stacked."""
    dataset = KittiOdometry(
        root,
        ["00"],
        split="test",
        pairing="same_frame",
        cameras=[2],
        preprocessing=Preprocessing(num_nodes1=0, num_nodes2=0),
        seed=seed,
    )
    samples = [dataset[i] for i in range(count)]
    keys = ("points", "K", "G_gt", "frustum_label", "grid_label")
    return {key: torch.stack([s[key] for s in samples]) for key in keys}


def paper_solver(**options) -> InverseProjectionSolver:
    """The paper's solver (:data:`PAPER_COST`: its cost, lowest cost wins, no dead zone) with ``options``."""
    return InverseProjectionSolver(**{**PAPER_COST, **options})


def success(result, G_gt) -> torch.Tensor:
    errors = registration_errors(result.pose, G_gt)
    return registration_success(errors["rte"], errors["rre"])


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


class ScriptedSolver(PoseSolver):
    """Returns the results it is given, one per call; records the batches and the radii of ``local``."""

    def __init__(self, *results: SolverResult) -> None:
        self.results, self.batches, self.radii = list(results), [], []

    def solve(self, batch, labels, relabel=None) -> SolverResult:
        self.batches.append(batch)
        return self.results.pop(0)

    def local(self, radius: float) -> PoseSolver:
        self.radii.append(radius)
        return self


def test_a_reclassification_pass_composes_where_it_succeeds_and_keeps_the_pose_where_it_fails():
    first_pose = yaw_translation_pose(torch.tensor([0.3, -0.2]), torch.tensor([[1.0, 0.0, 2.0], [-1.0, 0.0, 0.5]]))
    second_pose = yaw_translation_pose(torch.tensor([0.05, 0.1]), torch.tensor([[0.2, 0.0, -0.1], [0.1, 0.0, 0.3]]))
    first = SolverResult(first_pose, torch.tensor([1.0, 2.0]), torch.tensor([True, False]))
    second = SolverResult(second_pose, torch.tensor([5.0, 6.0]), torch.tensor([False, True]))
    inner = ScriptedSolver(first, second)
    solver = Reclassified(inner)
    assert (solver.passes, solver.radius) == (1, 2.0)  # one pass within 2 m: register's and the configs' default
    points = torch.randn(2, 16, 3)
    relabelled = []
    result = solver.solve(
        {"points": points, "K": K_SYNTH.expand(2, 3, 3)}, {}, lambda moved: relabelled.append(moved) or {}
    )
    assert inner.radii == [2.0]  # the pass searches near the first pose, not the whole range
    # the pass saw the cloud moved by the first pose (upright already: a yaw and a ground shift)
    assert torch.allclose(relabelled[0]["points"], transform_points(first_pose, points), atol=1e-5)
    # pair 0: the pass failed, the first pose, cost and success stay; pair 1: composed, the pass's cost
    assert torch.allclose(result.pose[0], first_pose[0], atol=1e-6)
    assert torch.allclose(result.pose[1], second_pose[1] @ first_pose[1], atol=1e-5)
    assert result.cost.tolist() == [1.0, 6.0] and result.success.tolist() == [True, True]
    # a failed first solve and a failed pass: still failed
    inner = ScriptedSolver(
        SolverResult(first_pose, torch.tensor([1.0, 2.0]), torch.tensor([False, False])),
        SolverResult(second_pose, torch.tensor([5.0, 6.0]), torch.tensor([False, False])),
    )
    assert not Reclassified(inner, 1, None).solve({"points": points}, {}, lambda moved: {}).success.any()
    assert inner.radii == []  # radius None: the full search
    for bad, message in (
        ({"passes": 0}, "passes must be >= 1"),
        ({"radius": 0.0}, "radius must be > 0"),
        ({"radius": 0.5}, None),
    ):
        if message is None:
            assert Reclassified(ScriptedSolver(), **bad).radius == 0.5
            continue
        with pytest.raises(ValueError, match=message):
            Reclassified(ScriptedSolver(), **bad)
    with pytest.raises(ValueError, match="wraps a solver, not another Reclassified"):
        Reclassified(Reclassified(ScriptedSolver()))
    # called on labels alone (no classifier to ask again) it is its inner solver, label kind and name included
    points, G_gt, K, _ = synthetic_scene(1, n=1024, seed=24)
    cells = grid_labels(points, G_gt, K, SIZE)
    wrapped = Reclassified(GridPnPSolver())
    assert (wrapped.label_kind, wrapped.name) == ("grid", "GridPnPSolver")
    assert torch.equal(wrapped(points, cells, K, SIZE).pose, GridPnPSolver()(points, cells, K, SIZE).pose)


def test_nearest_grid_cells_match_grid_labels_inside_and_clamp_outside():
    points, G_gt, K, labels = synthetic_scene(1, n=2048, seed=14)
    cells = grid_labels(points, G_gt, K, SIZE)
    nearest = nearest_grid_cells(points, G_gt, K, SIZE)
    assert torch.equal(nearest[labels], cells[labels])
    assert ((nearest >= 0) & (nearest < (SIZE[0] // 32) * (SIZE[1] // 32))).all()


def test_grid_pnp_flags_too_few_points():
    points, G_gt, K, _ = synthetic_scene(2, n=512, seed=5)
    cells = grid_labels(points, G_gt, K, SIZE)
    cells[0] = -1
    cells[1, :] = torch.where(torch.arange(512) < 3, cells[1], torch.full_like(cells[1], -1))
    result = GridPnPSolver()(points, cells, K, SIZE)
    assert not result.success.any()
    assert torch.equal(result.pose, torch.eye(4).expand(2, 4, 4)) and torch.isinf(result.cost).all()


def test_random_flips_hit_the_requested_rate():
    labels = torch.zeros(4, 50000, dtype=torch.bool)
    flipped = flip_random(labels, 0.05, torch.Generator().manual_seed(0))
    assert abs(flipped.float().mean().item() - 0.05) < 0.005
    assert torch.equal(flip_random(labels, 0.0), labels)


def test_boundary_distance_and_flips():
    # One point on the optical axis, one on the left side plane, one far outside.
    points = torch.tensor([[[0.0, 0.0, 10.0], [-256 / 360 * 10, 0.0, 10.0], [50.0, 0.0, 1.0]]])
    G = torch.eye(4)[None]
    distance = frustum_boundary_distance(points, G, K_SYNTH[None], SIZE)
    # Axis point: the nearest sides are the top / bottom planes (80 px of 360 px focal).
    assert distance[0, 0] == pytest.approx(-10 * 80 / math.hypot(360, 80), rel=1e-5)
    assert distance[0, 1] == pytest.approx(0.0, abs=1e-5)
    assert distance[0, 2] > 10
    labels = frustum_labels(points, G, K_SYNTH[None], SIZE)
    always = flip_near_boundary(labels, points, G, K_SYNTH[None], SIZE, distance=1.0, probability=1.0)
    assert always.tolist() == [[True, not labels[0, 1].item(), False]]


def test_boundary_distance_is_the_distance_to_the_side_faces():
    g = torch.Generator().manual_seed(0)
    points = (torch.rand(1, 400, 3, generator=g) - 0.5) * torch.tensor([30.0, 10.0, 30.0])
    distance = frustum_boundary_distance(points, torch.eye(4)[None], K_SYNTH[None], SIZE)[0]
    # Brute force: the faces sampled densely, out to 60 m along the corner rays.
    H, W = SIZE
    corners = torch.tensor([[0.0, 0.0, 1.0], [W, 0.0, 1.0], [W, H, 1.0], [0.0, H, 1.0]]) @ torch.linalg.inv(K_SYNTH).T
    t = torch.linspace(0, 1, 300)
    faces = []
    for j in range(4):
        a, b = corners[j], corners[(j + 1) % 4]
        edge = a[None] * (1 - t[:, None]) + b[None] * t[:, None]  # image-border rays at depth 1
        faces.append((edge[:, None] * torch.linspace(0, 60, 600)[None, :, None]).reshape(-1, 3))
    faces = torch.cat(faces)
    brute = torch.cdist(points[0], faces).amin(1)
    assert torch.allclose(distance.abs(), brute, atol=0.06)
    assert ((distance < 0) == frustum_labels(points, torch.eye(4)[None], K_SYNTH[None], SIZE)[0]).all()
    # behind the camera the nearest point of the frustum is the camera centre
    behind = frustum_boundary_distance(torch.tensor([[[0.3, -0.4, -1.2]]]), torch.eye(4)[None], K_SYNTH[None], SIZE)
    assert behind.item() == pytest.approx(1.3, rel=1e-5)


def test_far_edge_pattern_only_adds_far_inside_labels():
    points, G_gt, K, labels = synthetic_scene(2, seed=6)
    noisy = flip_far_edges(labels, points, G_gt, K, SIZE, probability=1.0, min_depth=20.0)
    added = noisy & ~labels
    assert (noisy | ~labels).all()  # nothing labelled inside was removed
    assert added.any()
    depth = (points @ G_gt[:, :3, :3].transpose(1, 2) + G_gt[:, None, :3, 3])[..., 2]
    assert (depth[added] > 20).all()


def test_corrupt_labels_needs_geometry_for_geometric_noise():
    labels = torch.zeros(1, 10, dtype=torch.bool)
    with pytest.raises(ValueError):
        corrupt_labels(labels, boundary_distance=1.0)
    assert corrupt_labels(labels, flip_rate=1.0).all()


@pytest.mark.slow
def test_oracle_success_on_the_whole_real_sample(kitti_sample):
    # 8 frames x 2 perturbations; the targets: 2d >= 98%, 3d >= 95%.
    batches = [kitti_batch(kitti_sample, 8, seed=seed) for seed in (10, 11)]
    for dof, target in (("2d", 0.98), ("3d", 0.95)):
        solver = paper_solver(dof=dof)
        ok = torch.cat([success(solver(b["points"], b["frustum_label"], b["K"], SIZE), b["G_gt"]) for b in batches])
        assert ok.double().mean() >= target, (dof, ok)
