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


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory) -> Path:
    """A small synthetic world (3 sequences x 6 frames: train 00, val 01, test
    02) in the KITTI layout, generated once per test session by the project's
    own generator."""
    from deepi2p.synth import generate

    root = tmp_path_factory.mktemp("world") / "synthetic"
    generate(root, sequences=3, frames=6, seed=3, progress=False)
    return root


def tiny_fit_args(world: Path, run_dir: Path) -> list[str]:
    """`deepi2p fit` overrides that train configs/synthetic.yaml for a few steps on ``world``."""
    return [
        "--data.init_args.root", str(world),
        "--data.init_args.num_sequences", "3",
        "--data.init_args.num_points", "1024",
        "--data.init_args.batch_size", "2",
        "--data.init_args.num_workers", "0",
        "--trainer.max_epochs", "1",
        "--trainer.max_steps", "3",
        "--trainer.limit_val_batches", "1",
        "--trainer.check_val_every_n_epoch", "1",
        "--trainer.log_every_n_steps", "1",
        "--trainer.enable_progress_bar", "false",
        "--trainer.default_root_dir", str(run_dir),
        "--model.init_args.solve_every_n_epochs", "1",
    ]
