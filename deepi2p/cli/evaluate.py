"""``deepi2p evaluate``: the command line of :func:`deepi2p.evaluate.evaluate`.

Takes the same config files as ``deepi2p fit`` (model, data, solvers) and a
checkpoint, or ``--oracle true`` to give the solvers the ground-truth labels
(optionally corrupted: ``--label_noise 0.05``); writes ``metrics.json``,
``per_sample.csv`` and the figures into ``--output`` (see
:mod:`deepi2p.evaluate`).
"""

from __future__ import annotations

import sys
from pathlib import Path

import yaml

from jsonargparse import ActionConfigFile, ArgumentParser
from lightning.pytorch import LightningDataModule, LightningModule

from ..datasets.kitti_io import DatasetError, error_message, find_cause
from ..solvers import OracleLabels
from ..evaluate import (
    UserError,
    check_device,
    checkpoint_config,
    evaluate,
    format_table,
    load_checkpoint,
    read_checkpoint,
    run_config,
    shipped_weights,
    write_outputs,
)
from .errors import Parser


def build_parser() -> ArgumentParser:
    from .. import datasets, models, solvers  # noqa: F401  (short class names in configs)

    parser = Parser(
        prog="deepi2p evaluate",
        description="Run the pose solvers on a split and write metrics.json, per_sample.csv and figures.",
        exit_on_error=True,
    )
    parser.add_argument("--config", action=ActionConfigFile, help="config file(s) of `deepi2p fit` (default: the config.yaml that fit saved in the checkpoint's run folder)")
    parser.add_subclass_arguments(LightningModule, "model", required=True, help="the model (and its solvers)")
    parser.add_subclass_arguments(LightningDataModule, "data", required=True, help="the data module")
    # keys of a `deepi2p fit` config (and of the config.yaml a run saves) that evaluation does not use
    for key in ("trainer", "optimizer", "lr_scheduler"):
        parser.add_argument(f"--{key}", type=dict | None, default=None, help="accepted from fit configs; unused here")
    parser.add_argument("--seed_everything", type=int | bool | None, default=None, help="accepted from fit configs")
    parser.add_argument("--weights_only", type=bool | None, default=None, help="accepted from fit configs")
    parser.add_argument("--ckpt_path", type=str | None, default=None, help="checkpoint of `deepi2p fit`")
    parser.add_argument("--oracle", type=bool, default=False, help="give the solvers the ground-truth labels")
    parser.add_argument("--label_noise", type=float, default=0.0, help="with --oracle: flip each label with this probability")
    parser.add_argument("--boundary_noise", type=float, default=0.0, help="with --oracle: flip (p=0.5) labels within this many m of the frustum boundary")
    parser.add_argument("--split", type=str, default="test", help="val or test")
    parser.add_argument("--max_batches", type=int | None, default=None, help="evaluate only this many batches")
    parser.add_argument("--device", type=str, default="cpu", help="cpu, cuda, cuda:1, ...")
    parser.add_argument("--output", type=str, default="runs/evaluate", help="folder for metrics.json, CSV and figures")
    parser.add_argument("--overwrite", type=bool, default=False, help="replace an earlier evaluation in --output")
    return parser


def _flag(argv: list[str], name: str) -> str | None:
    """The value of ``name`` in ``argv`` (``--name V`` or ``--name=V``; the last wins)."""
    value = None
    for i, arg in enumerate(argv):
        if arg == name and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(name + "="):
            value = arg.split("=", 1)[1]
    return value


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not any(a.split("=")[0] in ("--config", "--model", "--data", "-h", "--help", "--print_config") for a in argv):
        ckpt_path = _flag(argv, "--ckpt_path")
        try:
            if ckpt_path is None and _flag(argv, "--oracle") in (None, "false", "False"):
                ckpt_path = shipped_weights()
                print(f"deepi2p evaluate: no --ckpt_path: the shipped weights {ckpt_path}")
                argv = ["--ckpt_path", ckpt_path, *argv]
            saved = run_config(ckpt_path) if ckpt_path else None
            if saved is not None:
                print(f"deepi2p evaluate: using the run's config {saved}")
                config = str(saved)
            elif ckpt_path is not None:
                # the settings the checkpoint carries; a real folder is read as KITTI
                settings = checkpoint_config(read_checkpoint(ckpt_path), _flag(argv, "--data.init_args.root"))
                config = yaml.safe_dump(settings)
            else:
                raise UserError("give --config CONFIG (the config of `deepi2p fit`) with --oracle true")
        except UserError as error:
            print(f"deepi2p evaluate: error: {error}", file=sys.stderr)
            return 2
        # the config first, so the command line still overrides it
        argv = ["--config", config, *argv]
    cfg = parser.parse_args(argv)
    output = Path(cfg.output)
    if cfg.ckpt_path is not None or cfg.oracle:
        # the checkpoint's weights replace the ImageNet ones (and oracle labels
        # need none): an evaluation machine, often offline, need not fetch them
        for key, value in (("pretrained", False), ("weights_path", None)):
            if f"model.init_args.image_encoder.init_args.{key}" in cfg:
                cfg[f"model.init_args.image_encoder.init_args.{key}"] = value
    try:
        if (output / "metrics.json").exists() and not cfg.overwrite:
            raise UserError(f"{output / 'metrics.json'} exists: choose another --output or pass --overwrite true")
        check_device(cfg.device)
        if cfg.ckpt_path is None and not cfg.oracle:
            raise UserError("give --ckpt_path CHECKPOINT, or --oracle true to evaluate the solvers on ground-truth labels")
        objects = parser.instantiate(cfg)
        model, datamodule = objects.model, objects.data
        if not hasattr(model, "solve"):
            raise UserError(f"{type(model).__name__} has no solve hook: it cannot be evaluated")
        if cfg.ckpt_path is not None:
            load_checkpoint(model, cfg.ckpt_path)
        labels = OracleLabels(cfg.label_noise, cfg.boundary_noise) if cfg.oracle else None
        summary, rows, first = evaluate(model, datamodule, cfg.split, cfg.max_batches, cfg.device, labels)
        summary.update(checkpoint=cfg.ckpt_path, oracle=cfg.oracle, label_noise=cfg.label_noise, boundary_noise=cfg.boundary_noise)
        write_outputs(output, summary, rows, first)
    except UserError as error:
        print(f"deepi2p evaluate: error: {error}", file=sys.stderr)
        return 2
    except Exception as error:
        # a data or set-up problem, also when jsonargparse wrapped it while
        # building the model or the data: its own message, no traceback
        from ..models import WeightsUnavailableError

        cause = find_cause(error, (DatasetError, FileNotFoundError, WeightsUnavailableError))
        if cause is None and not isinstance(error, ValueError):
            raise
        print(f"deepi2p evaluate: error: {error_message(cause or error)}", file=sys.stderr)
        return 2
    print(format_table(summary))
    print(f"wrote {output / 'metrics.json'}, per_sample.csv, histograms.png, classification.png, iterations.png, yaw_errors.png, accuracy_by_yaw.png")
    return 0



if __name__ == "__main__":
    sys.exit(main())
