"""Issue 8: bad input at every entry point, fuzzed parsers and solvers,
interrupted runs that resume, one process vs two, reproducibility."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from deepi2p.cli import main
from deepi2p.datasets import DatasetError, KittiOdometry, Preprocessing, read_calib, read_poses, read_velodyne
from deepi2p.datasets.files import read_image
from deepi2p.datasets.single import read_points
from deepi2p.solvers import GridPnPSolver, InverseProjectionSolver, SolverSchedule
from tests.conftest import tiny_fit_args

REPO = Path(__file__).resolve().parents[1]
SYNTHETIC = yaml.safe_load((REPO / "configs" / "synthetic.yaml").read_text())


def kitti_config(tmp_path: Path, root: Path, **data) -> Path:
    """configs/synthetic.yaml read through KittiDataModule (no generation on first
    use), small and quick, written to ``tmp_path``."""
    config = yaml.safe_load(yaml.safe_dump(SYNTHETIC))
    config["trainer"].update(
        max_steps=2,
        limit_val_batches=1,
        enable_progress_bar=False,
        logger=False,
        callbacks=[],
        enable_checkpointing=False,
        default_root_dir=str(tmp_path / "runs"),
    )
    init = {k: v for k, v in config["data"]["init_args"].items() if k not in ("num_sequences", "frames")}
    init.update(
        {
            "root": str(root),
            "train_sequences": ["00"],
            "val_sequences": ["01"],
            "test_sequences": ["02"],
            "cameras": [2],
            "preprocessing": {**init["preprocessing"], "num_points": 1024},
            "batch_size": 2,
            "num_workers": 0,
            **data,
        }
    )
    config["data"] = {"class_path": "deepi2p.datasets.KittiDataModule", "init_args": init}
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


@pytest.fixture
def world(tiny_world, tmp_path) -> Path:
    """A private copy of the tiny synthetic world, free to damage."""
    root = tmp_path / "world"
    shutil.copytree(tiny_world, root)
    return root


# --- bad input, each entry point ---------------------------------------------


def damage_truncate(world):
    path = world / "sequences/00/velodyne/000000.bin"
    path.write_bytes(path.read_bytes()[:-6])
    return path


def damage_empty(world):
    path = world / "sequences/00/velodyne/000001.bin"
    path.write_bytes(b"")
    return path


def damage_float64(world):
    path = world / "sequences/00/velodyne/000000.bin"
    read_velodyne(path).astype(np.float64).tofile(path)
    return path


def damage_nan(world):
    path = world / "sequences/00/velodyne/000000.bin"
    scan = read_velodyne(path)
    scan[::7, 1] = np.nan
    scan.tofile(path)
    return path


def damage_png(world):
    path = world / "sequences/00/image_2/000000.png"
    path.write_bytes(path.read_bytes()[:200])
    return path


def damage_small_image(world):
    path = world / "sequences/00/image_2/000000.png"
    cv2.imwrite(str(path), np.zeros((100, 200, 3), np.uint8))
    return path


def damage_calib(world):
    path = world / "sequences/00/calib.txt"
    path.write_text("\n".join(line for line in path.read_text().splitlines() if not line.startswith("P2")))
    return path


def damage_poses(world):
    path = world / "poses/00.txt"
    path.write_text("\n".join(path.read_text().splitlines()[:-2]) + "\n")
    return path


DAMAGES = {
    "truncated bin": (damage_truncate, "not a multiple of 16"),
    "zero-length bin": (damage_empty, "empty scan"),
    "float64 bin": (damage_float64, "not float32"),
    "NaN points": (damage_nan, "NaN"),
    "corrupt png": (damage_png, "unreadable image"),
    "image smaller than crop": (damage_small_image, "smaller than the"),
    "calib without P2": (damage_calib, "P2"),
    "poses count": (damage_poses, "poses"),
}


@pytest.mark.parametrize("case", list(DAMAGES))
def test_dataset_names_the_bad_file(world, case):
    damage, message = DAMAGES[case]
    path = damage(world)
    with pytest.raises(DatasetError, match=message) as error:
        pairing = "nearby" if case == "poses count" else "same_frame"
        small = Preprocessing(num_points=512, image_size=(64, 256), image_scale=0.25, num_nodes1=16, num_nodes2=8)
        dataset = KittiOdometry(world, ["00"], split="test", pairing=pairing, cameras=[2], preprocessing=small)
        for i in range(len(dataset)):
            dataset[i]
    assert str(path) in str(error.value) or path.name in str(error.value)


@pytest.mark.parametrize(
    "case", ["truncated bin", "corrupt png", "calib without P2", "truncated bin, in a loader worker"]
)
def test_fit_reports_bad_data_without_traceback(world, tmp_path, capsys, case):
    damage, message = DAMAGES[case.split(",")[0]]
    path = damage(world)
    # a worker's error reaches the main process wrapped in the worker's traceback
    workers = 1 if "worker" in case else 0
    assert main(["fit", "--config", str(kitti_config(tmp_path, world, num_workers=workers))]) == 2
    err = capsys.readouterr().err
    assert message in err and path.name in err and "Traceback" not in err and "worker process" not in err
    assert err.count("\n") == 1  # one line


def test_error_message_unwraps_a_loader_workers_error():
    from deepi2p.datasets.kitti_io import error_message

    wrapped = DatasetError(
        "Caught DatasetError in DataLoader worker process 0.\nOriginal Traceback (most recent call last):\n"
        '  File "x.py", line 1, in f\n    raise DatasetError(...)\n'
        "deepi2p.datasets.kitti_io.DatasetError: /data/00/velodyne/000000.bin: truncated\n"
    )
    assert error_message(wrapped) == "/data/00/velodyne/000000.bin: truncated"
    assert error_message(DatasetError("/a.png: unreadable image")) == "/a.png: unreadable image"


@pytest.mark.parametrize(
    "make_root, message",
    [
        (lambda tmp: tmp / "absent", "not found"),
        (lambda tmp: (tmp / "empty").mkdir() or tmp / "empty", "00"),
    ],
    ids=["missing root", "empty root"],
)
def test_fit_reports_missing_data(tmp_path, capsys, make_root, message):
    root = make_root(tmp_path)
    assert main(["fit", "--config", str(kitti_config(tmp_path, root))]) == 2
    err = capsys.readouterr().err
    assert str(root) in err and message in err and "Traceback" not in err


def test_fit_reports_a_missing_sequence(world, tmp_path, capsys):
    config = kitti_config(tmp_path, world, val_sequences=["07"])
    assert main(["fit", "--config", str(config)]) == 2
    assert "07" in capsys.readouterr().err


def test_evaluate_rejects_a_checkpoint_of_another_model(tmp_path, tiny_world, capsys):
    from deepi2p.models import DirectRegression, ResNetEncoder, SONetEncoder

    other = DirectRegression(
        SONetEncoder(num_nodes=(16, 8), channels=(8, 16, 32)), ResNetEncoder("resnet18", channels=(8, 16, 32))
    )
    ckpt = tmp_path / "other.ckpt"
    torch.save({"state_dict": other.state_dict()}, ckpt)
    args = [
        "evaluate",
        "--config",
        str(REPO / "configs" / "synthetic.yaml"),
        "--ckpt_path",
        str(ckpt),
        "--data.init_args.root",
        str(tiny_world),
        "--output",
        str(tmp_path / "out"),
    ]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "does not fit the configured DeepI2P" in err and "Traceback" not in err
    (tmp_path / "corrupt.ckpt").write_bytes(b"not a checkpoint")
    args[4] = str(tmp_path / "corrupt.ckpt")
    assert main(args) == 2
    assert "not a readable checkpoint" in capsys.readouterr().err


def test_a_checkpoint_of_another_config_is_named_before_loading(tmp_path, tiny_world, capsys, monkeypatch):
    # --ckpt_path last finds the newest last.ckpt below the run's folders, which may be another
    # config's (here: no attention): one line naming the file and the config it was trained with, not
    # load_state_dict's traceback, and nothing written for the new run. (An explicit path to a
    # `deepi2p fit` checkpoint takes the model config saved in it: Lightning's CLI does that.)
    monkeypatch.chdir(tmp_path)
    # run folders relative to tmp_path, as the config's CSV save_dir is, so the file is named one way
    base = ["--config", str(REPO / "configs" / "synthetic.yaml"), *tiny_fit_args(tiny_world, Path("runs"))]
    assert (
        main(
            [
                "fit",
                *base,
                "--model.init_args.fusion",
                "NoFusion",
                "--trainer.max_steps",
                "1",
                "--trainer.limit_val_batches",
                "0",
            ]
        )
        == 0
    )
    run = Path("runs", "synthetic", "csv", "version_0")
    ckpt = run / "checkpoints" / "last.ckpt"
    capsys.readouterr()
    for stage in ("fit", "validate"):
        assert main([stage, *base, "--ckpt_path", "last"]) == 2
        err = capsys.readouterr().err
        assert f"deepi2p {stage}: error: {ckpt}: checkpoint does not fit the configured DeepI2P" in err
        assert "missing (fusion.score1" in err and f"trained with {run / 'config.yaml'}" in err
        assert "Traceback" not in err
    assert sorted(path.name for path in run.parent.iterdir()) == ["version_0"]


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    return save_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.ckpt")


def save_tiny_checkpoint(path: Path, solvers: tuple = (), metrics: dict | None = None) -> Path:
    """An untrained tiny DeepI2P saved as `deepi2p fit` saves it (its parts as
    LightningCLI gives them: configs, which the checkpoint keeps), with
    ``solvers`` and, as if a validation had logged them, ``metrics``."""
    from lightning.pytorch import Trainer

    from deepi2p.models import DeepI2P

    def part(name: str, **init_args) -> dict:
        return {"class_path": f"deepi2p.models.{name}", "init_args": init_args}

    model = DeepI2P(
        part("SONetEncoder", num_nodes=[16, 8], channels=[8, 16, 32]),
        part("ResNetEncoder", arch="resnet18", channels=[8, 16, 32]),
        part("NoFusion"),
        part("Decoder", point_channels=[8, 16, 32], image_channels=[8, 16, 32], channels=[32, 16, 16], k_interp=3),
        image_size=(64, 256),
        solvers=list(solvers),
    )
    trainer = Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False, max_steps=0)
    trainer.strategy.connect(model)
    model.trainer = trainer  # as in fit: the validation's metrics are the trainer's
    trainer.callback_metrics.update({k: torch.tensor(v) for k, v in (metrics or {}).items()})
    trainer.save_checkpoint(path)
    return path


def register_args(sample: Path, ckpt: Path, tmp_path: Path, **override) -> list[str]:
    sequence = sample / "sequences" / "00"
    args = {
        "--image": sequence / "image_2" / "000000.png",
        "--points": sequence / "velodyne" / "000000.bin",
        "--calib": sequence / "calib.txt",
        "--ckpt": ckpt,
        "--output": tmp_path / "reg",
        "--crop_top": 50,
        "--image_scale": 0.25,
        "--num_points": 2048,
        "--solver.init_args.num_inits": 4,
    }
    args.update(override)
    return ["register", *[str(x) for kv in args.items() for x in kv]]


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
    )  # (what the passes do: tests/test_models.py)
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


def test_checkpoint_solver_choice():
    from deepi2p.register import DEFAULT_SOLVER, checkpoint_solver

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


def write_map(sample: Path, path: Path, heading: float) -> np.ndarray:
    """The sample's first scan placed in a "map" at UTM-like coordinates, turned
    by ``heading`` degrees about the up axis, plus far-away points that must not
    enter a registration; saved as float64 ``.npy``. Returns the scan -> map ``M (4, 4)``."""
    from deepi2p.datasets.kitti_io import read_velodyne

    scan = read_velodyne(sample / "sequences" / "00" / "velodyne" / "000000.bin").astype(np.float64)
    yaw = np.deg2rad(heading)
    M = np.eye(4)
    M[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    M[:3, 3] = [500123.25, 5400321.5, 35.0]
    world = scan.copy()
    world[:, :3] = scan[:, :3] @ M[:3, :3].T + M[:3, 3]
    np.save(path, np.vstack([world, world[:5000] + [0.0, 400.0, 0.0, 0.0]]))
    return M


def test_register_in_a_lidar_map_with_near_and_heading(kitti_sample, tiny_checkpoint, tmp_path, capsys):
    # The scan placed in a "map" frame at UTM-like coordinates (float64 .npy),
    # turned 30 deg: with --near at the scan's origin and --heading 30 the same
    # registration comes back, expressed in the map's frame.
    M = write_map(kitti_sample, tmp_path / "map.npy", 30.0)
    assert main(register_args(kitti_sample, tiny_checkpoint, tmp_path / "a")) == 0
    G_scan = np.array(json.loads((tmp_path / "a" / "reg" / "registration.json").read_text())["pose"])
    args = register_args(kitti_sample, tiny_checkpoint, tmp_path / "b", **{"--points": tmp_path / "map.npy"})
    # (the scan itself, so --virtual_scan false: the same points as the scan's registration)
    assert main(args + ["--near", *map(str, M[:3, 3]), "--heading", "30", "--virtual_scan", "false"]) == 0
    report = json.loads((tmp_path / "b" / "reg" / "registration.json").read_text())
    # (the untrained model's solve may fail, giving the identity in the sample's
    # frame; the frames' algebra is checked on real samples below)
    G_map = np.array(report["pose"])
    np.testing.assert_allclose(G_map @ M, G_scan, atol=2e-3)
    assert report["near"] == list(M[:3, 3]) and report["heading"] == 30.0
    # without --near the map's points are hundreds of km from its origin
    capsys.readouterr()
    assert main(register_args(kitti_sample, tiny_checkpoint, tmp_path / "c", **{"--points": tmp_path / "map.npy"})) == 2
    assert "no points within" in capsys.readouterr().err


def test_register_pairs_reads_the_map_once_and_keeps_going(
    kitti_sample, tiny_checkpoint, tmp_path, capsys, monkeypatch
):
    import deepi2p.datasets.single as single

    M = write_map(kitti_sample, tmp_path / "map.npy", 30.0)
    images = kitti_sample / "sequences" / "00" / "image_2"
    near = ",".join(map(str, M[:3, 3]))
    (tmp_path / "pairs.csv").write_text(
        "image,points,near_x,near_y,near_z,heading\n"
        f"{images / '000000.png'},map.npy,{near},30\n"
        f"missing.png,map.npy,{near},30\n"
        f"{images / '000001.png'},map.npy,{near},\n"
    )
    reads = []
    monkeypatch.setattr(single, "read_points", lambda path, real=single.read_points: reads.append(path) or real(path))
    args = register_args(kitti_sample, tiny_checkpoint, tmp_path)
    del args[args.index("--image") : args.index("--image") + 2]
    del args[args.index("--points") : args.index("--points") + 2]
    assert main(args + ["--pairs", str(tmp_path / "pairs.csv"), "--heading", "10"]) == 2  # one row failed
    captured = capsys.readouterr()
    assert "row 1, skipped" in captured.err and "missing.png" in captured.err and "registered 2 of 3" in captured.out
    assert reads == [str(tmp_path / "map.npy")]  # one map for the three rows
    with (tmp_path / "reg" / "registrations.csv").open() as file:
        rows = list(csv.DictReader(file))
    assert [bool(row["error"]) for row in rows] == [False, True, False]
    first = json.loads((tmp_path / "reg" / rows[0]["json"]).read_text())
    third = json.loads((tmp_path / "reg" / rows[2]["json"]).read_text())
    assert first["near"] == list(M[:3, 3]) and first["heading"] == 30.0 and third["heading"] == 10.0  # empty: the flag
    assert (tmp_path / "reg" / "00000_000000.png").stat().st_size > 1000
    # the batch's row is the single registration of the same image
    single_args = register_args(kitti_sample, tiny_checkpoint, tmp_path / "one", **{"--points": tmp_path / "map.npy"})
    assert main(single_args + ["--near", *map(str, M[:3, 3]), "--heading", "30"]) == 0
    alone = json.loads((tmp_path / "one" / "reg" / "registration.json").read_text())
    np.testing.assert_allclose(first["pose"], alone["pose"])
    # a second run into the same folder is refused; bad CSVs name the file and line
    capsys.readouterr()
    assert main(args + ["--pairs", str(tmp_path / "pairs.csv")]) == 2
    assert "registrations.csv exists" in capsys.readouterr().err
    (tmp_path / "bad.csv").write_text("image,points,near_x\nx.png,map.npy,3\n")
    (tmp_path / "nohead.csv").write_text("x.png,map.npy\n")
    for name, message in (
        ("bad.csv", "bad.csv, line 2: near_x, near_y and near_z go together"),
        ("nohead.csv", "'image' column"),
    ):
        assert main(args + ["--pairs", str(tmp_path / name), "--output", str(tmp_path / name)]) == 2
        assert message in capsys.readouterr().err
    assert (
        main(args + ["--pairs", str(tmp_path / "pairs.csv"), "--image", "x.png", "--output", str(tmp_path / "both")])
        == 2
    )
    assert "not both or neither" in capsys.readouterr().err


def ground_and_walls(camera_axes: bool) -> np.ndarray:
    """A dense 'map' around a sensor at the origin: flat ground 1.73 m below it
    out to 80 m (1.5 M random points, as dense at 80 m as at 5 m), a wall 10 m
    ahead and a second one, wider, 20 m ahead; ``(P, 4)`` in camera axes
    (x right, y down, z forward) or lidar axes."""
    x, z = np.random.default_rng(0).uniform(-80.0, 80.0, (2, 1_500_000))
    ground = np.stack([x, np.full_like(x, 1.73), z], 1)
    u, v = (a.ravel() for a in np.meshgrid(np.arange(-4.0, 4.0, 0.05), np.arange(-2.0, 1.7, 0.05)))
    near_wall = np.stack([u, v, np.full_like(u, 10.0)], 1)
    far_wall = np.stack([3 * u, v, np.full_like(u, 20.0)], 1)
    xyz = np.vstack([ground, near_wall, far_wall])
    if not camera_axes:  # camera (x right, y down, z forward) -> lidar (x forward, y left, z up)
        xyz = np.stack([xyz[:, 2], -xyz[:, 0], -xyz[:, 1]], 1)
    return np.hstack([xyz, np.arange(len(xyz))[:, None]])  # the 4th column names each point


def test_a_virtual_scan_keeps_the_nearest_point_of_each_beam_and_azimuth():
    from deepi2p.datasets.single import VirtualScan

    scan = VirtualScan.uniform(64, 2.0, -24.8)  # evenly spaced beams: each bin's edges are known below
    cloud = ground_and_walls(camera_axes=True)
    # every point's bin, range and distance along the ground, by hand
    spacing = 26.8 / 63
    all_horizontal = np.hypot(cloud[:, 0], cloud[:, 2])
    all_row = np.rint((2.0 - np.degrees(np.arctan2(-cloud[:, 1], all_horizontal))) / spacing)
    all_column = np.floor((np.arctan2(cloud[:, 0], cloud[:, 2]) + np.pi) * 1024 / (2 * np.pi))
    all_range = np.linalg.norm(cloud[:, :3], axis=1)
    chosen = scan.select(cloud[:, :3])
    kept, horizontal, row, column = cloud[chosen], all_horizontal[chosen], all_row[chosen], all_column[chosen]
    x, y, z = kept[:, 0], kept[:, 1], kept[:, 2]
    # one point per (beam, azimuth) bin, none above the top beam or below the bottom one
    assert len(np.unique(row * 1024 + column)) == len(kept)
    assert row.min() >= 0 and row.max() <= 63
    # the near wall hides the far wall behind it: no far-wall point in the near wall's angles
    far = np.isclose(z, 20.0) & (np.abs(x) < 7.5)
    assert far.sum() == 0 and (np.isclose(z, 20.0) & (np.abs(x) > 8.5)).sum() > 0
    # far ground points lie on rings, one per beam (there 10-20% of the range apart), not spread
    # over the ground: a bin's nearest ground point is at its lower edge, h / tan(-(elevation - spacing / 2))
    ring = 1.73 / np.tan(np.radians(-(2.0 - (row + 0.5) * spacing)))
    far_ground = np.isclose(y, 1.73) & (ring > 40)
    assert far_ground.sum() > 1000
    np.testing.assert_allclose(horizontal[far_ground], ring[far_ground], rtol=0.02)
    assert np.median(horizontal[horizontal < 80]) < 12 < 40 < np.median(all_horizontal[all_horizontal < 80])
    # each kept point is the nearest of the cloud's points in its bin (checked against a slower count)
    crowded = 0
    for k in np.random.default_rng(0).choice(len(kept), 100, replace=False):
        same = (all_row == row[k]) & (all_column == column[k])
        crowded += same.sum() > 1
        assert all_range[chosen[k]] == pytest.approx(all_range[same].min(), rel=1e-12)
    assert crowded > 50  # most of those bins held several points
    with pytest.raises(ValueError, match="beams >= 2"):
        VirtualScan.uniform(1, 2.0, -24.8)
    with pytest.raises(ValueError, match="distinct finite beam elevations"):
        VirtualScan((1.0, 1.0))


def test_the_default_virtual_scan_is_the_hdl64e_of_kitti(kitti_sample):
    from deepi2p.datasets.kitti_io import read_velodyne
    from deepi2p.datasets.single import LIDAR_TO_CAMERA_AXES, VirtualScan

    scan = VirtualScan()
    beams = np.sort(scan.elevations)[::-1]
    assert len(beams) == 64 and beams[0] == 2.0 and beams[-1] == -24.8
    np.testing.assert_allclose(np.diff(beams)[:31], -10.33 / 31)  # the upper block's third of a degree
    # a real HDL-64E scan scanned again from its own origin keeps its spread of ranges (KITTI's ~2000
    # columns become 1024); evenly spaced rows over the same span would merge the upper block's beams
    # and lose the far points they see (its 90th percentile of range: 30.1 m -> 24.2 m for frame 4)
    for frame in (2, 4, 6):
        points = read_velodyne(kitti_sample / "sequences" / "00" / "velodyne" / f"{frame:06d}.bin")[:, :3].astype(
            np.float64
        )
        horizontal = np.hypot(points[:, 0], points[:, 1])
        for pattern, tolerance in ((scan, 0.12), (VirtualScan.uniform(64, 2.0, -24.8), None)):
            kept = horizontal[pattern.select(points @ LIDAR_TO_CAMERA_AXES.T)]
            ratio = np.percentile(kept, 90) / np.percentile(horizontal, 90)
            assert 0.35 * len(points) < len(kept) < 0.5 * len(points)
            if tolerance is not None:
                assert abs(ratio - 1) < tolerance and abs(np.median(kept) / np.median(horizontal) - 1) < 0.05
            else:
                assert ratio < 0.9


def test_a_map_sample_takes_the_virtual_scan_in_either_cloud_axes(kitti_sample, tmp_path):
    from deepi2p.datasets.single import SinglePair, VirtualScan

    K = np.array([[100.0, 0, 128], [0, 100.0, 32], [0, 0, 1]])
    image = kitti_sample / "sequences" / "00" / "image_2" / "000000.png"
    settings = dict(
        preprocessing=Preprocessing(
            num_points=2048, image_size=(64, 256), image_scale=0.25, num_nodes1=16, num_nodes2=8, max_range=60.0
        )
    )
    near = np.array([1000.0, 2000.0, 30.0])  # the sensor in a map's frame (lidar axes: z up)
    kept = {}
    for axes in ("camera", "lidar"):
        cloud = ground_and_walls(camera_axes=axes == "camera")
        shift = near if axes == "lidar" else near[[1, 2, 0]] * [1, -1, 1]
        cloud[:, :3] += shift
        pair = SinglePair(
            image, tmp_path / "map.npy", K, axes, near=shift, cloud=cloud, virtual_scan=VirtualScan(), **settings
        )
        kept[axes] = np.sort(pair.local_cloud()[:, 3])
        assert len(pair.local_cloud()) < pair.cropped_points / 20
        plain = SinglePair(image, tmp_path / "map.npy", K, axes, near=shift, cloud=cloud, **settings)
        assert len(plain.local_cloud()) == pair.cropped_points
    # the same points (named by the 4th column) whichever axes the map is stored in
    np.testing.assert_array_equal(kept["camera"], kept["lidar"])


def test_register_virtually_scans_a_map_by_default(kitti_sample, tiny_checkpoint, tmp_path, capsys):
    from deepi2p.register import scan_pattern

    M = write_map(kitti_sample, tmp_path / "map.npy", 30.0)
    near = ["--near", *map(str, M[:3, 3]), "--heading", "30"]
    args = register_args(kitti_sample, tiny_checkpoint, tmp_path / "a", **{"--points": tmp_path / "map.npy"})
    assert main(args + near) == 0
    assert "virtual scan at --near (64 beams +2..-24.8 deg, 1024 columns)" in capsys.readouterr().out
    report = json.loads((tmp_path / "a" / "reg" / "registration.json").read_text())
    # KITTI's scan (~2000 columns) scanned again from its own origin with 1024 columns keeps about 40%
    # of its points; the map's copy 400 m away is cropped first
    assert 0.25 * report["virtual_scan"]["of"] < report["virtual_scan"]["points"] < 0.6 * report["virtual_scan"]["of"]
    assert report["virtual_scan"]["of"] == len(np.load(tmp_path / "map.npy")) - 5000
    # --virtual_scan false: the map's points as they are; no --near (the car's own scan): none either
    assert (
        main(
            register_args(kitti_sample, tiny_checkpoint, tmp_path / "b", **{"--points": tmp_path / "map.npy"})
            + near
            + ["--virtual_scan", "false"]
        )
        == 0
    )
    assert json.loads((tmp_path / "b" / "reg" / "registration.json").read_text())["virtual_scan"] is None
    assert main(register_args(kitti_sample, tiny_checkpoint, tmp_path / "c")) == 0
    assert "virtual scan" not in capsys.readouterr().out
    assert json.loads((tmp_path / "c" / "reg" / "registration.json").read_text())["virtual_scan"] is None
    # a pattern that cannot be is named before the model runs
    assert (
        main(args + near + ["--scan_elevation", "2", "-24.8", "--scan_beams", "1", "--output", str(tmp_path / "d")])
        == 2
    )
    assert (
        "--scan_elevation / --scan_beams / --scan_columns: a virtual scan needs beams >= 2" in capsys.readouterr().err
    )
    # a model trained on Oxford's accumulated (map-like) clouds gets no virtual scan unless asked
    oxford = {"datamodule_hyper_parameters": {"_class_path": "deepi2p.datasets.OxfordDataModule"}}
    kitti = {"datamodule_hyper_parameters": {"_class_path": "deepi2p.datasets.KittiDataModule"}}
    assert scan_pattern(oxford) is None and scan_pattern(kitti) is not None
    assert scan_pattern(oxford, virtual_scan=True) is not None


def test_a_map_sample_is_the_scan_sample_and_poses_map_back(kitti_sample, tmp_path):
    from deepi2p.datasets.kitti_io import read_calib
    from deepi2p.datasets.single import SinglePair

    sequence = kitti_sample / "sequences" / "00"
    K = read_calib(sequence / "calib.txt")["P2"][:, :3]
    M = write_map(kitti_sample, tmp_path / "map.npy", -75.0)
    settings = dict(
        preprocessing=Preprocessing(
            num_points=2048, image_size=(64, 256), image_scale=0.25, num_nodes1=16, num_nodes2=8
        )
    )
    image = sequence / "image_2" / "000000.png"
    from_scan = SinglePair(image, sequence / "velodyne" / "000000.bin", K, **settings)
    from_map = SinglePair(image, tmp_path / "map.npy", K, near=M[:3, 3], heading=-75.0, **settings)
    assert from_map.cloud.dtype == np.float64  # the .npy's doubles are kept
    a, b = from_scan[0], from_map[0]
    # the same points reach the model (float64 centring: no metres lost to float32 at 5e6 m)
    torch.testing.assert_close(b["points"], a["points"], atol=1e-4, rtol=0)
    torch.testing.assert_close(b["features"], a["features"])
    # a pose G solved on the sample is G @ to_sample in either file's frame: in
    # the map's it is the scan's moved by M (for every G)
    np.testing.assert_allclose(from_map.to_sample @ M, from_scan.to_sample, atol=1e-6)
    G = np.eye(4)
    G[:3, 3] = [0.5, 0.0, -2.0]
    point = np.array([3.0, -1.0, 1.5, 1.0])  # in the scan's frame
    np.testing.assert_allclose(G @ from_map.to_sample @ (M @ point), G @ from_scan.to_sample @ point, atol=1e-6)
    # points beyond max_range of --near are not used
    assert len(from_map.local_cloud()) == len(from_scan.local_cloud())
    with pytest.raises(ValueError, match="near must be 3 finite numbers"):
        SinglePair(image, tmp_path / "map.npy", K, near=[1.0, np.nan, 0.0], **settings)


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


def test_training_preprocessing_falls_back_to_the_datasets_defaults():
    from deepi2p.register import training_preprocessing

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


def test_synth_and_prepare_oxford_usage_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["synth", "--out", str(tmp_path / "w"), "--frames", "0"])
    assert exit_info.value.code == 2 and "--frames" in capsys.readouterr().err
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    with pytest.raises(SystemExit) as exit_info:
        main(["synth", "--out", str(tmp_path / "full"), "--frames", "2"])
    assert exit_info.value.code == 2 and (tmp_path / "full" / "keep.txt").read_text() == "mine"
    code = main(["prepare-oxford", "--raw", str(tmp_path / "absent"), "--out", str(tmp_path / "o")])
    assert code == 2 and "absent" in capsys.readouterr().err


# --- fuzzing -------------------------------------------------------------------


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=400), kind=st.sampled_from(["velodyne", "calib", "poses", "image", "ply", "npy"]))
def test_parsers_raise_only_dataset_errors_on_random_bytes(tmp_path, data, kind):
    suffix = {"velodyne": ".bin", "calib": ".txt", "poses": ".txt", "image": ".png", "ply": ".ply", "npy": ".npy"}[kind]
    path = tmp_path / f"fuzz{suffix}"
    path.write_bytes((b"ply\n" + data) if kind == "ply" else data)
    reader = {
        "velodyne": read_velodyne,
        "calib": read_calib,
        "poses": read_poses,
        "image": lambda p: read_image(Path(p)),
        "ply": read_points,
        "npy": read_points,
    }[kind]
    try:
        reader(path)
    except DatasetError as error:
        assert path.name in str(error)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(0, 300),
    inside_rate=st.floats(0.0, 1.0),
    nan=st.booleans(),
    dof=st.sampled_from(["2d", "3d"]),
)
def test_solvers_never_crash_or_return_nan(seed, n, inside_rate, nan, dof):
    g = torch.Generator().manual_seed(seed)
    points = (torch.rand(2, n, 3, generator=g) - 0.5) * 60
    if nan and n:
        points[0, 0, 1] = float("nan")
    labels = torch.rand(2, n, generator=g) < inside_rate
    K = torch.tensor([[100.0, 0, 128], [0, 100, 32], [0, 0, 1]]).expand(2, 3, 3)
    grid = torch.where(labels, torch.randint(0, 16, (2, n), generator=g), torch.full((2, n), -1))
    for solver, given_labels in (
        (
            InverseProjectionSolver(dof=dof, num_inits=4, schedule=SolverSchedule(coarse_iterations=3, iterations=3)),
            labels,
        ),
        (GridPnPSolver(iterations=20), grid),
    ):
        result = solver(points, given_labels, K, (64, 256))
        assert torch.isfinite(result.pose).all()
        assert result.success.dtype == torch.bool and result.cost.shape == (2,)
        # a NaN point the solver uses flags the solve (GridPnP uses inside points only)
        if nan and n and (isinstance(solver, InverseProjectionSolver) or given_labels[0, 0] >= 0):
            assert not result.success[0]


# --- interrupted runs, processes, reproducibility -------------------------------


def fit_config(tmp_path: Path, world: Path, every_n_steps: int, max_steps: int, batch_size: int = 2) -> Path:
    config = yaml.safe_load(yaml.safe_dump(SYNTHETIC))
    config["trainer"].update(
        max_steps=max_steps,
        max_epochs=-1,
        limit_val_batches=1,
        val_check_interval=1000,
        check_val_every_n_epoch=None,
        enable_progress_bar=False,
        log_every_n_steps=1,
    )
    config["trainer"]["logger"] = [
        {
            "class_path": "lightning.pytorch.loggers.CSVLogger",
            "init_args": {"save_dir": str(tmp_path / "runs"), "name": "csv"},
        }
    ]
    config["trainer"]["callbacks"] = [
        {
            "class_path": "deepi2p.callbacks.ModelCheckpoint",
            "init_args": {"every_n_train_steps": every_n_steps, "save_last": True, "filename": "step-{step}"},
        }
    ]
    config["data"]["init_args"].update(root=str(world), num_sequences=3, batch_size=batch_size, num_workers=0)
    config["data"]["init_args"]["preprocessing"]["num_points"] = 1024
    path = tmp_path / "fit.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def run_cli(args: list[str], cwd: Path, **kwargs) -> subprocess.Popen:
    env = {**os.environ, "WANDB_MODE": "disabled", "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "deepi2p.cli", *args],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        **kwargs,
    )


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_killed_run_resumes_from_last_losing_at_most_one_interval(tiny_world, tmp_path, sig):
    interval = 2
    config = fit_config(tmp_path, tiny_world, every_n_steps=interval, max_steps=1000)
    process = run_cli(["fit", "--config", str(config)], tmp_path)
    checkpoints = tmp_path / "runs" / "csv" / "version_0" / "checkpoints"
    deadline = time.time() + 240
    # last.ckpt is written right after each step file: once step 6's file exists, last holds step >= 4
    while time.time() < deadline and not list(checkpoints.glob("step-step=6*.ckpt")):
        assert process.poll() is None, process.stdout.read()
        time.sleep(0.05)
    process.send_signal(sig)
    process.wait(timeout=60)
    saved = torch.load(checkpoints / "last.ckpt", map_location="cpu", weights_only=False)["global_step"]
    assert saved >= 4
    resumed = run_cli(
        ["fit", "--config", str(config), "--ckpt_path", "last", "--trainer.max_steps", str(saved + 2)], tmp_path
    )
    output, _ = resumed.communicate(timeout=240)
    assert resumed.returncode == 0, output
    assert "resuming from" in output
    final = torch.load(
        tmp_path / "runs" / "csv" / "version_1" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False
    )
    assert final["global_step"] == saved + 2
    log = (tmp_path / "runs" / "csv" / "version_1" / "metrics.csv").read_text().splitlines()
    first_step = int(log[1].split(",")[1])
    # the resumed run starts where the checkpoint was taken, not at 0
    assert saved <= first_step <= saved + interval


def test_finished_run_leaves_its_final_step_in_last(tiny_world, tmp_path):
    # 3 steps with step checkpoints every 2: Lightning's ModelCheckpoint leaves last.ckpt at step 2
    config = fit_config(tmp_path, tiny_world, every_n_steps=2, max_steps=3)
    process = run_cli(["fit", "--config", str(config)], tmp_path)
    output, _ = process.communicate(timeout=240)
    assert process.returncode == 0, output
    checkpoints = tmp_path / "runs" / "csv" / "version_0" / "checkpoints"
    assert sorted(path.name for path in checkpoints.iterdir()) == ["last.ckpt", "step-step=2.ckpt"]
    assert torch.load(checkpoints / "last.ckpt", map_location="cpu", weights_only=False)["global_step"] == 3
    assert torch.load(checkpoints / "step-step=2.ckpt", map_location="cpu", weights_only=False)["global_step"] == 2


def test_fast_dev_run_leaves_an_earlier_last_checkpoint_alone(tmp_path):
    # a smoke run (--trainer.fast_dev_run) promises no checkpoints; Lightning's class still wrote
    # last-v1.ckpt beside the real run's last.ckpt, and --ckpt_path last picks the newest
    import lightning
    from lightning.pytorch.demos.boring_classes import BoringModel

    from deepi2p.callbacks import ModelCheckpoint

    def fit(**trainer_args):
        callback = ModelCheckpoint(dirpath=tmp_path, every_n_train_steps=2, save_last=True, filename="step-{step}")
        trainer = lightning.Trainer(
            callbacks=[callback],
            logger=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            accelerator="cpu",
            **trainer_args,
        )
        trainer.fit(BoringModel())

    fit(max_steps=3)
    before = (tmp_path / "last.ckpt").read_bytes()
    assert torch.load(tmp_path / "last.ckpt", map_location="cpu", weights_only=False)["global_step"] == 3
    fit(fast_dev_run=2)
    assert (tmp_path / "last.ckpt").read_bytes() == before
    assert sorted(path.name for path in tmp_path.iterdir()) == ["last.ckpt", "step-step=2.ckpt"]


def val_metrics(run_dir: Path) -> dict[str, float]:
    import csv

    (log,) = run_dir.rglob("metrics.csv")
    rows = list(csv.DictReader(log.open()))
    return {k: float(v) for row in rows for k, v in row.items() if k.startswith("val/") and v}


@pytest.mark.slow
def test_killed_and_resumed_run_ends_with_the_weights_of_an_uninterrupted_run(tiny_world, tmp_path):
    # 6 training frames in batches of 2: 3 steps an epoch, a checkpoint at each
    # epoch's end; the killed run resumes from it and must redo the draws
    # (shuffle, augmentation) of the uninterrupted run exactly
    epoch, steps = 3, 9
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    for folder in (whole, killed):
        folder.mkdir()
    process = run_cli(
        ["fit", "--config", str(fit_config(whole, tiny_world, every_n_steps=epoch, max_steps=steps))], whole
    )
    output, _ = process.communicate(timeout=300)
    assert process.returncode == 0, output
    config = fit_config(killed, tiny_world, every_n_steps=epoch, max_steps=1000)
    process = run_cli(["fit", "--config", str(config)], killed)
    checkpoints = killed / "runs" / "csv" / "version_0" / "checkpoints"
    deadline = time.time() + 240
    # last.ckpt follows the step file: once both exist, last holds step 3 or 6
    while time.time() < deadline and not (
        list(checkpoints.glob(f"step-step={epoch}*.ckpt")) and (checkpoints / "last.ckpt").exists()
    ):
        assert process.poll() is None, process.stdout.read()
        time.sleep(0.05)
    time.sleep(0.2)
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=60)
    saved = torch.load(checkpoints / "last.ckpt", map_location="cpu", weights_only=False)["global_step"]
    assert saved in (epoch, 2 * epoch)
    resumed = run_cli(
        ["fit", "--config", str(config), "--ckpt_path", "last", "--trainer.max_steps", str(steps)], killed
    )
    output, _ = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, output

    def final(folder: Path) -> dict:
        # the newest last.ckpt: the resumed run writes its own version folder
        return torch.load(
            max((folder / "runs").rglob("last.ckpt"), key=lambda p: p.stat().st_mtime),
            map_location="cpu",
            weights_only=False,
        )

    a, b = final(whole), final(killed)
    assert a["global_step"] == b["global_step"] == steps
    assert a["state_dict"].keys() == b["state_dict"].keys()
    differ = [k for k in a["state_dict"] if not torch.equal(a["state_dict"][k], b["state_dict"][k])]
    assert not differ, differ
    moments = [
        (s["exp_avg"], t["exp_avg"])
        for s, t in zip(a["optimizer_states"][0]["state"].values(), b["optimizer_states"][0]["state"].values())
    ]
    assert all(torch.equal(s, t) for s, t in moments)


@pytest.mark.slow
def test_two_process_ddp_validation_equals_one_process(tmp_path):
    # a trained model's own labels on a validation split of 5 pairs, which
    # two processes cannot split evenly: DistributedSampler would pad one
    # process with a repeated pair and count it twice, and a mean per process
    # averaged over processes would weigh 3 pairs like 2. One pair per batch,
    # so that every pair meets the network and the solver in the same batch
    # in both runs (batched float sums differ in the last bits with the batch)
    from deepi2p.synth import generate

    world = generate(tmp_path / "world", sequences=3, frames=5, seed=3, progress=False)
    train = tmp_path / "train"
    train.mkdir()
    # float32 throughout: CPU bf16 kernels round differently with the thread
    # count (2 in one process, 1 in each of two), and the configured
    # re-classification pass carries such a difference into the pose.
    # validate --ckpt_path takes the model's arguments from the checkpoint over
    # the command line (LightningCLI): solving every batch is set at training
    process = run_cli(
        [
            "fit",
            "--config",
            str(fit_config(train, world, every_n_steps=1000, max_steps=80)),
            "--trainer.limit_val_batches",
            "0",
            "--model.init_args.max_solve_batches",
            "null",
            "--model.init_args.schedule.lr",
            "0.005",
            "--trainer.precision",
            "32-true",
        ],
        train,
    )
    output, _ = process.communicate(timeout=300)
    assert process.returncode == 0, output
    (checkpoint,) = (train / "runs").rglob("last.ckpt")
    results = {}
    for devices in (1, 2):
        folder = tmp_path / f"devices{devices}"
        folder.mkdir()
        config = fit_config(folder, world, every_n_steps=1000, max_steps=0, batch_size=1)
        args = [
            "validate",
            "--config",
            str(config),
            "--ckpt_path",
            str(checkpoint),
            "--trainer.accelerator",
            "cpu",
            "--trainer.devices",
            str(devices),
            "--trainer.strategy",
            "ddp" if devices > 1 else "auto",
            "--trainer.limit_val_batches",
            "1.0",
            "--trainer.precision",
            "32-true",
        ]
        process = run_cli(args, folder)
        output, _ = process.communicate(timeout=300)
        assert process.returncode == 0, output
        results[devices] = val_metrics(folder / "runs")
    keys = set(results[1])
    assert {"val/loss", "val/frustum_acc", "val/frustum_iou", "val/grid_acc"} <= keys
    assert any("InverseProjection" in k for k in keys) and any("GridPnP" in k for k in keys)
    assert keys == set(results[2])
    # the labels are the model's: some points inside, not all
    assert 0 < results[1]["val/frustum_iou"] < 1
    differ = {
        key: (results[1][key], results[2][key])
        for key in sorted(keys)
        if results[2][key] != pytest.approx(results[1][key], rel=1e-5, abs=1e-6)
    }
    assert not differ, differ


@pytest.mark.slow
def test_same_seed_same_metrics_and_evaluate_is_deterministic(tiny_world, tmp_path):
    runs = []
    for name in ("a", "b"):
        folder = tmp_path / name
        folder.mkdir()
        config = fit_config(folder, tiny_world, every_n_steps=1000, max_steps=3)
        process = run_cli(["fit", "--config", str(config), "--trainer.val_check_interval", "3"], folder)
        output, _ = process.communicate(timeout=300)
        assert process.returncode == 0, output
        runs.append(val_metrics(folder / "runs"))
    assert runs[0] and runs[0] == runs[1]
    outputs = []
    for name in ("e1", "e2"):
        out = tmp_path / name
        assert (
            main(
                [
                    "evaluate",
                    "--config",
                    str(REPO / "configs" / "synthetic.yaml"),
                    "--oracle",
                    "true",
                    "--label_noise",
                    "0.05",
                    "--data.init_args.root",
                    str(tiny_world),
                    "--data.init_args.num_sequences",
                    "3",
                    "--data.init_args.num_workers",
                    "0",
                    "--data.init_args.preprocessing.num_points",
                    "2048",
                    "--output",
                    str(out),
                ]
            )
            == 0
        )
        metrics = json.loads((out / "metrics.json").read_text())
        outputs.append(dict(metrics["solvers"]))
        for entry in outputs[-1].values():
            entry.pop("time_per_frame")
    assert outputs[0] == outputs[1]


def test_prediction_writer_ranks_write_beside_each_other_but_not_over_an_earlier_run(tmp_path):
    import types

    from deepi2p.callbacks import PredictionWriter

    writer = PredictionWriter(str(tmp_path))
    ranks = [types.SimpleNamespace(world_size=2, global_rank=r, is_global_zero=r == 0) for r in (0, 1)]
    for trainer in ranks:
        # rank 1 starts after rank 0 has written: its own files only are checked
        writer.on_predict_start(trainer, None)
        writer.write_on_batch_end(
            trainer,
            None,
            {"frustum_prob": torch.rand(1, 4)},
            None,
            {"points": torch.rand(1, 4, 3), "sequence": ["00"]},
            0,
        )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["batch_00000_rank_0.pt", "batch_00000_rank_1.pt"]
    saved = torch.load(tmp_path / "batch_00000_rank_1.pt", weights_only=False)
    assert saved["points"].shape == (1, 4, 3) and saved["sequence"] == ["00"]
    with pytest.raises(FileExistsError, match="1 prediction file"):
        writer.on_predict_start(ranks[0], None)


def test_no_test_reaches_the_network():
    # the autouse no_network fixture: a download fails at once, loopback works
    import socket
    import urllib.request
    from urllib.error import URLError

    with pytest.raises(URLError, match="may not reach the network"):
        urllib.request.urlopen("http://download.pytorch.org/models/resnet18-f37072fd.pth", timeout=5)
    with pytest.raises(ConnectionRefusedError, match="may not reach the network"):
        socket.create_connection(("192.0.2.1", 80), timeout=5)
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    with socket.create_connection(server.getsockname(), timeout=5):
        pass
    server.close()


def test_a_missing_shared_sample_fails_in_ci(monkeypatch, tmp_path):
    # CI runs every real-data test: there a missing ../shared is a failure, not a skip
    from tests import conftest

    monkeypatch.setattr(conftest, "KITTI_SAMPLE", tmp_path / "absent")
    fixture = conftest.kitti_sample.__wrapped__
    monkeypatch.setenv("CI", "true")
    try:
        fixture()
    except pytest.skip.Exception:
        pytest.fail("under CI the missing sample skipped its tests")
    except pytest.fail.Exception as failure:
        assert "CI runs every real-data test" in str(failure)
    else:
        pytest.fail("under CI the missing sample was not reported")
    monkeypatch.delenv("CI")
    with pytest.raises(pytest.skip.Exception):
        fixture()
