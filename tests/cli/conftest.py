"""The CLI tests' tiny checkpoint, saved as `deepi2p fit` saves one."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.cli.helpers import save_tiny_checkpoint


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    return save_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.ckpt")
