"""Evaluation: evaluate runs the module's own test loop; its per-pair rows and summary recompute from the poses."""

from __future__ import annotations

import numpy as np
import pytest
from lightning.pytorch import Trainer

from tests.helpers import errors_from_poses
from tests.models.helpers import tiny_model


def test_evaluate_runs_the_modules_own_test_loop(tiny_world):
    # `deepi2p evaluate` and the test hook are one loop: evaluate's summary is
    # what Trainer.test logs for the same model and labels, and its rows hold
    # every pair of every solver once.
    from deepi2p.datasets import Augmentation, Preprocessing, SyntheticDataModule
    from deepi2p.scoring import evaluate
    from deepi2p.solvers import GridPnPSolver, InverseProjectionSolver, OracleLabels, SolverSchedule
    from deepi2p.tasks import Solving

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
    solvers = [InverseProjectionSolver(num_inits=4, schedule=schedule), GridPnPSolver()]
    model = tiny_model(solvers=solvers, solving=Solving(oracle=OracleLabels(flip_rate=0.05)))
    summary, rows, first = evaluate(model, data, "test")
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
        own = np.array([errors_from_poses(row) for row in mine])  # rte, rre, rre_geodesic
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
