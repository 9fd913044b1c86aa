"""The dataset tests' world: a hand-written KITTI-layout world of one sequence, free to damage."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.datasets.helpers import make_world


@pytest.fixture
def world(tmp_path) -> Path:
    return make_world(tmp_path / "kitti")
