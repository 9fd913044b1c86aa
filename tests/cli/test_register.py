"""`deepi2p register` on one image: the pose and figure, earlier output kept, the checkpoint's solver and settings."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from deepi2p.cli import main
from deepi2p.solvers import GridPnPSolver, InverseProjectionSolver
from tests.cli.helpers import register_args, save_tiny_checkpoint


def test_register_writes_pose_json_and_png(kitti_sample, tiny_checkpoint, tmp_path, capsys):
    assert main(register_args(kitti_sample, tiny_checkpoint, tmp_path)) == 0
    report = json.loads((tmp_path / "reg" / "registration.json").read_text())
    pose = np.array(report["pose"])
    assert pose.shape == (4, 4) and np.allclose(pose[3], [0, 0, 0, 1]) and np.isfinite(pose).all()
    assert np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-4)
    assert (tmp_path / "reg" / "registration.png").stat().st_size > 1000
    assert "pose (point-cloud frame -> camera frame)" in capsys.readouterr().out
    assert report["reclassify"] == 0  # register's default: one solve
    # --reclassify: the cloud moved into the estimated camera frame, classified and solved again
    again = register_args(
        kitti_sample, tiny_checkpoint, tmp_path, **{"--output": tmp_path / "again", "--reclassify": 1}
    )
    assert main(again) == 0
    second = json.loads((tmp_path / "again" / "registration.json").read_text())
    assert (
        second["reclassify"] == 1 and second["reclassify_radius"] == 2.0
    )  # (what the passes do: tests/solvers/test_reclassify.py)
    for radius, recorded in (("0.5", 0.5), ("full", None)):  # the default 2 m radius, overridden
        other = {"--output": tmp_path / f"radius_{radius}", "--reclassify": 1, "--reclassify_radius": radius}
        assert main(register_args(kitti_sample, tiny_checkpoint, tmp_path, **other)) == 0
        assert (
            json.loads((tmp_path / f"radius_{radius}" / "registration.json").read_text())["reclassify_radius"]
            == recorded
        )
    with pytest.raises(SystemExit):  # a radius must be > 0 m
        main(register_args(kitti_sample, tiny_checkpoint, tmp_path, **{"--reclassify": 1, "--reclassify_radius": "0"}))


def test_register_keeps_an_earlier_registration(kitti_sample, tiny_checkpoint, tmp_path, capsys):
    assert main(register_args(kitti_sample, tiny_checkpoint, tmp_path)) == 0
    first = tmp_path / "reg" / "registration.json"
    first.write_text("earlier")
    # another image into the same (default-like) folder: refused, the earlier one untouched
    other = kitti_sample / "sequences" / "00" / "image_2" / "000001.png"
    capsys.readouterr()
    assert main(register_args(kitti_sample, tiny_checkpoint, tmp_path, **{"--image": other})) == 2
    err = capsys.readouterr().err
    assert "registration.json exists" in err and "--overwrite true" in err and "pose (" not in err
    assert first.read_text() == "earlier"
    assert (
        main(register_args(kitti_sample, tiny_checkpoint, tmp_path, **{"--image": other, "--overwrite": "true"})) == 0
    )
    assert json.loads(first.read_text())["image"] == str(other)


def test_register_defaults_to_the_solver_the_checkpoint_validated_best(kitti_sample, tmp_path, capsys):
    cells = InverseProjectionSolver(dof="2d", num_inits=4, grid_cells=True, outside_residual="min")
    solvers = (InverseProjectionSolver(dof="2d", num_inits=4), cells, GridPnPSolver(iterations=50))
    metrics = {
        "val/InverseProjection2D/success": 0.25,
        "val/InverseProjectionCells2D/success": 0.5,
        "val/GridPnPSolver/success": 0.125,
    }
    ckpt = save_tiny_checkpoint(tmp_path / "validated.ckpt", solvers, metrics)
    saved = torch.load(ckpt, weights_only=False)["deepi2p_solvers"]
    assert [e["name"] for e in saved] == ["InverseProjection2D", "InverseProjectionCells2D", "GridPnPSolver"]
    assert [e["val_success"] for e in saved] == [0.25, 0.5, 0.125]
    assert saved[1]["config"]["init_args"]["grid_cells"] is True and saved[1]["config"]["init_args"]["num_inits"] == 4

    args = register_args(kitti_sample, ckpt, tmp_path)
    del args[args.index("--solver.init_args.num_inits") : args.index("--solver.init_args.num_inits") + 2]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "solver: InverseProjectionCells2D (the checkpoint's best validated solver, val success 50.0%" in out
    report = json.loads((tmp_path / "reg" / "registration.json").read_text())
    assert report["solver"] == "InverseProjectionCells2D"
    # an option changes the checkpoint's solver; it stays that solver
    assert main([*args, "--overwrite", "true", "--solver.init_args.outside_residual", "sum"]) == 0
    assert "solver: InverseProjectionCells2D (the checkpoint's best validated solver" in capsys.readouterr().out
    # another class replaces it
    assert main([*args, "--overwrite", "true", "--solver", "GridPnPSolver"]) == 0
    assert "solver: GridPnPSolver (given; given: --solver)" in capsys.readouterr().out
    assert json.loads((tmp_path / "reg" / "registration.json").read_text())["solver"] == "GridPnPSolver"


def test_register_solver_named_on_the_command_line_gets_its_own_defaults(tiny_checkpoint):
    from deepi2p.cli.register import parse_arguments

    base = ["--calib", "c.txt", "--ckpt", str(tiny_checkpoint)]
    # not the default inverse projection's 20 iterations / 10 points (jsonargparse carries shared options over)
    _, cfg, _, source = parse_arguments([*base, "--solver", "GridPnPSolver"])
    assert cfg.solver.class_path.endswith("GridPnPSolver") and source is None
    assert (cfg.solver.init_args.iterations, cfg.solver.init_args.min_points) == (500, 6)
    _, cfg, _, _ = parse_arguments(
        [*base, "--solver", '{"class_path": "GridPnPSolver", "init_args": {"iterations": 100}}']
    )
    assert (cfg.solver.init_args.iterations, cfg.solver.init_args.min_points) == (100, 6)
    # no class given: the checkpoint's (this one names none: the configs' robust solver), options on top
    _, cfg, checkpoint, source = parse_arguments([*base, "--solver.init_args.num_inits", "4"])
    assert cfg.solver.init_args.num_inits == 4 and cfg.solver.init_args.selection == "consensus"
    assert checkpoint is not None and "names no validated solver" in source


@pytest.mark.parametrize("device", ["gpu", "cuda:99"])
def test_register_names_a_device_it_cannot_use(kitti_sample, tiny_checkpoint, tmp_path, capsys, device):
    # checked before the model runs: one line, no traceback, nothing written
    assert main(register_args(kitti_sample, tiny_checkpoint, tmp_path, **{"--device": device})) == 2
    err = capsys.readouterr().err
    assert f"--device {device}:" in err and "Traceback" not in err
    assert not (tmp_path / "reg").exists()


def test_register_preprocesses_as_in_training(kitti_sample, tiny_checkpoint, tmp_path, capsys):
    # the checkpoint's saved DataModule settings are the defaults; a flag overrides one
    checkpoint = torch.load(tiny_checkpoint, map_location="cpu", weights_only=False)
    checkpoint["datamodule_hyper_parameters"] = {
        "_class_path": "deepi2p.datasets.SyntheticDataModule",
        "preprocessing": {
            "num_points": 1536,
            "image_size": [64, 256],
            "crop_top": 40,
            "image_scale": 0.25,
            "max_range": 60.0,
            "num_nodes1": 32,
            "num_nodes2": 16,
        },
    }
    ckpt = tmp_path / "trained.ckpt"
    torch.save(checkpoint, ckpt)
    args = register_args(kitti_sample, ckpt, tmp_path)
    for flag in ("--crop_top", "--image_scale", "--num_points"):
        del args[args.index(flag) : args.index(flag) + 2]
    assert main(args + ["--max_range", "70"]) == 0
    out = capsys.readouterr().out
    assert "the checkpoint's SyntheticDataModule settings; given: max_range" in out
    used = json.loads((tmp_path / "reg" / "registration.json").read_text())["preprocessing"]
    assert used == {
        "crop_top": 40,
        "crop_bottom": 0,
        "image_scale": 0.25,
        "num_points": 1536,
        "max_range": 70.0,
        "num_nodes1": 32,
        "num_nodes2": 16,
        "voxel_size": 0.0,
    }


@pytest.mark.parametrize(
    "case",
    ["missing image", "corrupt image", "calib without P2", "bad points", "missing ckpt", "corrupt ckpt", "other ckpt"],
)
def test_register_bad_input(kitti_sample, tiny_checkpoint, tmp_path, capsys, case):
    bad = tmp_path / "bad"
    bad.mkdir()
    override = {}
    if case == "missing image":
        override["--image"] = bad / "nope.png"
    elif case == "corrupt image":
        (bad / "x.png").write_bytes(b"\x89PNG garbage")
        override["--image"] = bad / "x.png"
    elif case == "calib without P2":
        (bad / "calib.txt").write_text("P0: " + " ".join(["1"] * 12) + "\n")
        override["--calib"] = bad / "calib.txt"
    elif case == "bad points":
        (bad / "scan.bin").write_bytes(b"\x00" * 17)
        override["--points"] = bad / "scan.bin"
    elif case == "missing ckpt":
        override["--ckpt"] = bad / "none.ckpt"
    elif case == "corrupt ckpt":
        (bad / "half.ckpt").write_bytes(tiny_checkpoint.read_bytes()[:1000])
        override["--ckpt"] = bad / "half.ckpt"
    else:
        torch.save({"state_dict": {}, "hyper_parameters": {}}, bad / "other.ckpt")
        override["--ckpt"] = bad / "other.ckpt"
    assert main(register_args(kitti_sample, tiny_checkpoint, tmp_path, **override)) == 2
    err = capsys.readouterr().err
    named = next(iter(override.values()))
    assert named.name in err and "Traceback" not in err
