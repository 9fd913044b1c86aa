"""Damaged or missing data: the KITTI dataset and `deepi2p fit` name the file in one line."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from deepi2p.cli import main
from deepi2p.datasets import KittiOdometry, Preprocessing, read_velodyne
from deepi2p.errors import DatasetError
from tests.cli.helpers import SYNTHETIC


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
