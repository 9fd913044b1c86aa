import ipaddress
import os
import socket
from collections import Counter
from pathlib import Path

import pytest
import torch

os.environ.setdefault("WANDB_MODE", "disabled")


def _on_this_machine(host) -> bool:
    if host in (None, "", "localhost") or isinstance(host, bytes):
        return True
    try:
        return ipaddress.ip_address(str(host).split("%")[0]).is_loopback
    except ValueError:
        return False  # a host name elsewhere


class NetworkRefused(ConnectionRefusedError):
    """A test tried to reach another machine."""


@pytest.fixture(autouse=True, scope="session")
def no_network():
    """No test reaches the network: a connection to, or a name look-up of,
    anything but this machine (loopback, Unix sockets) raises
    :class:`NetworkRefused` at once, so a test that would download fails
    loudly instead of passing because the machine happens to be offline."""
    connect, connect_ex, getaddrinfo = socket.socket.connect, socket.socket.connect_ex, socket.getaddrinfo

    def check(address) -> None:
        host = address if isinstance(address, (str, bytes)) and not isinstance(address, tuple) else address[0]
        if isinstance(address, (str, bytes)):  # a Unix socket path
            return
        if not _on_this_machine(host):
            raise NetworkRefused(f"tests may not reach the network (connection to {address!r})")

    def guarded_connect(self, address):
        check(address)
        return connect(self, address)

    def guarded_connect_ex(self, address):
        check(address)
        return connect_ex(self, address)

    def guarded_getaddrinfo(host, *args, **kwargs):
        if not _on_this_machine(host.decode() if isinstance(host, bytes) else host):
            raise NetworkRefused(f"tests may not reach the network (name look-up of {host!r})")
        return getaddrinfo(host, *args, **kwargs)

    socket.socket.connect, socket.socket.connect_ex, socket.getaddrinfo = (
        guarded_connect,
        guarded_connect_ex,
        guarded_getaddrinfo,
    )
    yield
    socket.socket.connect, socket.socket.connect_ex, socket.getaddrinfo = connect, connect_ex, getaddrinfo


KITTI_SAMPLE = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti_real_sample"
KITTI_DEV = KITTI_SAMPLE.with_name("kitti_real_dev")
KITTI_RAW = KITTI_SAMPLE.with_name("kitti_raw_drive")


@pytest.fixture
def one_thread():
    """One torch thread for the test, then the previous count: a test that
    trains gets the same float sums whatever ran before it and whatever the
    machine's core count."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def shared_frames(root: Path, what: str, marker: str = "sequences/00/calib.txt") -> Path:
    """``root``, a folder of real KITTI frames in ../shared beside the checkout
    (holding the file ``marker``); skipped when it is missing, but a failure
    under CI, which runs every real-data test."""
    if not (root / marker).is_file():
        message = f"{what} not found at {root} (it lives in ../shared beside the checkout)"
        if os.environ.get("CI"):
            pytest.fail(f"{message}: CI runs every real-data test")
        pytest.skip(message)
    return root


# Fixtures of real data in ../shared: every test that uses one, directly or
# through another fixture, is marked `real_data` (pytest -m real_data).
REAL_DATA_FIXTURES: set[str] = set()


def real_data_fixture(function):
    """A session fixture that returns real data from ../shared (by
    :func:`shared_frames`, so CI fails where it is missing): the tests that use
    it are marked ``real_data`` and counted in the run's summary. A test that
    reads ../shared without such a fixture takes ``@pytest.mark.real_data``."""
    REAL_DATA_FIXTURES.add(function.__name__)
    return pytest.fixture(scope="session")(function)


def pytest_collection_modifyitems(items):
    for item in items:
        if REAL_DATA_FIXTURES.intersection(item.fixturenames):
            item.add_marker(pytest.mark.real_data)


def pytest_terminal_summary(terminalreporter, config):
    # Before pytest's own last line (CI reads that one): how many real-data
    # tests ran, so a run that skipped them all says so.
    if config.option.collectonly:
        return
    counts = {"passed": 0, "skipped": 0} | Counter(
        category
        for category, reports in terminalreporter.stats.items()
        if category
        for report in reports
        if "real_data" in getattr(report, "keywords", {})
    )
    terminalreporter.write_line("real-data tests: " + ", ".join(f"{n} {category}" for category, n in counts.items()))


@real_data_fixture
def kitti_sample() -> Path:
    """The shared eight real KITTI frames (../shared/data/kitti_real_sample)."""
    return shared_frames(KITTI_SAMPLE, "real KITTI sample")


@real_data_fixture
def kitti_dev() -> Path:
    """The shared 21 real KITTI frames of 20 places (../shared/data/kitti_real_dev):
    one sequence per place, no poses."""
    return shared_frames(KITTI_DEV, "real KITTI development frames")


@real_data_fixture
def kitti_raw_drive() -> Path:
    """The shared 51 real frames of KITTI raw drive 2011_09_26_drive_0009_sync
    in the raw release's layout, with oxts poses (../shared/data/kitti_raw_drive)."""
    return shared_frames(KITTI_RAW, "real KITTI raw drive", "2011_09_26/calib_cam_to_cam.txt")


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory) -> Path:
    """A small synthetic world (3 sequences x 6 frames: train 00, val 01, test
    02) in the KITTI layout, with depth maps, generated once per test session
    by the project's own generator."""
    from deepi2p.synth import generate

    root = tmp_path_factory.mktemp("world") / "synthetic"
    generate(root, sequences=3, frames=6, seed=3, progress=False, depth=True)
    return root


def tiny_fit_args(world: Path, run_dir: Path) -> list[str]:
    """`deepi2p fit` overrides that train configs/synthetic.yaml for a few steps on ``world``."""
    return [
        "--data.init_args.root",
        str(world),
        "--data.init_args.num_sequences",
        "3",
        "--data.init_args.preprocessing.num_points",
        "1024",
        "--data.init_args.batch_size",
        "2",
        "--data.init_args.num_workers",
        "0",
        "--trainer.max_epochs",
        "1",
        "--trainer.max_steps",
        "3",
        "--trainer.limit_val_batches",
        "1",
        "--trainer.check_val_every_n_epoch",
        "1",
        "--trainer.log_every_n_steps",
        "1",
        "--trainer.enable_progress_bar",
        "false",
        "--trainer.default_root_dir",
        str(run_dir),
        "--model.init_args.solving.every_n_epochs",
        "1",
    ]
