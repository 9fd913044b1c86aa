"""``deepi2p demo`` (what ``make demo`` runs): the whole pipeline on the
synthetic world, on a CPU, with nothing downloaded.

1. generates the synthetic world when absent (``SyntheticDataModule``),
2. trains ``configs/synthetic.yaml`` (``deepi2p fit``),
3. saves the final weights (``checkpoints/final.ckpt``), evaluates them with
   every solver on the test split and writes ``metrics.json`` (the ``deepi2p evaluate`` format), ``per_sample.csv``
   and the figures into the run folder,
4. prints the RTE / RRE table next to two trivial answers: the all-outside
   classifier and a random-yaw guess.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

from .evaluate import evaluate, format_table, write_outputs
from .geometry import random_yaw_pose, registration_errors, registration_success

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "synthetic.yaml"


def trivial_baselines(datamodule, split: str = "test", seed: int = 0) -> dict:
    """What a model that learned nothing scores on ``split``: the accuracy of
    labelling every point outside, and the success rates of two guessed poses:
    the unperturbed one (identity: what the augmentation is centred on) and a
    random yaw drawn from the augmentation's own yaw range."""
    loader = datamodule.test_dataloader() if split == "test" else datamodule.val_dataloader()
    yaw_range = float(getattr(datamodule, "options", {}).get("rotation_range", (0.0, math.pi, 0.0))[1])
    generator = torch.Generator().manual_seed(seed)
    outside = total = pairs = 0
    successes = {"identity": 0, "random_yaw": 0}
    for batch in loader:
        labels = batch["frustum_label"].bool()
        outside += int((~labels).sum())
        total += labels.numel()
        guesses = {
            "identity": torch.eye(4).expand(len(labels), 4, 4),
            "random_yaw": random_yaw_pose(len(labels), yaw_range, (0.0, 0.0, 0.0), generator=generator),
        }
        for name, guess in guesses.items():
            errors = registration_errors(guess, batch["G_gt"])
            successes[name] += int(registration_success(errors["rte"], errors["rre"]).sum())
        pairs += len(labels)
    return {
        "all_outside_accuracy": outside / max(total, 1),
        "inside_fraction": 1 - outside / max(total, 1),
        "identity_success_rate": successes["identity"] / max(pairs, 1),
        "random_yaw_success_rate": successes["random_yaw"] / max(pairs, 1),
        "random_yaw_range": yaw_range,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="deepi2p demo", description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="training config (default: configs/synthetic.yaml)")
    parser.epilog = "Any other argument goes to `deepi2p fit`, e.g. --trainer.max_epochs 2."
    args, overrides = parser.parse_known_args(argv)
    if not args.config.is_file():
        parser.error(f"{args.config}: config file not found")

    from .lightning_cli import run_lightning_cli

    # (the config's bf16-mixed falls back to 32-true on a CPU without native bf16: DeepI2PTrainer)
    start = time.time()
    cli = run_lightning_cli(["fit", "--config", str(args.config), *overrides])
    trainer, model, datamodule = cli.trainer, cli.model, cli.datamodule
    run_dir = Path(trainer.log_dir)
    trained = time.time() - start

    # The final weights, chosen by no metric (validation picks configs, the
    # test sequence only scores them); last.ckpt is written every N steps and
    # can lag the final step, so the weights evaluated here are saved as final.ckpt.
    final = run_dir / "checkpoints" / "final.ckpt"
    trainer.save_checkpoint(final)
    summary, rows, first = evaluate(model, datamodule, "test")
    summary["checkpoint"] = str(final)
    summary["sequences"] = getattr(datamodule, "sequences", None)
    summary["baselines"] = trivial_baselines(datamodule)
    write_outputs(run_dir, summary, rows, first)
    print()
    print(format_table(summary))
    base = summary["baselines"]
    print(f"trivial answers: all-outside accuracy {base['all_outside_accuracy']:.2%} "
          f"(inside fraction {base['inside_fraction']:.2%}); success of the unperturbed pose "
          f"{base['identity_success_rate']:.1%}, of a random yaw in +-{base['random_yaw_range']:.2f} rad "
          f"{base['random_yaw_success_rate']:.1%}")
    print(f"trained in {trained / 60:.1f} min, whole demo {(time.time() - start) / 60:.1f} min")
    print(f"run folder: {run_dir}  (metrics.json, per_sample.csv, histograms.png, classification.png, iterations.png, yaw_errors.png, accuracy_by_yaw.png, figures/, checkpoints/)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
