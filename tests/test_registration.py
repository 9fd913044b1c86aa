"""deepi2p.registration's choices from a checkpoint: its solver and its preprocessing."""

from __future__ import annotations


def test_checkpoint_solver_choice():
    from deepi2p.registration import DEFAULT_SOLVER, checkpoint_solver

    def entry(name, success, **init_args):
        config = {"class_path": "deepi2p.solvers.InverseProjectionSolver", "init_args": {"num_inits": 4, **init_args}}
        return {"name": name, "config": config, "val_success": success}

    assert checkpoint_solver({})[0] == DEFAULT_SOLVER
    # a tie goes to the first configured; no success recorded: the first
    tie = {"deepi2p_solvers": [entry("A", 0.5), entry("B", 0.5, grid_cells=True)]}
    assert checkpoint_solver(tie)[0]["init_args"] == {"num_inits": 4}
    unvalidated = {"deepi2p_solvers": [entry("A", None, grid_cells=True), entry("B", None)]}
    config, why = checkpoint_solver(unvalidated)
    assert config["init_args"]["grid_cells"] is True and "no validation success" in why
    # a solver this version cannot build: the configs' default, saying why
    config, why = checkpoint_solver({"deepi2p_solvers": [entry("A", 0.9, no_such_option=1)]})
    assert config == DEFAULT_SOLVER and "cannot be built here" in why and "no_such_option" in why


def test_training_preprocessing_falls_back_to_the_datasets_defaults():
    from deepi2p.registration import training_preprocessing

    kitti, source = training_preprocessing({"state_dict": {}})
    assert "KITTI's defaults" in source
    assert (
        kitti.crop_top,
        kitti.crop_bottom,
        kitti.image_scale,
        kitti.num_points,
        kitti.max_range,
        kitti.num_nodes1,
        kitti.num_nodes2,
        kitti.voxel_size,
    ) == (50, 0, 0.5, 20480, 80.0, 128, 64, 0.0)
    # settings an Oxford checkpoint does not name are Oxford's (no top crop, 160 rows of ego car)
    saved = {"_class_path": "deepi2p.datasets.OxfordDataModule", "preprocessing": {"num_points": 4096}}
    oxford, _ = training_preprocessing({"datamodule_hyper_parameters": saved})
    assert (oxford.crop_top, oxford.crop_bottom, oxford.image_scale, oxford.num_points, oxford.max_range) == (
        0,
        160,
        0.5,
        4096,
        50.0,
    )
    # Oxford's clouds are voxel-gridded in training: register must do the same
    assert oxford.voxel_size == 0.2
    # a checkpoint whose DataModule took each setting as its own argument
    flat, _ = training_preprocessing(
        {"datamodule_hyper_parameters": {"_class_path": "deepi2p.datasets.KittiDataModule", "num_points": 1536}}
    )
    assert flat.num_points == 1536 and flat.crop_top == 50
