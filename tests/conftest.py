import os
from pathlib import Path

import pytest

os.environ.setdefault("WANDB_MODE", "disabled")

KITTI_SAMPLE = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti_real_sample"


@pytest.fixture(scope="session")
def kitti_sample() -> Path:
    """The shared eight real KITTI frames (../shared/data/kitti_real_sample)."""
    if not (KITTI_SAMPLE / "sequences" / "00" / "calib.txt").is_file():
        pytest.skip(f"real KITTI sample not found at {KITTI_SAMPLE} (it lives in ../shared beside the checkout)")
    return KITTI_SAMPLE
