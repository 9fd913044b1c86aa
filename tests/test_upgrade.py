"""deepi2p.upgrade: old checkpoints' and run configs' settings read into the groups."""

from __future__ import annotations

import copy

import pytest
import torch

from deepi2p.models import ClassifierLoss
from deepi2p.solvers import PoseSolver
from deepi2p.tasks import DeepI2P, Schedule


def old_checkpoint(folder):
    """The shipped weights with their settings as a checkpoint written before the
    settings groups records them: the learning rate, loss and solving settings by
    their old names, and the solver's frustum cost with its grid cell size."""
    from deepi2p.files import SHIPPED_WEIGHTS

    shipped = torch.load(SHIPPED_WEIGHTS, map_location="cpu", weights_only=True)
    groups = ("schedule", "loss", "solving")
    settings = {key: value for key, value in shipped["hyper_parameters"].items() if key not in groups}
    settings |= {"lr": 0.002, "lr_step_epochs": 4, "lr_decay": 0.5, "lr_min": 1e-05, "frustum_loss": "focal"}
    settings |= {"focal_alpha": 0.5, "focal_gamma": 2.0, "solve_every_n_epochs": 1, "max_solve_batches": 4}
    solver = copy.deepcopy(settings["solvers"][0])
    solver["init_args"]["frustum_cost"]["cell"] = 32
    settings["solvers"] = [solver]
    path = folder / "old.ckpt"
    validated = [{"name": "InverseProjectionCells2D", "config": solver, "val_success": 0.34}]
    kept = {key: shipped[key] for key in ("state_dict", "pytorch-lightning_version")}
    torch.save({**kept, "hyper_parameters": settings, "deepi2p_solvers": validated}, path)
    return path


def test_settings_written_before_the_groups_are_read_into_them(tmp_path):
    # a model's lr / loss / MatchNet branch settings became groups; old checkpoints and run configs read into them
    from deepi2p import upgrade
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
    # a checkpoint written before the groups (the shipped weights' network, settings by their old names)
    path = old_checkpoint(tmp_path)
    assert "lr_step_epochs" in torch.load(path, map_location="cpu", weights_only=True)["hyper_parameters"]
    loaded = DeepI2P.load_from_checkpoint(path, map_location="cpu", weights_only=True)
    assert loaded.schedule == Schedule(lr=0.002, step_epochs=4) and loaded.loss == ClassifierLoss()
    assert loaded.solving.every_n_epochs == 1 and loaded.solving.max_batches == 4
    # the solvers it records had a grid cell option, now the one GRID_CELL: register still builds its best one
    from deepi2p.build import read_checkpoint
    from deepi2p.registration import checkpoint_solver

    config, why = checkpoint_solver(read_checkpoint(str(path)))
    assert (
        why.startswith("the checkpoint's best validated solver") and "cell" not in config["init_args"]["frustum_cost"]
    )
    assert loaded.solvers[0].name == "InverseProjectionCells2D"
    with pytest.raises(TypeError, match="cell"):  # another cell size is refused, not ignored
        as_instance(
            upgrade.solver_settings({"class_path": "deepi2p.solvers.GridPnPSolver", "init_args": {"cell": 16}}),
            PoseSolver,
        )
