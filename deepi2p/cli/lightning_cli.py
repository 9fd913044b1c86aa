"""LightningCLI for ``deepi2p fit | validate | test | predict``.

Model and datamodule are in subclass mode: any LightningModule or
LightningDataModule imported here (``deepi2p.tasks``, ``deepi2p.datasets``)
is chosen by its short class name, and every component argument
(``fusion: NoFusion``, ``solvers: [...]``) resolves the same way. A typo is
rejected by the parser with the valid choices.
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path
from typing import Any

from lightning.pytorch import LightningDataModule, LightningModule
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

# imported so their classes resolve by short name from YAML
from .. import datasets, loggers, models, solvers, tasks  # noqa: F401
from ..parsing import OneLineErrors
from ..trainer import DeepI2PTrainer, find_last_checkpoint

log = logging.getLogger(__name__)


class DeepI2PArgumentParser(OneLineErrors, LightningArgumentParser):
    """LightningCLI's parser; a mistyped component name is one line with the choices."""


class DeepI2PCLI(LightningCLI):
    """LightningCLI that saves the resolved config with each run and resolves
    ``--ckpt_path last`` to the newest ``last.ckpt`` of any earlier version of the
    run (Lightning alone looks only in the new version's folder, which is empty),
    refuses a checkpoint whose weights are not the configured model's in one
    line (:func:`deepi2p.build.check_checkpoint_fits`), and gives ``predict`` a
    :class:`~deepi2p.callbacks.PredictionWriter`."""

    def before_predict(self) -> None:
        # `deepi2p predict` keeps what it predicts: a writer unless the config has one
        from lightning.pytorch.callbacks import BasePredictionWriter

        from ..callbacks import PredictionWriter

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
                log.warning(
                    "--ckpt_path last: no last.ckpt below %s; starting from scratch", ", ".join(map(str, sorted(roots)))
                )
                kwargs["ckpt_path"] = None
            else:
                log.warning("resuming from %s", last)
                kwargs["ckpt_path"] = str(last)
        ckpt_path = kwargs.get("ckpt_path")
        # "best" / "hpc" and a missing file are Lightning's to resolve or report
        if ckpt_path not in (None, "last", "best", "hpc") and Path(ckpt_path).is_file():
            from ..build import check_checkpoint_fits, read_checkpoint

            checkpoint = read_checkpoint(str(ckpt_path))
            check_checkpoint_fits(self.model, checkpoint, str(ckpt_path))
            if subcommand in ("validate", "test"):
                _warn_on_trained_places(
                    self.datamodule, "val" if subcommand == "validate" else "test", checkpoint, ckpt_path
                )
        return kwargs


def _warn_on_trained_places(datamodule, split: str, checkpoint: dict, ckpt_path: str) -> None:
    """A warning when the scored ``split`` holds places the checkpoint's model trained on."""
    from ..scoring import place_record, trained_places_warning

    warning = trained_places_warning(place_record(datamodule, split, checkpoint), ckpt_path, split)
    if warning:
        warnings.warn(warning, stacklevel=2)


def run_lightning_cli(argv: list[str], run: bool = True) -> DeepI2PCLI:
    """Run LightningCLI on ``argv`` (``["fit", "--config", ...]``) and return it;
    ``run=False``: only build the model, data and trainer of ``argv`` (no
    subcommand: ``["--config", ...]``)."""
    # The console script hands its own argv over explicitly; that is intended.
    warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
    return DeepI2PCLI(
        model_class=LightningModule,
        datamodule_class=LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        trainer_class=DeepI2PTrainer,
        parser_class=DeepI2PArgumentParser,
        save_config_kwargs={"overwrite": True},
        args=argv,
        run=run,
    )
