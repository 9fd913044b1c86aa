"""The file readers raise only a DatasetError naming the file; a loader worker's error is unwrapped to one line."""

from __future__ import annotations

from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from deepi2p.datasets import read_calib, read_poses, read_velodyne
from deepi2p.datasets.single import read_points
from deepi2p.errors import DatasetError
from deepi2p.files import read_image


def test_error_message_unwraps_a_loader_workers_error():
    from deepi2p.errors import error_message

    wrapped = DatasetError(
        "Caught DatasetError in DataLoader worker process 0.\nOriginal Traceback (most recent call last):\n"
        '  File "x.py", line 1, in f\n    raise DatasetError(...)\n'
        "deepi2p.datasets.kitti_io.DatasetError: /data/00/velodyne/000000.bin: truncated\n"
    )
    assert error_message(wrapped) == "/data/00/velodyne/000000.bin: truncated"
    assert error_message(DatasetError("/a.png: unreadable image")) == "/a.png: unreadable image"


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
