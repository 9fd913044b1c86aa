"""Build a config's model and data, optionally with a checkpoint's weights:
the library's door for everything that runs a model outside ``deepi2p fit``
(``deepi2p evaluate`` and ``register``, the benchmarks, the tests).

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
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import torch
import yaml
from jsonargparse import ActionConfigFile, ArgumentParser
from lightning.pytorch import LightningDataModule, LightningModule

from . import upgrade
from .errors import UserError, user_error
from .files import write_atomic
from .parsing import flag_value, one_line

# the parts of a `deepi2p fit` config that build a model and its data
BUILT_KEYS = ("model", "data")


# The weights installed with the package (trained on the synthetic world alone):
# what `deepi2p evaluate` and `deepi2p register` use when given no checkpoint,
# and InitWeights' checkpoint "shipped". Package data, so a wheel has them too.
SHIPPED_WEIGHTS = Path(resources.files(__package__) / "weights" / "deepi2p_synthetic.ckpt")
# SyntheticDataModule's settings of the world it generates, which KittiDataModule has not
_WORLD_SETTINGS = ("num_sequences", "frames", "world_seed", "realism", "clutter_density")


def shipped_weights() -> str:
    """The path of the shipped weights, or a :class:`UserError` when this install has none."""
    if not SHIPPED_WEIGHTS.is_file():
        raise UserError(f"{SHIPPED_WEIGHTS}: the shipped weights are not in this install; give a checkpoint")
    return str(SHIPPED_WEIGHTS)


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


def export_weights(ckpt_path: str, out: str, overwrite: bool = False) -> Path:
    """Write the weights and settings of a ``deepi2p fit`` checkpoint to
    ``out`` (no optimiser state, loops or callbacks: a third of the size),
    which ``deepi2p evaluate`` and ``register`` read with no config file."""
    target = Path(out)
    if target.exists() and not overwrite:
        raise UserError(f"{target} exists: pass overwrite=True to replace it")
    checkpoint = read_checkpoint(ckpt_path)
    kept = {key: checkpoint[key] for key in _WEIGHTS_KEYS if key in checkpoint}
    buffer = io.BytesIO()
    torch.save(kept, buffer)
    write_atomic(target, buffer.getvalue())
    return target


def check_device(name: str) -> torch.device:
    """``name`` as a torch device this machine has, or a UserError saying why not."""
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise UserError(f"--device {name}: not a torch device (cpu, cuda, cuda:1, mps)") from None
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise UserError(f"--device {name}: this machine has no usable CUDA GPU; use --device cpu")
        if device.index is not None and device.index >= count:
            raise UserError(f"--device {name}: this machine has {count} CUDA GPU(s) (cuda:0 to cuda:{count - 1})")
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise UserError(f"--device {name}: MPS is not available here; use --device cpu")
    elif device.type not in ("cpu", "cuda", "mps"):
        raise UserError(f"--device {name}: use cpu, cuda or mps")
    return device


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


def load_checkpoint(model: LightningModule, path: str) -> None:
    """Load the weights of a ``deepi2p fit`` checkpoint into ``model`` (built from the config)."""
    checkpoint = read_checkpoint(path)
    check_checkpoint_fits(model, checkpoint, path)
    model.load_state_dict(checkpoint["state_dict"], strict=True)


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


def model_data_parser(parser_class: type[ArgumentParser] = ArgumentParser, **kwargs: Any) -> ArgumentParser:
    """A parser of a config's ``model`` and ``data`` (any registered
    LightningModule and LightningDataModule, by short class name) with
    ``--config``; a command adds its own options to it."""
    from . import datasets, models, solvers, tasks  # noqa: F401  (short class names in configs)

    parser = parser_class(**kwargs)
    parser.add_argument(
        "--config", action=ActionConfigFile, help="config file(s) of `deepi2p fit` (their model and data)"
    )
    parser.add_subclass_arguments(LightningModule, "model", required=True, help="the model (and its solvers)")
    parser.add_subclass_arguments(LightningDataModule, "data", required=True, help="the data module")
    return parser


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


def instantiate(parser: ArgumentParser, cfg, ckpt_path: str | None = None, pretrained: bool | None = None):
    """The model and data of a parsed ``cfg`` (``parser.instantiate``), the
    checkpoint's weights loaded when given. ``pretrained`` (None: not when a
    checkpoint is given): let the image encoder read its ImageNet weights; a
    checkpoint's weights replace them, so an offline machine need not have
    them. A value a component rejects is a :class:`UserError` of one line."""
    if not (ckpt_path is None if pretrained is None else pretrained):
        for key, value in (("pretrained", False), ("weights_path", None)):
            if f"model.init_args.image_encoder.init_args.{key}" in cfg:
                cfg[f"model.init_args.image_encoder.init_args.{key}"] = value
    try:
        objects = parser.instantiate(cfg)
    except Exception as error:
        line = user_error(error)
        if line is None:
            raise
        raise UserError(line) from None
    if ckpt_path is not None:
        load_checkpoint(objects.model, ckpt_path)
    return objects.model, objects.data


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
    (:func:`config_source`). ``pretrained``: see :func:`instantiate`."""
    if configs:
        texts = [model_and_data_part(c) for c in configs]
        files = all(isinstance(c, (str, Path)) and "\n" not in str(c) for c in configs)
        source = ", ".join(map(str, configs)) if files else "the given config"
    else:
        text, source = config_source(ckpt_path, flag_value(overrides, "--data.init_args.root"))
        texts = [model_and_data_part(text)]
    parser, args = model_data_parser(exit_on_error=False), [a for text in texts for a in ("--config", text)]
    try:
        cfg = parser.parse_args([*args, *overrides])
    except Exception as error:  # jsonargparse's ArgumentError: an unknown key or a value of the wrong type
        raise UserError(one_line([*args, *overrides], error) or str(error).strip()) from None
    model, data = instantiate(parser, cfg, ckpt_path, pretrained)
    return Built(model, data, source)
