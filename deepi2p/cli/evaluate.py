"""``deepi2p evaluate``: a test run of a model through its own test loop
with an :class:`~deepi2p.scoring.EvaluationWriter`, which writes
``metrics.json``, ``per_sample.csv`` and the figures into ``--output``.

The model and data are those of the config files of ``deepi2p fit`` (their
``model`` and ``data``), else of the checkpoint (its run's config, else the
settings it carries), else of the shipped weights; the flags are parsed with
them by LightningCLI's parser (:func:`deepi2p.build.built_cli`): ``--oracle
true`` (``--label_noise``, ``--boundary_noise``) is the model's
``solving.oracle`` setting, ``--device`` and ``--max_batches`` the trainer's.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Literal

from ..build import (
    UserError,
    built_cli,
    config_source,
    load_checkpoint,
    model_and_data_part,
    with_model_and_data_configs,
    without_imagenet_weights,
)
from ..errors import user_error
from ..files import shipped_weights
from ..parsing import flag_value
from ..scoring import EvaluationWriter, evaluate, format_table, place_record, trained_places_warning
from ..trainer import check_device


def options(parser) -> None:
    """evaluate's own flags, beside the model, data and trainer of LightningCLI's parser."""
    parser.prog = "deepi2p evaluate"
    parser.description = "Run the pose solvers on a split and write metrics.json, per_sample.csv and figures."
    add = parser.add_argument
    add("--ckpt_path", type=str | None, default=None, help="checkpoint of `deepi2p fit` (default: the shipped weights)")
    add("--oracle", type=bool, default=False, help="give the solvers the ground-truth labels")
    add("--label_noise", type=float, default=0.0, help="with --oracle: flip each label with this probability")
    add(
        "--boundary_noise",
        type=float,
        default=0.0,
        help="with --oracle: flip (p=0.5) labels this near the boundary (m)",
    )
    add("--split", type=Literal["val", "test"], default="test", help="the split scored")
    add("--max_batches", type=int | None, default=None, help="evaluate only this many batches")
    add("--device", type=str, default="cpu", help="cpu, cuda, cuda:1, ...")
    add("--output", type=str, default="runs/evaluate", help="folder for metrics.json, CSV and figures")
    add("--overwrite", type=bool, default=False, help="replace an earlier evaluation in --output")


def settings(config) -> None:
    """The flags as the settings they are, checked before anything is built."""
    EvaluationWriter.check_output(config.output, config.overwrite)
    device = check_device(config.device)
    if config.ckpt_path is None and not config.oracle:
        raise UserError("give --ckpt_path CHECKPOINT, or --oracle true to evaluate the solvers on ground-truth labels")
    # oracle labels and a checkpoint's weights need no ImageNet weights
    without_imagenet_weights(config)
    if config.oracle:
        if "model.init_args.solving" not in config:
            raise UserError(f"--oracle: {config.model.class_path} takes no labels (it has no solving.oracle)")
        oracle = {"flip_rate": config.label_noise, "boundary_distance": config.boundary_noise}
        config["model.init_args.solving.oracle"] = oracle
    config["trainer.accelerator"] = {"cuda": "gpu"}.get(device.type, device.type)
    config["trainer.devices"] = [device.index] if device.index is not None else 1
    if config.max_batches is not None:
        config["trainer.limit_test_batches"] = config.max_batches


def with_config(argv: list[str]) -> list[str]:
    """``argv`` with its config files' model and data parts, or, given none,
    the checkpoint's (the shipped weights' when neither a checkpoint nor
    ``--oracle`` is given) first, so the command line still overrides it."""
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
    try:
        cli = built_cli(with_config(argv), adjust=settings, options=options)
        cfg = cli.config
        checkpoint = None if cfg.ckpt_path is None else load_checkpoint(cli.model, cfg.ckpt_path)
        places = place_record(cli.datamodule, cfg.split, checkpoint)
        warning = trained_places_warning(places, cfg.ckpt_path, cfg.split)
        if warning:
            print(f"deepi2p evaluate: warning: {warning}", file=sys.stderr)
        extra = {"checkpoint": cfg.ckpt_path, "oracle": cfg.oracle, "label_noise": cfg.label_noise}
        extra |= {"boundary_noise": cfg.boundary_noise, "places": places}
        writer = EvaluationWriter(cfg.output, cfg.overwrite, cfg.split, extra)
        summary, _, _ = evaluate(cli.model, cli.datamodule, cfg.split, trainer=cli.trainer, writer=writer)
    except Exception as error:
        line = user_error(error)
        if line is None:
            raise
        print(f"deepi2p evaluate: error: {line}", file=sys.stderr)
        return 2
    print(format_table(summary))
    print(
        f"wrote {Path(cfg.output) / 'metrics.json'}, per_sample.csv, histograms.png, classification.png, "
        "iterations.png, yaw_errors.png, accuracy_by_yaw.png"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
