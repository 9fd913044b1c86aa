"""deepi2p.upgrade: old checkpoints', run configs' and the shipped weights' settings read into the groups."""

from __future__ import annotations

import pytest
import torch

from deepi2p.models import ClassifierLoss
from deepi2p.solvers import PoseSolver
from deepi2p.tasks import DeepI2P, Schedule


def test_settings_written_before_the_groups_are_read_into_them():
    # a model's lr / loss / MatchNet branch settings became groups; old checkpoints and run configs read into them
    from deepi2p import upgrade
    from deepi2p.files import SHIPPED_WEIGHTS
    from deepi2p.models import Descriptors, Keypoints, Triplets
    from deepi2p.tasks import MatchNet2D3D
    from deepi2p.upgrade import as_instance

    old = {"image_size": [32, 64], "lr": 5e-4, "lr_step_epochs": 3, "frustum_loss": "ce", "grid_weight": 2.0}
    new = upgrade.model_settings(old)
    assert new == {
        "image_size": [32, 64],
        "schedule": {"lr": 5e-4, "step_epochs": 3},
        "loss": {"frustum": "ce", "grid_weight": 2.0},
    }
    assert upgrade.model_settings(new) is new and "lr" in old  # today's settings untouched, the old mapping kept
    matchnet = MatchNet2D3D(
        **upgrade.model_settings({"descriptor_dim": 8, "max_keypoints_2d": 10, "margin": 0.3, "ratio": 0.9})
    )
    assert (matchnet.descriptors, matchnet.keypoints, matchnet.triplets, matchnet.ratio) == (
        Descriptors(dim=8),
        Keypoints(max_2d=10),
        Triplets(margin=0.3),
        0.9,
    )
    config = {"model": {"class_path": "deepi2p.models.DeepI2P", "init_args": {"lr": 0.002, "lr_step_epochs": 4}}}
    assert upgrade.config(config)["model"]["init_args"] == {"schedule": {"lr": 0.002, "step_epochs": 4}}
    # the shipped weights were written before the groups
    assert "lr_step_epochs" in torch.load(SHIPPED_WEIGHTS, map_location="cpu", weights_only=True)["hyper_parameters"]
    shipped = DeepI2P.load_from_checkpoint(SHIPPED_WEIGHTS, map_location="cpu", weights_only=True)
    assert shipped.schedule == Schedule(lr=0.002, step_epochs=4) and shipped.loss == ClassifierLoss()
    # the solvers it records had a grid cell option, now the one GRID_CELL: register still builds its best one
    from deepi2p.build import read_checkpoint
    from deepi2p.registration import checkpoint_solver

    config, why = checkpoint_solver(read_checkpoint(str(SHIPPED_WEIGHTS)))
    assert (
        why.startswith("the checkpoint's best validated solver") and "cell" not in config["init_args"]["frustum_cost"]
    )
    assert shipped.solvers[0].name == "InverseProjectionCells2D"
    with pytest.raises(TypeError, match="cell"):  # another cell size is refused, not ignored
        as_instance(
            upgrade.solver_settings({"class_path": "deepi2p.solvers.GridPnPSolver", "init_args": {"cell": 16}}),
            PoseSolver,
        )
