"""``deepi2p evaluate``: the command line of :func:`deepi2p.scoring.evaluate`.

Takes the config files of ``deepi2p fit`` (their model, data and solvers) and
a checkpoint, a checkpoint alone (its run's config, else the settings it
carries), nothing (the shipped weights), or ``--oracle true`` to give the
solvers the ground-truth labels (optionally corrupted: ``--label_noise
0.05``); writes ``metrics.json``, ``per_sample.csv`` and the figures into
``--output`` (see :mod:`deepi2p.scoring`).
"""

from __future__ import annotations

import sys
from pathlib import Path

from jsonargparse import ArgumentParser

from ..build import (
    UserError,
    check_device,
    config_source,
    instantiate,
    model_and_data_part,
    model_data_parser,
    read_checkpoint,
    shipped_weights,
    with_model_and_data_configs,
)
from ..errors import user_error
from ..parsing import Parser, flag_value
from ..scoring import evaluate, format_table, place_record, trained_places_warning, write_outputs
from ..solvers import OracleLabels


def build_parser() -> ArgumentParser:
    parser = model_data_parser(
        Parser,
        prog="deepi2p evaluate",
        exit_on_error=True,
        description="Run the pose solvers on a split and write metrics.json, per_sample.csv and figures.",
    )
    parser.add_argument(
        "--ckpt_path", type=str | None, default=None, help="checkpoint of `deepi2p fit` (default: the shipped weights)"
    )
    parser.add_argument("--oracle", type=bool, default=False, help="give the solvers the ground-truth labels")
    parser.add_argument(
        "--label_noise", type=float, default=0.0, help="with --oracle: flip each label with this probability"
    )
    parser.add_argument(
        "--boundary_noise",
        type=float,
        default=0.0,
        help="with --oracle: flip (p=0.5) labels within this many m of the frustum boundary",
    )
    parser.add_argument("--split", type=str, default="test", help="val or test")
    parser.add_argument("--max_batches", type=int | None, default=None, help="evaluate only this many batches")
    parser.add_argument("--device", type=str, default="cpu", help="cpu, cuda, cuda:1, ...")
    parser.add_argument("--output", type=str, default="runs/evaluate", help="folder for metrics.json, CSV and figures")
    parser.add_argument("--overwrite", type=bool, default=False, help="replace an earlier evaluation in --output")
    return parser


def with_config(argv: list[str]) -> list[str]:
    """``argv`` with a config: its own (each file's model and data), else the
    checkpoint's (the shipped weights' when neither a checkpoint nor
    ``--oracle`` is given), first, so the command line still overrides it."""
    if any(a.split("=")[0] in ("--config", "--model", "--data", "-h", "--help", "--print_config") for a in argv):
        return with_model_and_data_configs(argv)
    ckpt_path = flag_value(argv, "--ckpt_path")
    if ckpt_path is None and flag_value(argv, "--oracle") in (None, "false", "False"):
        ckpt_path = shipped_weights()
        print(f"deepi2p evaluate: no --ckpt_path: the shipped weights {ckpt_path}")
        argv = ["--ckpt_path", ckpt_path, *argv]
    if ckpt_path is None:
        raise UserError("give --config CONFIG (the config of `deepi2p fit`) with --oracle true")
    config, source = config_source(ckpt_path, flag_value(argv, "--data.init_args.root"))
    print(f"deepi2p evaluate: using {source}")
    return ["--config", model_and_data_part(config), *argv]


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        cfg = parser.parse_args(with_config(argv))
        output = Path(cfg.output)
        if (output / "metrics.json").exists() and not cfg.overwrite:
            raise UserError(f"{output / 'metrics.json'} exists: choose another --output or pass --overwrite true")
        check_device(cfg.device)
        if cfg.ckpt_path is None and not cfg.oracle:
            raise UserError(
                "give --ckpt_path CHECKPOINT, or --oracle true to evaluate the solvers on ground-truth labels"
            )
        # oracle labels need no network weights, ImageNet's included
        model, datamodule = instantiate(parser, cfg, cfg.ckpt_path, pretrained=False if cfg.oracle else None)
        labels = OracleLabels(cfg.label_noise, cfg.boundary_noise) if cfg.oracle else None
        summary, rows, first = evaluate(model, datamodule, cfg.split, cfg.max_batches, cfg.device, labels)
        summary.update(
            checkpoint=cfg.ckpt_path, oracle=cfg.oracle, label_noise=cfg.label_noise, boundary_noise=cfg.boundary_noise
        )
        summary["places"] = place_record(
            datamodule, cfg.split, read_checkpoint(cfg.ckpt_path) if cfg.ckpt_path else None
        )
        warning = trained_places_warning(summary["places"], cfg.ckpt_path, cfg.split)
        if warning:
            print(f"deepi2p evaluate: warning: {warning}", file=sys.stderr)
        write_outputs(output, summary, rows, first)
    except Exception as error:
        line = user_error(error)
        if line is None:
            raise
        print(f"deepi2p evaluate: error: {line}", file=sys.stderr)
        return 2
    print(format_table(summary))
    print(
        f"wrote {output / 'metrics.json'}, per_sample.csv, histograms.png, classification.png, iterations.png, "
        "yaw_errors.png, accuracy_by_yaw.png"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
