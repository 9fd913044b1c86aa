"""KittiOdometry on bad input: a DatasetError naming the file, or a logged skip."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest

from deepi2p.datasets import KittiOdometry
from deepi2p.errors import DatasetError
from tests.datasets.helpers import SMALL, small, write_calib


def test_missing_folders_fail_at_construction(tmp_path, world):
    with pytest.raises(DatasetError, match=r"nowhere: KITTI root folder not found .*deepi2p synth"):
        KittiOdometry(tmp_path / "nowhere", ["00"], **SMALL)
    with pytest.raises(DatasetError, match=r"sequences/07: sequence folder not found"):
        KittiOdometry(world, ["07"], **SMALL)
    with pytest.raises(DatasetError, match=r"image_3: image folder not found"):
        KittiOdometry(world, ["00"], **{**SMALL, "cameras": [3]})
    (world / "sequences/00/image_2/000004.png").unlink()
    with pytest.raises(DatasetError, match=r"000004.png: image not found"):
        KittiOdometry(world, ["00"], **SMALL)
    assert len(KittiOdometry(world, ["00"], on_error="skip", pairing="same_frame", **SMALL)) == 5


def test_calib_and_poses_are_checked_at_construction(world):
    write_calib(world / "sequences/00/calib.txt", P2=False)
    with pytest.raises(DatasetError, match=r"calib.txt: no P2 line"):
        KittiOdometry(world, ["00"], **SMALL)
    write_calib(world / "sequences/00/calib.txt", Tr=False)
    with pytest.raises(DatasetError, match=r"calib.txt: no Tr line"):
        KittiOdometry(world, ["00"], **SMALL)
    write_calib(world / "sequences/00/calib.txt")
    poses = world / "poses/00.txt"
    poses.write_text("\n".join(poses.read_text().splitlines()[:-1]) + "\n")
    with pytest.raises(DatasetError, match=r"00.txt: 5 poses for 6 scans"):
        KittiOdometry(world, ["00"], **SMALL)
    assert len(KittiOdometry(world, ["00"], pairing="same_frame", **SMALL)) == 6  # same_frame needs no poses
    poses.unlink()
    with pytest.raises(DatasetError, match=r"00.txt: poses file not found"):
        KittiOdometry(world, ["00"], pairing="nearby", **SMALL)


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda p: p.write_bytes(p.read_bytes()[:-3]), r"000002.bin: \d+ bytes is not a multiple of 16"),
        (lambda p: p.write_bytes(b""), r"000002.bin: empty scan file"),
        (lambda p: np.full((10, 4), np.nan, np.float32).tofile(p), r"000002.bin: 10 of 10 points are NaN"),
        (lambda p: np.full((10, 4), 500.0, np.float32).tofile(p), r"000002.bin: no points within 80.0 m"),
    ],
)
def test_bad_scans_raise_naming_the_file(world, damage, message):
    damage(world / "sequences/00/velodyne/000002.bin")
    dataset = KittiOdometry(world, ["00"], split="val", pairing="same_frame", **SMALL)
    dataset[1]
    with pytest.raises(DatasetError, match=message):
        dataset[2]


def test_bad_images_raise_naming_the_file(world):
    (world / "sequences/00/image_2/000003.png").write_bytes(b"\x89PNG truncated")
    cv2.imwrite(str(world / "sequences/00/image_2/000004.png"), np.zeros((100, 280, 3), np.uint8))
    dataset = KittiOdometry(world, ["00"], split="val", pairing="same_frame", **SMALL)
    with pytest.raises(DatasetError, match=r"000003.png: unreadable image"):
        dataset[3]
    with pytest.raises(
        DatasetError, match=r"000004.png: image 100x280 .* gives 50x140 .* smaller than the 64x128 crop"
    ):
        dataset[4]


def test_skip_mode_logs_and_returns_the_next_sample(world, caplog):
    (world / "sequences/00/velodyne/000002.bin").write_bytes(b"\0" * 20)
    dataset = KittiOdometry(world, ["00"], split="val", pairing="same_frame", on_error="skip", **SMALL)
    with caplog.at_level(logging.WARNING):
        sample = dataset[2]
    assert sample["cloud_frame"] == 3
    assert "000002.bin" in caplog.text


def test_invalid_options_are_rejected(world):
    with pytest.raises(ValueError, match="pairing"):
        KittiOdometry(world, ["00"], pairing="far", **SMALL)
    with pytest.raises(ValueError, match="multiples of 32"):
        KittiOdometry(world, ["00"], **small(image_size=(60, 128)))
    with pytest.raises(ValueError, match="cameras"):
        KittiOdometry(world, ["00"], **{**SMALL, "cameras": [0]})


def test_more_nodes_than_points_is_rejected(world):
    with pytest.raises(ValueError, match="128 nodes requested from 100 points"):
        KittiOdometry(world, ["00"], **small(num_points=100, num_nodes1=128))
