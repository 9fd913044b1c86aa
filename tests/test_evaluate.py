"""Evaluation: evaluate runs the module's own test loop; its per-pair rows and summary recompute from the poses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from lightning.pytorch import Trainer

from deepi2p.solvers import SolverResult
from tests.models.helpers import tiny_model


def test_evaluate_runs_the_modules_own_test_loop(tiny_world):
    # `deepi2p evaluate` and the test hook are one loop: evaluate's summary is
    # what Trainer.test logs for the same model and labels, and its rows hold
    # every pair of every solver once.
    from deepi2p.datasets import Augmentation, Preprocessing, SyntheticDataModule
    from deepi2p.evaluate import evaluate
    from deepi2p.solvers import GridPnPSolver, InverseProjectionSolver, OracleLabels, SolverSchedule

    data = SyntheticDataModule(
        str(tiny_world),
        num_sequences=3,
        val_sequences=["01"],
        test_sequences=["02"],
        pairing="same_frame",
        preprocessing=Preprocessing(
            num_points=1024, num_nodes1=32, num_nodes2=16, image_size=(32, 64), image_scale=0.125
        ),
        augmentation=Augmentation(rotation_range=(0.0, 0.3, 0.0), translation_range=(1.0, 0.0, 1.0)),
        batch_size=4,
        num_workers=0,
    )
    schedule = SolverSchedule(grid_size=5, subsample=512, coarse_iterations=5, refine_top=2, iterations=5)
    model = tiny_model(solvers=[InverseProjectionSolver(num_inits=4, schedule=schedule), GridPnPSolver()])
    labels = OracleLabels(flip_rate=0.05)
    summary, rows, first = evaluate(model, data, "test", labels=labels)
    model.label_source = labels
    quiet = dict(
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    logged = Trainer(**quiet).test(model, datamodule=data, verbose=False)[0]
    pairs = len(data.test_dataloader().dataset)
    assert set(summary["solvers"]) == {solver.name for solver in model.solvers}
    for name, entry in summary["solvers"].items():
        assert entry["n"] == pairs
        for key, logged_key in (("success_rate", "success"), ("rte_mean", "rte"), ("rre_mean", "rre")):
            assert entry[key] == pytest.approx(float(logged[f"test/{name}/{logged_key}"]), rel=1e-5), (name, key)
    assert len(rows) == pairs * len(model.solvers)
    # each pair's errors recomputed here from its two poses, apart from deepi2p.geometry:
    # the rows and the summary agree with them (a wrong error formula fails here)
    for name, entry in summary["solvers"].items():
        mine = [row for row in rows if row["solver"] == name]
        own = np.array([_errors_from_poses(row) for row in mine])  # rte, rre, rre_geodesic
        assert own[:, 0].max() > 0.01 and own[:, 1].max() > 0.1, "nothing to tell a formula by"
        assert np.allclose([[row["rte"], row["rre"], row["rre_geodesic"]] for row in mine], own, rtol=1e-6, atol=1e-6)
        success = (own[:, 0] < 2.0) & (own[:, 1] < 5.0) & np.array([row["solver_success"] for row in mine])
        assert [row["success"] for row in mine] == success.tolist()
        assert entry["success_rate"] == pytest.approx(success.mean())
        assert entry["failure_rate"] == pytest.approx(sum(not row["solver_success"] for row in mine) / pairs)
        for column, key in enumerate(("rte", "rre", "rre_geodesic")):
            assert entry[f"{key}_mean"] == pytest.approx(own[:, column].mean(), rel=1e-6)
            assert entry[f"{key}_median"] == pytest.approx(np.sort(own[:, column])[(pairs - 1) // 2], rel=1e-6)
        assert entry["rte_std"] == pytest.approx(own[:, 0].std(), rel=1e-6)
    assert 0.9 < summary["frustum_accuracy"] < 1.0  # the oracle's labels after 5% flips
    assert first["frustum"].shape == first["batch"]["frustum_label"].shape


def test_the_per_pair_rows_and_the_summary_recompute_from_the_pairs_poses():
    # poses drawn here (scipy), solved by a stand-in model: the rows and the
    # summary must be what the published definitions give for them
    from scipy.spatial.transform import Rotation

    from deepi2p.models import Schedule
    from deepi2p.models.registration_module import RegistrationModule

    rng = np.random.default_rng(0)

    def poses(n: int, degrees: float, metres: float) -> torch.Tensor:
        G = np.tile(np.eye(4), (n, 1, 1))
        G[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, np.radians(degrees), (n, 3))).as_matrix()
        G[:, :3, 3] = rng.normal(0, metres, (n, 3))
        return torch.from_numpy(G)

    truth = poses(12, 60.0, 5.0)
    truth[11] = poses(1, 0.5, 0.3)[0]  # a failure whose identity lies within 2 m / 5 deg is still no success
    predicted = truth @ poses(12, 1.5, 0.8)  # some within 2 m / 5 deg, some not
    solved = torch.tensor([True] * 10 + [False] * 2)

    class Solved(RegistrationModule):
        def solve(self, batch, out, batch_idx, labels=None):
            return {}, {"s": SolverResult(predicted.float(), torch.zeros(12), solved)}, {"s": 0.0}

    model = Solved(["s"], Schedule())
    model.record_solve("test", {"G_gt": truth.float()}, None, 0)
    model._log_registration("test")
    rows = model.records["test"].rows(model.registration_errors["test"])
    own = np.array([_errors_from_poses(row) for row in rows])
    assert [row[f"G_gt_{i}{j}"] for row in rows for i in range(4) for j in range(4)] == pytest.approx(
        truth.float().flatten().tolist()
    )
    # a failed solve is scored at the identity: the truth's own offset
    assert own[10:, 0] == pytest.approx(truth[10:, :3, 3].norm(dim=-1).numpy(), rel=1e-6)
    assert np.allclose([[row["rte"], row["rre"], row["rre_geodesic"]] for row in rows], own, rtol=1e-5, atol=1e-4)
    success = (own[:, 0] < 2.0) & (own[:, 1] < 5.0) & solved.numpy()
    assert 0 < success.sum() < 10 and own[11, 0] < 2.0 and own[11, 1] < 5.0
    assert [row["success"] for row in rows] == success.tolist()
    summary = model.registration_results["test"]["s"]
    assert summary["success_rate"] == pytest.approx(success.mean()) and summary["failure_rate"] == pytest.approx(2 / 12)
    for column, key in enumerate(("rte", "rre", "rre_geodesic")):
        assert summary[f"{key}_mean"] == pytest.approx(own[:, column].mean(), rel=1e-5)
        assert summary[f"{key}_std"] == pytest.approx(own[:, column].std(), rel=1e-4)
        assert summary[f"{key}_median"] == pytest.approx(np.sort(own[:, column])[5], rel=1e-5)


def _errors_from_poses(row: dict) -> tuple[float, float, float]:
    """RTE, RRE (Euler-sum 'xzy') and the geodesic RRE of a per-pair row's
    ``G_pred_ij`` / ``G_gt_ij``, by the published definitions, in numpy."""
    from scipy.spatial.transform import Rotation

    pred, truth = (np.array([[row[f"{p}_{i}{j}"] for j in range(4)] for i in range(4)]) for p in ("G_pred", "G_gt"))
    # inv(G_pred) @ G_gt, with the rigid inverse written out
    rotation = pred[:3, :3].T @ truth[:3, :3]
    translation = pred[:3, :3].T @ (truth[:3, 3] - pred[:3, 3])
    euler = Rotation.from_matrix(rotation).as_euler("xzy", degrees=True)
    geodesic = math.degrees(math.acos(np.clip((np.trace(rotation) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(translation)), float(np.abs(euler).sum()), geodesic
