"""`deepi2p fit` end to end, then evaluate, test and predict; offline ImageNet weights; another config's checkpoint."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
import torch
import yaml

from deepi2p.cli import main
from tests.conftest import tiny_fit_args

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "configs"


def offline(monkeypatch, hub):
    """An empty torch hub cache and no network: a weights download fails at once."""
    from urllib.error import URLError

    def refuse(*args, **kwargs):
        raise URLError("offline (test)")

    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(hub))
    monkeypatch.setattr(torch.hub, "urlopen", refuse)


def test_fit_offline_without_imagenet_weights_says_where_to_put_them(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the config's loggers make runs/synthetic before the model fails
    offline(monkeypatch, tmp_path / "hub")
    encoder = "--model.init_args.image_encoder.init_args."
    code = main(
        [
            "fit",
            "--config",
            str(CONFIGS / "synthetic.yaml"),
            f"{encoder}arch",
            "resnet18",
            f"{encoder}pretrained",
            "true",
            "--trainer.default_root_dir",
            str(tmp_path / "runs"),
        ]
    )
    err = capsys.readouterr().err
    # one line from the encoder, not jsonargparse's dump of the whole config
    assert code == 2 and "deepi2p fit: error: could not download the ImageNet weights of resnet18" in err
    assert str(tmp_path / "hub" / "checkpoints" / "resnet18-f37072fd.pth") in err
    # (not "Traceback": run after other tests, Lightning's log handler may hold
    # an earlier test's closed stream and print a logging error here)
    assert "Does not validate against any of the Union subtypes" not in err and "During handling" not in err


@pytest.mark.slow
def test_fit_writes_logs_config_checkpoints_figures_then_evaluate(tiny_world, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    main(["fit", "--config", str(CONFIGS / "synthetic.yaml"), *tiny_fit_args(tiny_world, tmp_path / "runs")])
    run = tmp_path / "runs" / "synthetic" / "csv" / "version_0"
    log = (run / "metrics.csv").read_text()
    assert "train/loss" in log and "val/InverseProjectionCells2D/success" in log and "val/success" in log
    saved = yaml.safe_load((run / "config.yaml").read_text())
    assert saved["data"]["init_args"]["root"] == str(tiny_world)
    checkpoints = sorted(p.name for p in (run / "checkpoints").glob("*.ckpt"))
    assert "last.ckpt" in checkpoints and any(name.startswith("best-") for name in checkpoints)
    # the checkpoint keeps its solvers and how they validated: register's default
    saved = torch.load(run / "checkpoints" / "last.ckpt", weights_only=False)["deepi2p_solvers"]
    assert [e["name"] for e in saved] == ["InverseProjectionCells2D", "GridPnPSolver"]
    assert (
        all(0.0 <= e["val_success"] <= 1.0 for e in saved)
        and saved[0]["config"]["init_args"]["solver"]["init_args"]["grid_cells"] is True
    )
    frame = tiny_world / "sequences" / "00"
    assert (
        main(
            [
                "register",
                "--image",
                str(frame / "image_2" / "000000.png"),
                "--points",
                str(frame / "velodyne" / "000000.bin"),
                "--calib",
                str(frame / "calib.txt"),
                "--ckpt",
                str(run / "checkpoints" / "last.ckpt"),
                "--output",
                str(tmp_path / "reg"),
            ]
        )
        == 0
    )
    best = max(saved, key=lambda e: e["val_success"])["name"]  # the first on a tie
    assert f"solver: {best} (the checkpoint's best validated solver" in capsys.readouterr().out
    figures = sorted(p.name for p in (run / "figures").glob("*.png"))
    assert figures == ["epoch_000_classification.png", "epoch_000_histograms.png", "epoch_000_iterations.png"]

    out = tmp_path / "eval"
    code = main(
        [
            "evaluate",
            "--config",
            str(run / "config.yaml"),
            "--ckpt_path",
            str(run / "checkpoints" / "last.ckpt"),
            "--output",
            str(out),
            "--split",
            "test",
        ]
    )
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["solvers"]) == {"InverseProjectionCells2D", "GridPnPSolver"}
    for entry in metrics["solvers"].values():
        assert entry["n"] == 6
        assert {
            "rte_mean",
            "rte_std",
            "rte_median",
            "rre_mean",
            "rre_std",
            "rre_median",
            "rre_geodesic_mean",
            "success_rate",
        } <= set(entry)
    assert 0.0 <= metrics["frustum_accuracy"] <= 1.0
    assert (out / "per_sample.csv").read_text().count("\n") == 1 + 2 * 6
    figures = ("histograms.png", "classification.png", "iterations.png", "yaw_errors.png", "accuracy_by_yaw.png")
    assert all((out / name).stat().st_size > 1000 for name in figures)
    assert "InverseProjectionCells2D" in capsys.readouterr().out
    rows = list(csv.DictReader((out / "per_sample.csv").open()))
    # the pairs' frustum accuracies average to the split's (equal point counts)
    pairs = [r for r in rows if r["solver"] == "GridPnPSolver"]
    assert sum(float(r["frustum_accuracy"]) for r in pairs) / len(pairs) == pytest.approx(metrics["frustum_accuracy"])
    for r in rows:
        assert -180 <= float(r["yaw_error_deg"]) <= 180 and abs(float(r["true_yaw_deg"])) <= math.degrees(0.5) + 1e-6
        # each row's two poses give its RTE (tests/test_scoring.py recomputes every error from them)
        pred, truth = (
            torch.tensor([[float(r[f"{p}_{i}{j}"]) for j in range(4)] for i in range(4)], dtype=torch.float64)
            for p in ("G_pred", "G_gt")
        )
        assert float(r["rte"]) == pytest.approx(
            float(torch.linalg.solve(pred, truth)[:3, 3].norm()), rel=1e-5, abs=1e-6
        )
        if r["solver"] == "InverseProjectionCells2D":  # a 2D pose against a yaw-only truth: the whole rotation error
            assert abs(float(r["yaw_error_deg"])) == pytest.approx(float(r["rre_geodesic"]), abs=1e-3)

    # the same output folder again is refused, not overwritten
    assert (
        main(
            [
                "evaluate",
                "--config",
                str(run / "config.yaml"),
                "--ckpt_path",
                str(run / "checkpoints" / "last.ckpt"),
                "--output",
                str(out),
            ]
        )
        == 2
    )
    assert "exists" in capsys.readouterr().err

    # a config asking for ImageNet weights: the checkpoint's replace them, so an
    # offline machine evaluates without them
    offline(monkeypatch, tmp_path / "hub")
    assert (
        main(
            [
                "evaluate",
                "--config",
                str(run / "config.yaml"),
                "--ckpt_path",
                str(run / "checkpoints" / "last.ckpt"),
                "--model.init_args.image_encoder.init_args.arch",
                "resnet18",
                "--model.init_args.image_encoder.init_args.pretrained",
                "true",
                "--max_batches",
                "1",
                "--output",
                str(tmp_path / "eval_offline"),
            ]
        )
        == 2
    )  # resnet18 is not the run's encoder
    assert "does not fit the configured DeepI2P" in capsys.readouterr().err
    assert (
        main(
            [
                "evaluate",
                "--config",
                str(run / "config.yaml"),
                "--ckpt_path",
                str(run / "checkpoints" / "last.ckpt"),
                "--model.init_args.image_encoder.init_args.pretrained",
                "true",
                "--max_batches",
                "1",
                "--output",
                str(tmp_path / "eval_offline"),
            ]
        )
        == 0
    )
    capsys.readouterr()

    # metrics.json says whether the scored places are ones the weights trained on
    world = tiny_world.name
    assert metrics["places"] == {"scored": [f"{world}/02"], "trained": [f"{world}/00"], "shared_with_training": []}
    assert (
        main(
            [
                "evaluate",
                "--config",
                str(run / "config.yaml"),
                "--ckpt_path",
                str(run / "checkpoints" / "last.ckpt"),
                "--data.init_args.test_sequences",
                "[00]",
                "--max_batches",
                "1",
                "--output",
                str(tmp_path / "eval_seen"),
            ]
        )
        == 0
    )
    assert f"was trained on {world}/00, which the test split scores" in capsys.readouterr().err
    assert json.loads((tmp_path / "eval_seen" / "metrics.json").read_text())["places"]["shared_with_training"] == [
        f"{world}/00"
    ]
    with pytest.warns(UserWarning, match=f"trained on {world}/00, which the test split scores"):
        assert (
            main(
                [
                    "test",
                    "--config",
                    str(run / "config.yaml"),
                    "--ckpt_path",
                    str(run / "checkpoints" / "last.ckpt"),
                    "--data.init_args.test_sequences",
                    "[00]",
                    "--trainer.limit_test_batches",
                    "1",
                    "--trainer.logger",
                    "false",
                    "--trainer.default_root_dir",
                    str(tmp_path / "test_seen"),
                ]
            )
            == 0
        )
    capsys.readouterr()
    # a checkpoint written before the solving group (its settings' old names) is read as today's
    old = torch.load(run / "checkpoints" / "last.ckpt", weights_only=False)
    solving = old["hyper_parameters"].pop("solving")
    old["hyper_parameters"] |= {"solve_every_n_epochs": solving["every_n_epochs"], "max_solve_batches": 1}
    torch.save(old, tmp_path / "old.ckpt")
    test_old = ["test", "--config", str(run / "config.yaml"), "--ckpt_path", str(tmp_path / "old.ckpt")]
    test_old += ["--trainer.limit_test_batches", "1", "--trainer.logger", "false"]
    assert main([*test_old, "--trainer.default_root_dir", str(tmp_path / "test_old")]) == 0
    capsys.readouterr()

    # predict keeps its labels: one file per batch, with the points they label
    predicted = tmp_path / "predicted"
    assert (
        main(
            [
                "predict",
                "--config",
                str(run / "config.yaml"),
                "--ckpt_path",
                str(run / "checkpoints" / "last.ckpt"),
                "--trainer.limit_predict_batches",
                "2",
                "--trainer.logger",
                "false",
                "--trainer.default_root_dir",
                str(predicted),
            ]
        )
        == 0
    )
    assert f"wrote 2 batch file(s) of predictions to {predicted / 'predictions'}" in capsys.readouterr().out
    first = torch.load(predicted / "predictions" / "batch_00000.pt", weights_only=False)
    prob, cells = first["frustum_prob"], first["grid_pred"]
    assert prob.shape == cells.shape == first["points"].shape[:2] and ((prob >= 0) & (prob <= 1)).all()
    assert torch.equal(cells >= 0, prob > 0.5)
    # the saved points, pose and intrinsics belong together: they reproduce the data's labels
    from deepi2p.geometry import frustum_labels

    assert torch.equal(
        frustum_labels(first["points"], first["G_gt"], first["K"], (64, 256)), first["frustum_label"].bool()
    )
    assert len(first["sequence"]) == len(prob) and (predicted / "predictions" / "batch_00001.pt").is_file()
    # the same folder again: refused, the earlier files kept
    again_args = [
        "predict",
        "--config",
        str(run / "config.yaml"),
        "--ckpt_path",
        str(run / "checkpoints" / "last.ckpt"),
        "--trainer.limit_predict_batches",
        "1",
        "--trainer.logger",
        "false",
        "--trainer.default_root_dir",
        str(predicted),
    ]
    capsys.readouterr()
    assert main(again_args) == 2
    assert "2 prediction file(s) of an earlier run are there" in capsys.readouterr().err
    assert torch.equal(
        torch.load(predicted / "predictions" / "batch_00000.pt", weights_only=False)["frustum_prob"], prob
    )

    # without --config: the run's own config.yaml, beside the checkpoint's folder
    again = tmp_path / "eval_again"
    assert (
        main(
            [
                "evaluate",
                "--ckpt_path",
                str(run / "checkpoints" / "last.ckpt"),
                "--output",
                str(again),
                "--split",
                "test",
            ]
        )
        == 0
    )
    assert f"using the run's config {run / 'config.yaml'}" in capsys.readouterr().out
    repeated = json.loads((again / "metrics.json").read_text())
    # the same model, data and solvers as with the explicit config (only the timing differs)
    for name, entry in metrics["solvers"].items():
        assert (
            repeated["solvers"][name]["n"] == entry["n"]
            and repeated["solvers"][name]["success_rate"] == entry["success_rate"]
        )
        assert repeated["solvers"][name]["rte_mean"] == pytest.approx(entry["rte_mean"])


def test_a_checkpoint_of_another_config_is_named_before_loading(tmp_path, tiny_world, capsys, monkeypatch):
    # --ckpt_path last finds the newest last.ckpt below the run's folders, which may be another
    # config's (here: no attention): one line naming the file and the config it was trained with, not
    # load_state_dict's traceback, and nothing written for the new run. (An explicit path to a
    # `deepi2p fit` checkpoint takes the model config saved in it: Lightning's CLI does that.)
    monkeypatch.chdir(tmp_path)
    # run folders relative to tmp_path, as the config's CSV save_dir is, so the file is named one way
    base = ["--config", str(REPO / "configs" / "synthetic.yaml"), *tiny_fit_args(tiny_world, Path("runs"))]
    assert (
        main(
            [
                "fit",
                *base,
                "--model.init_args.fusion",
                "NoFusion",
                "--trainer.max_steps",
                "1",
                "--trainer.limit_val_batches",
                "0",
            ]
        )
        == 0
    )
    run = Path("runs", "synthetic", "csv", "version_0")
    ckpt = run / "checkpoints" / "last.ckpt"
    capsys.readouterr()
    for stage in ("fit", "validate"):
        assert main([stage, *base, "--ckpt_path", "last"]) == 2
        err = capsys.readouterr().err
        assert f"deepi2p {stage}: error: {ckpt}: checkpoint does not fit the configured DeepI2P" in err
        assert "missing (fusion.score1" in err and f"trained with {run / 'config.yaml'}" in err
        assert "Traceback" not in err
    assert sorted(path.name for path in run.parent.iterdir()) == ["version_0"]
