"""Reproducible runs: two-process DDP validation equals one process; the same seed, the same metrics."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deepi2p.cli import main
from tests.cli.helpers import fit_config, run_cli, val_metrics

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_two_process_ddp_validation_equals_one_process(tmp_path):
    # a trained model's own labels on a validation split of 5 pairs, which
    # two processes cannot split evenly: DistributedSampler would pad one
    # process with a repeated pair and count it twice, and a mean per process
    # averaged over processes would weigh 3 pairs like 2. One pair per batch,
    # so that every pair meets the network and the solver in the same batch
    # in both runs (batched float sums differ in the last bits with the batch)
    from deepi2p.synth import generate

    world = generate(tmp_path / "world", sequences=3, frames=5, seed=3, progress=False)
    train = tmp_path / "train"
    train.mkdir()
    # float32 throughout: CPU bf16 kernels round differently with the thread
    # count (2 in one process, 1 in each of two), and the configured
    # re-classification pass carries such a difference into the pose.
    # validate --ckpt_path takes the model's arguments from the checkpoint over
    # the command line (LightningCLI): solving every batch is set at training
    process = run_cli(
        [
            "fit",
            "--config",
            str(fit_config(train, world, every_n_steps=1000, max_steps=80)),
            "--trainer.limit_val_batches",
            "0",
            "--model.init_args.solving",
            "{max_batches: null}",
            "--model.init_args.schedule.lr",
            "0.005",
            "--trainer.precision",
            "32-true",
        ],
        train,
    )
    output, _ = process.communicate(timeout=300)
    assert process.returncode == 0, output
    (checkpoint,) = (train / "runs").rglob("last.ckpt")
    results = {}
    for devices in (1, 2):
        folder = tmp_path / f"devices{devices}"
        folder.mkdir()
        config = fit_config(folder, world, every_n_steps=1000, max_steps=0, batch_size=1)
        args = [
            "validate",
            "--config",
            str(config),
            "--ckpt_path",
            str(checkpoint),
            "--trainer.accelerator",
            "cpu",
            "--trainer.devices",
            str(devices),
            "--trainer.strategy",
            "ddp" if devices > 1 else "auto",
            "--trainer.limit_val_batches",
            "1.0",
            "--trainer.precision",
            "32-true",
        ]
        process = run_cli(args, folder)
        output, _ = process.communicate(timeout=300)
        assert process.returncode == 0, output
        results[devices] = val_metrics(folder / "runs")
    keys = set(results[1])
    assert {"val/loss", "val/frustum_acc", "val/frustum_iou", "val/grid_acc"} <= keys
    assert any("InverseProjection" in k for k in keys) and any("GridPnP" in k for k in keys)
    assert keys == set(results[2])
    # the labels are the model's: some points inside, not all
    assert 0 < results[1]["val/frustum_iou"] < 1
    differ = {
        key: (results[1][key], results[2][key])
        for key in sorted(keys)
        if results[2][key] != pytest.approx(results[1][key], rel=1e-5, abs=1e-6)
    }
    assert not differ, differ


@pytest.mark.slow
def test_same_seed_same_metrics_and_evaluate_is_deterministic(tiny_world, tmp_path):
    runs = []
    for name in ("a", "b"):
        folder = tmp_path / name
        folder.mkdir()
        config = fit_config(folder, tiny_world, every_n_steps=1000, max_steps=3)
        process = run_cli(["fit", "--config", str(config), "--trainer.val_check_interval", "3"], folder)
        output, _ = process.communicate(timeout=300)
        assert process.returncode == 0, output
        runs.append(val_metrics(folder / "runs"))
    assert runs[0] and runs[0] == runs[1]
    outputs = []
    for name in ("e1", "e2"):
        out = tmp_path / name
        assert (
            main(
                [
                    "evaluate",
                    "--config",
                    str(REPO / "configs" / "synthetic.yaml"),
                    "--oracle",
                    "true",
                    "--label_noise",
                    "0.05",
                    "--data.init_args.root",
                    str(tiny_world),
                    "--data.init_args.num_sequences",
                    "3",
                    "--data.init_args.num_workers",
                    "0",
                    "--data.init_args.preprocessing.num_points",
                    "2048",
                    "--output",
                    str(out),
                ]
            )
            == 0
        )
        metrics = json.loads((out / "metrics.json").read_text())
        outputs.append(dict(metrics["solvers"]))
        for entry in outputs[-1].values():
            entry.pop("time_per_frame")
    assert outputs[0] == outputs[1]
