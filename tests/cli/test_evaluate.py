"""`deepi2p evaluate`: oracle labels, usage errors, failed solves, devices, a checkpoint of another model."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import torch

from deepi2p.cli import main

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "configs"


def test_evaluate_oracle_labels_register_the_pose(tiny_world, tmp_path, capsys):
    out = tmp_path / "oracle"
    args = [
        "evaluate",
        "--config",
        str(CONFIGS / "synthetic.yaml"),
        "--oracle",
        "true",
        "--output",
        str(out),
        "--data.init_args.root",
        str(tiny_world),
        "--data.init_args.num_sequences",
        "3",
        "--data.init_args.num_workers",
        "0",
        "--data.init_args.preprocessing.num_points",
        "4096",
    ]
    assert main(args) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frustum_accuracy"] == 1.0 and metrics["oracle"] is True
    # exact labels: the 2D inverse projection finds the pose of (nearly) every pair
    assert metrics["solvers"]["InverseProjectionCells2D"]["success_rate"] >= 5 / 6


def test_evaluate_without_checkpoint_or_oracle_is_a_usage_error(tmp_path, capsys):
    code = main(["evaluate", "--config", str(CONFIGS / "synthetic.yaml"), "--output", str(tmp_path / "x")])
    assert code == 2
    assert "--ckpt_path" in capsys.readouterr().err
    # a checkpoint outside a run folder and no --config: its own settings, or say what is missing
    (tmp_path / "loose.ckpt").write_bytes(b"")
    assert main(["evaluate", "--ckpt_path", str(tmp_path / "loose.ckpt"), "--output", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "not a readable checkpoint" in err and "loose.ckpt" in err
    torch.save({"state_dict": {}}, tmp_path / "bare.ckpt")
    assert main(["evaluate", "--ckpt_path", str(tmp_path / "bare.ckpt"), "--output", str(tmp_path / "x")]) == 2
    assert "give --config" in capsys.readouterr().err


def test_a_failed_solve_is_never_counted_as_a_success(kitti_sample, tmp_path, capsys):
    # 8 points a scan: every solver fails, and with no perturbation the pose it
    # falls back to (the identity) is the true one; still 0% success
    out = tmp_path / "failed"
    args = [
        "evaluate",
        "--config",
        str(CONFIGS / "kitti.yaml"),
        "--oracle",
        "true",
        "--output",
        str(out),
        "--data.init_args.root",
        str(kitti_sample),
        "--data.init_args.pairing",
        "same_frame",
        "--data.init_args.test_sequences",
        "[00]",
        "--data.init_args.cameras",
        "[2]",
        "--data.init_args.num_workers",
        "0",
        "--data.init_args.augmentation.rotation_range",
        "[0,0,0]",
        "--data.init_args.augmentation.translation_range",
        "[0,0,0]",
        "--data.init_args.preprocessing.num_points",
        "8",
        "--data.init_args.preprocessing.num_nodes1",
        "4",
        "--data.init_args.preprocessing.num_nodes2",
        "2",
    ]
    assert main(args) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert len(metrics["solvers"]) == 3
    for name, entry in metrics["solvers"].items():
        assert entry["rte_median"] < 1e-3, name  # the identity: the true pose
        assert entry["success_rate"] == 0.0 and entry["failure_rate"] == 1.0, name
    rows = list(csv.DictReader((out / "per_sample.csv").open()))
    assert rows and not any(row["success"] == "True" and row["solver_success"] == "False" for row in rows)
    assert "100.0%" in capsys.readouterr().out


def test_evaluate_names_a_device_it_cannot_use(tmp_path, capsys):
    # before any data or model is built: one line naming the flag
    code = main(
        [
            "evaluate",
            "--config",
            str(CONFIGS / "synthetic.yaml"),
            "--oracle",
            "true",
            "--device",
            "gpu",
            "--output",
            str(tmp_path / "x"),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and "--device gpu: not a torch device" in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()


def test_evaluate_rejects_a_checkpoint_of_another_model(tmp_path, tiny_world, capsys):
    from deepi2p.models import ResNetEncoder, SONetEncoder
    from deepi2p.tasks import DirectRegression

    other = DirectRegression(
        SONetEncoder(num_nodes=(16, 8), channels=(8, 16, 32)), ResNetEncoder("resnet18", channels=(8, 16, 32))
    )
    ckpt = tmp_path / "other.ckpt"
    torch.save({"state_dict": other.state_dict()}, ckpt)
    args = [
        "evaluate",
        "--config",
        str(REPO / "configs" / "synthetic.yaml"),
        "--ckpt_path",
        str(ckpt),
        "--data.init_args.root",
        str(tiny_world),
        "--output",
        str(tmp_path / "out"),
    ]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "does not fit the configured DeepI2P" in err and "Traceback" not in err
    (tmp_path / "corrupt.ckpt").write_bytes(b"not a checkpoint")
    args[4] = str(tmp_path / "corrupt.ckpt")
    assert main(args) == 2
    assert "not a readable checkpoint" in capsys.readouterr().err


def test_evaluate_keeps_an_earlier_evaluation_unless_told(tmp_path, capsys):
    # refused before any data or model is built, by the command and by the writer alike
    import pytest

    from deepi2p.errors import UserError
    from deepi2p.scoring import EvaluationWriter

    (tmp_path / "metrics.json").write_text("{}")
    args = ["evaluate", "--config", str(CONFIGS / "synthetic.yaml"), "--oracle", "true", "--output", str(tmp_path)]
    assert main(args) == 2
    assert "metrics.json exists: choose another --output or pass --overwrite true" in capsys.readouterr().err
    assert (tmp_path / "metrics.json").read_text() == "{}"
    with pytest.raises(UserError, match="metrics.json exists"):
        EvaluationWriter(str(tmp_path))
    assert EvaluationWriter(str(tmp_path), overwrite=True).output == tmp_path
