"""Build a config's model and data, optionally with a checkpoint's weights,
through LightningCLI's parser (:class:`DeepI2PCLI`, the one path from a
config to objects that ``deepi2p fit``, ``evaluate``, the benchmarks and the
tests share): the library's door for everything that runs a model outside
``deepi2p fit``.

    from deepi2p.build import build

    built = build("configs/synthetic.yaml", ckpt_path="runs/synthetic/csv/version_0/checkpoints/final.ckpt")
    built.model, built.data  # a DeepI2P with the checkpoint's weights, its SyntheticDataModule

``build(ckpt_path=...)`` with no config reads the ``config.yaml`` that ``deepi2p
fit`` saved beside the checkpoint, else the settings the checkpoint carries
(:func:`checkpoint_config`; the shipped weights carry theirs). Configs are
``deepi2p fit``'s files: only their ``model`` and ``data`` are read.
Overrides are command-line style (``["--data.init_args.root", "ROOT"]``).

Bad input raises :class:`UserError` with one line naming the setting or the
file, also for a value a component's constructor rejects.
"""

from __future__ import annotations

import io
import logging
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import yaml
from jsonargparse import ArgumentError
from lightning.pytorch import LightningDataModule, LightningModule
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

from . import upgrade
from .errors import UserError, user_error
from .files import write_atomic
from .parsing import OneLineErrors, flag_value, one_line
from .scoring import place_record, quiet_lightning, trained_places_warning
from .trainer import DeepI2PTrainer, find_last_checkpoint

log = logging.getLogger(__name__)

# the parts of a `deepi2p fit` config that build a model and its data
BUILT_KEYS = ("model", "data")


# SyntheticDataModule's settings of the world it generates, which KittiDataModule has not
_WORLD_SETTINGS = ("num_sequences", "frames", "world_seed", "realism", "clutter_density")


def checkpoint_config(checkpoint: dict, root: str | None = None) -> dict:
    """The ``{"model", "data"}`` config that a ``deepi2p fit`` checkpoint
    (as :func:`read_checkpoint` returns it: today's settings) was trained
    with, from the settings it carries (its model's and data module's
    hyperparameters), with the data's ``root`` replaced by ``root`` when given.
    A synthetic-world data module whose ``root`` holds no generated world
    (no ``synth.json``) becomes a :class:`~deepi2p.datasets.KittiDataModule`
    with the same preprocessing and protocol: a real KITTI-layout folder is
    read as KITTI, never generated into."""
    from .synth.writer import read_manifest

    def component(settings: dict | None, what: str) -> dict:
        if not settings or "_class_path" not in settings:
            raise UserError(f"the checkpoint holds no {what} settings (not saved by `deepi2p fit`): give --config")
        init = {k: v for k, v in settings.items() if not k.startswith("_")}
        return {"class_path": settings["_class_path"], "init_args": init}

    model = component(checkpoint.get("hyper_parameters"), "model")
    data = component(checkpoint.get("datamodule_hyper_parameters"), "data")
    if root is not None:
        data["init_args"]["root"] = root
    if data["class_path"].endswith(".SyntheticDataModule") and read_manifest(data["init_args"]["root"]) is None:
        data["class_path"] = "deepi2p.datasets.KittiDataModule"
        for key in (*_WORLD_SETTINGS, "train_sequences", "val_sequences", "test_sequences"):
            data["init_args"].pop(key, None)
    return {"model": model, "data": data}


# what a weights-only checkpoint keeps of a training checkpoint
_WEIGHTS_KEYS = (
    "state_dict",
    "hyper_parameters",
    "hparams_name",
    "datamodule_hyper_parameters",
    "datamodule_hparams_name",
    "deepi2p_solvers",
    "epoch",
    "global_step",
    "pytorch-lightning_version",
)


def export_weights(ckpt_path: str, out: str, overwrite: bool = False, data: dict | None = None) -> Path:
    """Write the weights and settings of a ``deepi2p fit`` checkpoint to
    ``out`` (no optimiser state, loops or callbacks: a third of the size),
    which ``deepi2p evaluate`` and ``register`` read with no config file.
    ``data`` (``{"class_path", "init_args"}``): the data settings the file
    carries instead of its training's (e.g. one KITTI folder's protocol where
    it trained on a mixture, so that ``--data.init_args.root`` names a folder)."""
    target = Path(out)
    if target.exists() and not overwrite:
        raise UserError(f"{target} exists: pass overwrite=True to replace it")
    checkpoint = read_checkpoint(ckpt_path)
    kept = {key: checkpoint[key] for key in _WEIGHTS_KEYS if key in checkpoint}
    if data is not None:
        kept["datamodule_hyper_parameters"] = {"_class_path": data["class_path"], **data["init_args"]}
    buffer = io.BytesIO()
    torch.save(kept, buffer)
    write_atomic(target, buffer.getvalue())
    return target


def read_checkpoint(path: str) -> dict:
    """The contents of a Lightning checkpoint file (its settings as today's
    constructors take them: :mod:`deepi2p.upgrade`), or a :class:`UserError` naming it."""
    if not Path(path).is_file():
        raise UserError(f"{path}: checkpoint not found")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:  # a corrupt file raises anything from pickle / zip
        raise UserError(f"{path}: not a readable checkpoint ({type(error).__name__}: {error})") from None
    if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint:
        raise UserError(f"{path}: not a Lightning checkpoint (no state_dict)")
    return upgrade.checkpoint(checkpoint)  # the settings of a checkpoint of before, read as today's


def check_checkpoint_fits(model: LightningModule, checkpoint: dict, path: str) -> None:
    """Raise a :class:`UserError` naming ``path`` when ``checkpoint``'s weights
    are not the ones ``model`` has (other keys or shapes: a checkpoint of
    another config), before ``load_state_dict`` fails with its traceback."""
    state = checkpoint["state_dict"]
    own = model.state_dict()
    missing = [key for key in own if key not in state]
    unexpected = [key for key in state if key not in own]
    reshaped = [
        f"{key} {tuple(state[key].shape)} here {tuple(value.shape)}"
        for key, value in own.items()
        if key in state and hasattr(state[key], "shape") and tuple(state[key].shape) != tuple(value.shape)
    ]
    problems = [
        f"{len(keys)} {what} ({', '.join(keys[:3])}{', ...' if len(keys) > 3 else ''})"
        for what, keys in (("missing", missing), ("unexpected", unexpected), ("of another shape", reshaped))
        if keys
    ]
    if problems:
        config = Path(path).parent.parent / "config.yaml"
        trained = f"; it was trained with {config}" if config.is_file() else ""
        raise UserError(
            f"{path}: checkpoint does not fit the configured {type(model).__name__}: weights {'; '.join(problems)}"
            f"{trained}: give the config it was trained with, or another checkpoint"
        )


def load_checkpoint(model: LightningModule, path: str) -> dict:
    """Load the weights of a ``deepi2p fit`` checkpoint into ``model`` (built
    from the config); the checkpoint's contents (:func:`read_checkpoint`)."""
    checkpoint = read_checkpoint(path)
    check_checkpoint_fits(model, checkpoint, path)
    model.load_state_dict(checkpoint["state_dict"], strict=True)
    return checkpoint


def run_config(ckpt_path: str) -> Path | None:
    """The ``config.yaml`` that ``deepi2p fit`` saved in the run folder of
    ``ckpt_path`` (``<run>/checkpoints/x.ckpt`` -> ``<run>/config.yaml``), or None."""
    for folder in (Path(ckpt_path).parent.parent, Path(ckpt_path).parent):
        if (folder / "config.yaml").is_file():
            return folder / "config.yaml"
    return None


def model_and_data_part(config: str | Path | dict) -> str:
    """The ``model`` and ``data`` of a ``deepi2p fit`` config (a file, YAML
    text or a dict), as YAML text for a parser's ``--config``: the trainer's,
    optimiser's and other settings of the file are not the model's."""
    if isinstance(config, dict):
        content = config
    else:
        text = str(config)
        path = Path(text)
        if "\n" not in text and path.suffix in (".yaml", ".yml", ".json"):
            if not path.is_file():
                raise UserError(f"{path}: config file not found")
            text = path.read_text()
        try:
            content = yaml.safe_load(text)
        except yaml.YAMLError as error:
            raise UserError(f"{config}: not a YAML config ({error})") from None
    if not isinstance(content, dict):
        raise UserError(f"{config}: not a config (a mapping with model and data)")
    content = upgrade.config(content)  # a run's config.yaml or a checkpoint's settings from before the groups
    return yaml.safe_dump({key: content[key] for key in BUILT_KEYS if key in content})


def with_model_and_data_configs(argv: Sequence[str]) -> list[str]:
    """``argv`` with each ``--config FILE`` replaced by its model and data part
    (:func:`model_and_data_part`)."""
    out, argv = [], list(argv)
    for i, arg in enumerate(argv):
        if i and argv[i - 1] == "--config":
            out.append(model_and_data_part(arg))
        elif arg.startswith("--config="):
            out.append("--config=" + model_and_data_part(arg.split("=", 1)[1]))
        else:
            out.append(arg)
    return out


def config_source(ckpt_path: str | None, root: str | None = None) -> tuple[str, str]:
    """The config (YAML text or a file) of a checkpoint given without one,
    and where it came from: the ``config.yaml`` its run saved, else the
    settings it carries (a real folder at ``root`` read as KITTI)."""
    if ckpt_path is None:
        raise UserError("give a config (the config of `deepi2p fit`) or a checkpoint")
    saved = run_config(ckpt_path)
    if saved is not None:
        return str(saved), f"the run's config {saved}"
    return yaml.safe_dump(checkpoint_config(read_checkpoint(ckpt_path), root)), f"the settings of {ckpt_path}"


class DeepI2PArgumentParser(OneLineErrors, LightningArgumentParser):
    """LightningCLI's parser; a mistyped component name is one line with the choices."""


class DeepI2PCLI(LightningCLI):
    """LightningCLI with model and data in subclass mode (any LightningModule
    or LightningDataModule of ``deepi2p.tasks`` / ``deepi2p.datasets``, and
    every component, chosen by its short class name) that saves the resolved
    config with each run, links the model's image size and node counts to the
    data's (stated once, by the data's ``preprocessing``), reads a
    checkpoint's settings as today's, resolves ``--ckpt_path last`` to the
    newest ``last.ckpt`` of any earlier version of the run (Lightning alone
    looks only in the new version's folder, which is empty), refuses a checkpoint whose
    weights are not the configured model's in one line
    (:func:`check_checkpoint_fits`) and gives ``predict`` a
    :class:`~deepi2p.callbacks.PredictionWriter`.

    Args:
        options: adds a command's own flags to the parser (``deepi2p evaluate``'s).
        adjust: turns the parsed config's flags into settings, or refuses
            them, before anything is built (called with the config).
    """

    def __init__(self, *args: Any, options: Callable | None = None, adjust: Callable | None = None, **kwargs: Any):
        self._options, self._adjust = options, adjust
        self._read: tuple[str, dict] | None = None  # the checkpoint last read, by path
        super().__init__(*args, **kwargs)

    def _checkpoint(self, path: str) -> dict:
        """:func:`read_checkpoint` of ``path``, read once however many hooks ask."""
        if self._read is None or self._read[0] != path:
            self._read = (path, read_checkpoint(path))
        return self._read[1]

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        # stated once, by the data: the model's image size and its point encoder's node counts
        link = parser.link_arguments
        link("data", "model.init_args.image_size", compute_fn=lambda data: tuple(preprocessing_of(data).image_size))
        nodes = lambda data: (preprocessing_of(data).num_nodes1, preprocessing_of(data).num_nodes2)  # noqa: E731
        link("data", "model.init_args.point_encoder.init_args.num_nodes", compute_fn=nodes)
        if self._options is not None:
            self._options(parser)

    def before_instantiate_classes(self) -> None:
        if self._adjust is not None:
            self._adjust(self.config)

    def _parse_ckpt_path(self) -> None:
        # Lightning's (the checkpoint's model settings over the config's), its
        # settings read as today's constructors take them (read_checkpoint)
        subcommand = self.config.get("subcommand")
        path = self.config[subcommand].get("ckpt_path") if subcommand else None
        if not path or not Path(path).is_file():
            return
        hparams = dict(self._checkpoint(str(path)).get("hyper_parameters") or {})
        if "_class_path" in hparams:
            init = {key: value for key, value in hparams.items() if not key.startswith("_")}
            model = {"class_path": hparams["_class_path"], "init_args": init}
            self.config = self.parser.parse_object({subcommand: {"model": model}}, self.config)

    def before_predict(self) -> None:
        # `deepi2p predict` keeps what it predicts: a writer unless the config has one
        from lightning.pytorch.callbacks import BasePredictionWriter

        from .callbacks import PredictionWriter

        if not any(isinstance(c, BasePredictionWriter) for c in self.trainer.callbacks):
            self.trainer.callbacks.append(PredictionWriter())

    def _prepare_subcommand_kwargs(self, subcommand: str) -> dict[str, Any]:
        kwargs = super()._prepare_subcommand_kwargs(subcommand)
        if subcommand == "predict":
            # written by the PredictionWriter, so not also held in memory
            kwargs["return_predictions"] = False
        if kwargs.get("ckpt_path") == "last":
            roots = {Path(self.trainer.default_root_dir)}
            roots |= {Path(logger.save_dir) for logger in self.trainer.loggers if getattr(logger, "save_dir", None)}
            last = find_last_checkpoint(sorted(roots))
            if last is None:
                where = ", ".join(map(str, sorted(roots)))
                log.warning("--ckpt_path last: no last.ckpt below %s; starting from scratch", where)
            else:
                log.warning("resuming from %s", last)
            kwargs["ckpt_path"] = None if last is None else str(last)
        ckpt_path = kwargs.get("ckpt_path")
        # "best" / "hpc" and a missing file are Lightning's to resolve or report
        if ckpt_path not in (None, "best", "hpc") and Path(ckpt_path).is_file():
            checkpoint = self._checkpoint(str(ckpt_path))
            check_checkpoint_fits(self.model, checkpoint, str(ckpt_path))
            if subcommand in ("validate", "test"):
                split = "val" if subcommand == "validate" else "test"
                warning = trained_places_warning(place_record(self.datamodule, split, checkpoint), ckpt_path, split)
                if warning:
                    warnings.warn(warning, stacklevel=2)
        return kwargs


def preprocessing_of(data) -> Any:
    """The preprocessing settings of a parsed data config: its own, or its
    first part's (a :class:`~deepi2p.datasets.MixedDataModule`, whose parts
    share one network input)."""
    init = data.init_args
    return init.preprocessing if "preprocessing" in init else init.parts[0].init_args.preprocessing


def run_lightning_cli(argv: Sequence[str], run: bool = True, **kwargs: Any) -> DeepI2PCLI:
    """:class:`DeepI2PCLI` on ``argv`` (``["fit", "--config", ...]``; with
    ``run=False`` no subcommand: the model, data and trainer of ``["--config",
    ...]`` built, nothing run); ``kwargs`` go to it."""
    from . import datasets, loggers, models, solvers, tasks  # noqa: F401  (short class names in configs)

    # The console script hands its own argv over explicitly; that is intended.
    warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
    kwargs.setdefault("save_config_kwargs", {"overwrite": True})
    return DeepI2PCLI(
        model_class=LightningModule,
        datamodule_class=LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        trainer_class=DeepI2PTrainer,
        parser_class=DeepI2PArgumentParser,
        args=list(argv),
        run=run,
        **kwargs,
    )


# a built model's trainer: nothing logged, checkpointed or summarised unless asked
QUIET_TRAINER = ("--trainer.logger", "false", "--trainer.enable_checkpointing", "false")
QUIET_TRAINER += ("--trainer.enable_model_summary", "false")


def without_imagenet_weights(config) -> None:
    """A parsed config's image encoder set to read no ImageNet weights (where
    it has them to read: a checkpoint's weights replace them)."""
    for key, value in (("pretrained", False), ("weights_path", None)):
        if f"model.init_args.image_encoder.init_args.{key}" in config:
            config[f"model.init_args.image_encoder.init_args.{key}"] = value


def built_cli(argv: Sequence[str], pretrained: bool = True, adjust: Callable | None = None, **kwargs) -> DeepI2PCLI:
    """The model, data and trainer of ``argv`` (configs' model and data parts,
    then overrides) through :func:`run_lightning_cli` without running it:
    no seed set, no config saved, and a mistake a :class:`UserError` of one
    line (:func:`~deepi2p.parsing.one_line`). ``pretrained=False``: the image
    encoder reads no ImageNet weights (a checkpoint's replace them, so an
    offline machine need not have them). ``adjust``: see :class:`DeepI2PCLI`."""

    def settings(config) -> None:
        if not pretrained:
            without_imagenet_weights(config)
        if adjust is not None:
            adjust(config)

    argv = [*QUIET_TRAINER, *argv]
    try:
        with quiet_lightning():
            return run_lightning_cli(
                argv,
                run=False,
                adjust=settings,
                save_config_callback=None,
                seed_everything_default=False,
                parser_kwargs={"exit_on_error": False},
                **kwargs,
            )
    except ArgumentError as error:  # an unknown key or a value of the wrong type
        raise UserError(one_line(argv, error) or str(error).strip()) from None
    except Exception as error:
        line = user_error(error)
        if line is None:
            raise
        raise UserError(line) from None


@dataclass
class Built:
    """What :func:`build` made: the model (with the checkpoint's weights when
    given), its data module, and where the config came from."""

    model: LightningModule
    data: LightningDataModule
    source: str


def build(
    *configs: str | Path | dict,
    overrides: Sequence[str] = (),
    ckpt_path: str | None = None,
    pretrained: bool | None = None,
) -> Built:
    """The model and data of ``configs`` (``deepi2p fit``'s files, YAML text
    or dicts, later ones over earlier ones) and ``overrides`` (command-line
    style), with ``ckpt_path``'s weights; with no config, the checkpoint's own
    (:func:`config_source`). ``pretrained`` (None: not when a checkpoint is
    given): let the image encoder read its ImageNet weights."""
    if configs:
        texts = [model_and_data_part(c) for c in configs]
        files = all(isinstance(c, (str, Path)) and "\n" not in str(c) for c in configs)
        source = ", ".join(map(str, configs)) if files else "the given config"
    else:
        text, source = config_source(ckpt_path, flag_value(overrides, "--data.init_args.root"))
        texts = [model_and_data_part(text)]
    args = [a for text in texts for a in ("--config", text)]
    cli = built_cli([*args, *overrides], pretrained=ckpt_path is None if pretrained is None else pretrained)
    if ckpt_path is not None:
        load_checkpoint(cli.model, ckpt_path)
    return Built(cli.model, cli.datamodule, source)
