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
import sys
import time
from pathlib import Path

from ..scoring import evaluate, format_table, trivial_baselines, write_outputs

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "synthetic.yaml"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="deepi2p demo", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--config", type=Path, default=DEFAULT_CONFIG, help="training config (default: configs/synthetic.yaml)"
    )
    parser.epilog = "Any other argument goes to `deepi2p fit`, e.g. --trainer.max_epochs 2."
    args, overrides = parser.parse_known_args(argv)
    if not args.config.is_file():
        parser.error(f"{args.config}: config file not found")

    from ..build import run_lightning_cli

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
    print(
        f"trivial answers: all-outside accuracy {base['all_outside_accuracy']:.2%} "
        f"(inside fraction {base['inside_fraction']:.2%}); success of the unperturbed pose "
        f"{base['identity_success_rate']:.1%}, of a random yaw in +-{base['random_yaw_range']:.2f} rad "
        f"{base['random_yaw_success_rate']:.1%}"
    )
    print(f"trained in {trained / 60:.1f} min, whole demo {(time.time() - start) / 60:.1f} min")
    print(
        f"run folder: {run_dir}  (metrics.json, per_sample.csv, histograms.png, classification.png, iterations.png, "
        "yaw_errors.png, accuracy_by_yaw.png, figures/, checkpoints/)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
