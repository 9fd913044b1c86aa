"""Table 1's depth baseline as a LightningModule: its network learns the depth, its config trains and scores."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch

from deepi2p.datasets import KittiOdometry, Preprocessing
from deepi2p.models import DepthNet
from deepi2p.models.depth import depth_errors
from deepi2p.tasks import MonoDepthRegistration

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def test_the_depth_network_learns_the_ray_cast_depth(tiny_world, one_thread):
    # 60 steps: at 30 the error sits at 0.24-0.26 depending on the CPU's
    # kernels (AVX2 or AVX-512) and the thread count; at 60 it is 0.10-0.14 on both
    tiny = Preprocessing(
        num_points=256, image_size=(32, 128), crop_top=50, image_scale=0.125, num_nodes1=0, num_nodes2=0
    )
    dataset = KittiOdometry(
        tiny_world, ["00"], split="val", pairing="same_frame", cameras=[2], preprocessing=tiny, depth=True
    )
    batch = torch.utils.data.default_collate([dataset[i] for i in range(4)])
    torch.manual_seed(0)
    model = MonoDepthRegistration(DepthNet(decoder_channels=(8, 16, 32, 64, 128)), registrations=[])
    optimiser = torch.optim.Adam(model.parameters(), lr=2e-3)
    before = depth_errors(model(batch).detach(), batch["depth"], 80.0)["abs_rel"].mean()
    for _ in range(60):
        loss = model.training_losses(model(batch), batch)["loss"]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    model.eval()
    after = depth_errors(model(batch).detach(), batch["depth"], 80.0)["abs_rel"].mean()
    assert after < 0.25 and after < 0.5 * before


@pytest.mark.slow
def test_monodepth_config_trains_and_evaluate_scores_both_registrations(tiny_world, tmp_path, capsys):
    from deepi2p.cli import main

    runs = tmp_path / "runs"
    configs = ["--config", str(CONFIGS / "synthetic_paper.yaml"), "--config", str(CONFIGS / "monodepth.yaml")]
    data = [
        "--data.init_args.root",
        str(tiny_world),
        "--data.init_args.num_sequences",
        "3",
        "--data.init_args.preprocessing.num_points",
        "1024",
        "--data.init_args.batch_size",
        "2",
        "--data.init_args.num_workers",
        "0",
    ]
    main(
        [
            "fit",
            *configs,
            *data,
            "--trainer.max_steps",
            "3",
            "--trainer.limit_val_batches",
            "1",
            "--trainer.check_val_every_n_epoch",
            "1",
            "--trainer.enable_progress_bar",
            "false",
            "--trainer.default_root_dir",
            str(runs),
            "--trainer.logger",
            "false",
        ]
    )
    ckpt = next(runs.rglob("last.ckpt"))
    out = tmp_path / "eval"
    assert main(["evaluate", *configs, *data, "--ckpt_path", str(ckpt), "--output", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["solvers"]) == {"GT-ICP", "ISS+FPFH-RANSAC"}
    assert metrics["solvers"]["GT-ICP"]["n"] == 6  # the test sequence's six frames
    # the logged depth error is the checkpoint's on the test split, image by image
    from deepi2p.build import build

    built = build(*configs[1::2], overrides=data, ckpt_path=str(ckpt))
    built.data.setup("test")
    with torch.no_grad():
        per_image = torch.cat(
            [
                depth_errors(built.model.eval()(batch), batch["depth"], built.model.eval_max_depth)["abs_rel"]
                for batch in built.data.test_dataloader()
            ]
        )
    assert metrics["logged"]["test/depth_abs_rel"] == pytest.approx(float(per_image.mean()), rel=1e-4)
    # and the per-pair rows are the summary's pairs
    with (out / "per_sample.csv").open() as file:
        rows = [row for row in csv.DictReader(file) if row["solver"] == "GT-ICP"]
    assert len(rows) == 6
    assert metrics["solvers"]["GT-ICP"]["rte_mean"] == pytest.approx(sum(float(r["rte"]) for r in rows) / 6, rel=1e-5)
