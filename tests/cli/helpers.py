"""What the CLI tests share: the synthetic config, a tiny checkpoint, register's arguments, fit runs in a subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch
import yaml

REPO = Path(__file__).resolve().parents[2]
SYNTHETIC = yaml.safe_load((REPO / "configs" / "synthetic.yaml").read_text())


def save_tiny_checkpoint(path: Path, solvers: tuple = (), metrics: dict | None = None) -> Path:
    """An untrained tiny DeepI2P saved as `deepi2p fit` saves it (its parts as
    LightningCLI gives them: configs, which the checkpoint keeps), with
    ``solvers`` and, as if a validation had logged them, ``metrics``."""
    from lightning.pytorch import Trainer

    from deepi2p.tasks import DeepI2P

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


def val_metrics(run_dir: Path) -> dict[str, float]:
    import csv

    (log,) = run_dir.rglob("metrics.csv")
    rows = list(csv.DictReader(log.open()))
    return {k: float(v) for row in rows for k, v in row.items() if k.startswith("val/") and v}
