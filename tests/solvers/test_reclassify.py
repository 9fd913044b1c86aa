"""Reclassified: a pass composes where it succeeds, and passes undo a classifier pulled towards the identity."""

from __future__ import annotations

import pytest
import torch

from deepi2p.geometry import frustum_labels, grid_labels, pose_from_centre, transform_points, yaw_translation_pose
from deepi2p.solvers import GridPnPSolver, PoseSolver, Reclassified, SolverResult
from deepi2p.tasks.deepi2p_module import predicted_labels
from tests.models.helpers import make_batch, tiny_model
from tests.solvers.helpers import K_SYNTH, SIZE, synthetic_scene

# The 2 cores are shared: one thread avoids OpenMP spin-waits under load.
torch.set_num_threads(1)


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


def _halfway(G: torch.Tensor) -> torch.Tensor:
    """The 2D pose with half of ``G``'s yaw and half of its camera centre: a
    classifier whose labels are pulled towards the identity (the middle of its
    training perturbations)."""
    yaw = torch.atan2(G[:, 0, 2], G[:, 2, 2])
    centre = -(G[:, :3, :3].transpose(1, 2) @ G[:, :3, 3:])[..., 0]
    return pose_from_centre(yaw / 2, centre[:, [0, 2]] / 2)


def test_reclassify_passes_undo_a_classifier_pulled_towards_the_identity(monkeypatch):
    from deepi2p.geometry import registration_errors
    from deepi2p.solvers import PAPER_COST, InverseProjectionSolver

    image_size = (64, 128)
    batch = make_batch(B=2, N=4096, seed=5, image_size=image_size)
    # a large true pose in the 2D family: yaw 0.5 rad, the camera 3-4 m from the origin
    G_gt = yaw_translation_pose(torch.tensor([0.5, -0.5]), torch.tensor([[3.0, 0.0, -2.0], [-2.0, 0.0, 3.0]]))
    batch["G_gt"] = G_gt
    batch["image"] = torch.rand(2, 3, *image_size)

    def biased_forward(b):
        # labels of the halfway pose of the batch's own G_gt (moved along by each pass)
        inside = frustum_labels(b["points"], _halfway(b["G_gt"]), b["K"], image_size).float()
        logits = torch.stack([1 - inside, inside], 1) * 8 - 4
        return {"frustum_logits": logits, "grid_logits": torch.zeros(len(inside), 2, inside.shape[1])}

    def solve(passes, radius=2.0):
        solver = InverseProjectionSolver(**PAPER_COST)
        model = tiny_model(solvers=[Reclassified(solver, passes, radius) if passes else solver])
        monkeypatch.setattr(model, "forward", biased_forward)
        _, results, _ = model.solve(batch, biased_forward(batch), 0)
        (result,) = results.values()
        assert result.success.all()
        return registration_errors(result.pose, G_gt)

    once = solve(0)
    assert (once["rre"] > 10).all() and (once["rte"] > 1.0).all()  # half of the pose is missing
    thrice = solve(3)  # each pass halves the error: 1/16 of it left
    assert (thrice["rre"] < 3).all() and (thrice["rte"] < 0.5).all(), thrice
    full = solve(3, radius=None)  # the passes' local search finds what the full one does
    assert (full["rte"] - thrice["rte"]).abs().max() < 0.05 and (full["rre"] - thrice["rre"]).abs().max() < 0.2
    # with a label source there is no classifier to ask again: one solve
    model = tiny_model(solvers=[Reclassified(InverseProjectionSolver(**PAPER_COST), 3)])
    model.forward = biased_forward
    (result,) = model.solve(batch, {}, 0, labels=lambda b, i: predicted_labels(biased_forward(b)))[1].values()
    assert torch.allclose(registration_errors(result.pose, G_gt)["rre"], once["rre"])
    # logged under the inner solver's name; its config rebuilds it
    wrapped = Reclassified(InverseProjectionSolver(dof="2d"), 2, None)
    assert wrapped.name == "InverseProjection2D" and wrapped.label_kind == "frustum"
    rebuilt = Reclassified(**wrapped.config["init_args"])
    assert rebuilt.config == wrapped.config and rebuilt.solver.dof == "2d"
    with pytest.raises(ValueError, match="passes"):
        Reclassified(InverseProjectionSolver(), 0)
    with pytest.raises(ValueError, match="radius"):
        Reclassified(InverseProjectionSolver(), 1, 0.0)
