"""The package as pip builds it from this checkout: the wheel holds the shipped weights as package data."""

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import deepi2p
from deepi2p.files import SHIPPED_WEIGHTS

REPO = Path(__file__).resolve().parents[1]


def test_the_wheel_holds_the_shipped_weights(tmp_path):
    # A copy of what setuptools builds from, so the checkout gets no build/ or
    # egg-info; offline (--no-index) with this environment's setuptools.
    source = tmp_path / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source)
    shutil.copytree(REPO / "deepi2p", source / "deepi2p", ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "-q",
            "-w",
            str(tmp_path / "dist"),
            str(source),
        ],
        check=True,
    )
    (wheel,) = (tmp_path / "dist").glob("deepi2p-*.whl")
    # the name SHIPPED_WEIGHTS reads, relative to the folder the package is installed in
    member = SHIPPED_WEIGHTS.relative_to(Path(deepi2p.__file__).resolve().parents[1]).as_posix()
    with zipfile.ZipFile(wheel) as archive:
        assert member in archive.namelist()
        assert archive.read(member) == (REPO / member).read_bytes()
