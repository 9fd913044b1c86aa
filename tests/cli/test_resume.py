"""Interrupted `deepi2p fit` runs resume from last.ckpt, losing at most one interval, to the uninterrupted weights."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest
import torch

from tests.cli.helpers import fit_config, run_cli


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_killed_run_resumes_from_last_losing_at_most_one_interval(tiny_world, tmp_path, sig):
    interval = 2
    config = fit_config(tmp_path, tiny_world, every_n_steps=interval, max_steps=1000)
    process = run_cli(["fit", "--config", str(config)], tmp_path)
    checkpoints = tmp_path / "runs" / "csv" / "version_0" / "checkpoints"
    deadline = time.time() + 240
    # last.ckpt is written right after each step file: once step 6's file exists, last holds step >= 4
    while time.time() < deadline and not list(checkpoints.glob("step-step=6*.ckpt")):
        assert process.poll() is None, process.stdout.read()
        time.sleep(0.05)
    process.send_signal(sig)
    process.wait(timeout=60)
    saved = torch.load(checkpoints / "last.ckpt", map_location="cpu", weights_only=False)["global_step"]
    assert saved >= 4
    resumed = run_cli(
        ["fit", "--config", str(config), "--ckpt_path", "last", "--trainer.max_steps", str(saved + 2)], tmp_path
    )
    output, _ = resumed.communicate(timeout=240)
    assert resumed.returncode == 0, output
    assert "resuming from" in output
    final = torch.load(
        tmp_path / "runs" / "csv" / "version_1" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False
    )
    assert final["global_step"] == saved + 2
    log = (tmp_path / "runs" / "csv" / "version_1" / "metrics.csv").read_text().splitlines()
    first_step = int(log[1].split(",")[1])
    # the resumed run starts where the checkpoint was taken, not at 0
    assert saved <= first_step <= saved + interval


def test_finished_run_leaves_its_final_step_in_last(tiny_world, tmp_path):
    # 3 steps with step checkpoints every 2: Lightning's ModelCheckpoint leaves last.ckpt at step 2
    config = fit_config(tmp_path, tiny_world, every_n_steps=2, max_steps=3)
    process = run_cli(["fit", "--config", str(config)], tmp_path)
    output, _ = process.communicate(timeout=240)
    assert process.returncode == 0, output
    checkpoints = tmp_path / "runs" / "csv" / "version_0" / "checkpoints"
    assert sorted(path.name for path in checkpoints.iterdir()) == ["last.ckpt", "step-step=2.ckpt"]
    assert torch.load(checkpoints / "last.ckpt", map_location="cpu", weights_only=False)["global_step"] == 3
    assert torch.load(checkpoints / "step-step=2.ckpt", map_location="cpu", weights_only=False)["global_step"] == 2


@pytest.mark.slow
def test_killed_and_resumed_run_ends_with_the_weights_of_an_uninterrupted_run(tiny_world, tmp_path):
    # 6 training frames in batches of 2: 3 steps an epoch, a checkpoint at each
    # epoch's end; the killed run resumes from it and must redo the draws
    # (shuffle, augmentation) of the uninterrupted run exactly
    epoch, steps = 3, 9
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    for folder in (whole, killed):
        folder.mkdir()
    process = run_cli(
        ["fit", "--config", str(fit_config(whole, tiny_world, every_n_steps=epoch, max_steps=steps))], whole
    )
    output, _ = process.communicate(timeout=300)
    assert process.returncode == 0, output
    config = fit_config(killed, tiny_world, every_n_steps=epoch, max_steps=1000)
    process = run_cli(["fit", "--config", str(config)], killed)
    checkpoints = killed / "runs" / "csv" / "version_0" / "checkpoints"
    deadline = time.time() + 240
    # last.ckpt follows the step file: once both exist, last holds step 3 or 6
    while time.time() < deadline and not (
        list(checkpoints.glob(f"step-step={epoch}*.ckpt")) and (checkpoints / "last.ckpt").exists()
    ):
        assert process.poll() is None, process.stdout.read()
        time.sleep(0.05)
    time.sleep(0.2)
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=60)
    saved = torch.load(checkpoints / "last.ckpt", map_location="cpu", weights_only=False)["global_step"]
    assert saved in (epoch, 2 * epoch)
    resumed = run_cli(
        ["fit", "--config", str(config), "--ckpt_path", "last", "--trainer.max_steps", str(steps)], killed
    )
    output, _ = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, output

    def final(folder: Path) -> dict:
        # the newest last.ckpt: the resumed run writes its own version folder
        return torch.load(
            max((folder / "runs").rglob("last.ckpt"), key=lambda p: p.stat().st_mtime),
            map_location="cpu",
            weights_only=False,
        )

    a, b = final(whole), final(killed)
    assert a["global_step"] == b["global_step"] == steps
    assert a["state_dict"].keys() == b["state_dict"].keys()
    differ = [k for k in a["state_dict"] if not torch.equal(a["state_dict"][k], b["state_dict"][k])]
    assert not differ, differ
    moments = [
        (s["exp_avg"], t["exp_avg"])
        for s, t in zip(a["optimizer_states"][0]["state"].values(), b["optimizer_states"][0]["state"].values())
    ]
    assert all(torch.equal(s, t) for s, t in moments)
