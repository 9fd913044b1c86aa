"""LightningCLI for ``deepi2p fit | validate | test | predict``.

Model and datamodule are in subclass mode: any LightningModule or
LightningDataModule imported here (``deepi2p.models``, ``deepi2p.datasets``)
is chosen by its short class name, and every component argument
(``fusion: NoFusion``, ``solvers: [...]``) resolves the same way. A typo is
rejected by the parser with the valid choices.
"""

from __future__ import annotations

import warnings

from lightning.pytorch import LightningDataModule, LightningModule
from lightning.pytorch.cli import LightningCLI

# imported so their classes resolve by short name from YAML
from . import datasets, loggers, models, solvers  # noqa: F401


class DeepI2PCLI(LightningCLI):
    """LightningCLI that saves the resolved config with each run."""


def run_lightning_cli(argv: list[str]) -> DeepI2PCLI:
    """Run LightningCLI on ``argv`` (``["fit", "--config", ...]``) and return it."""
    # The console script hands its own argv over explicitly; that is intended.
    warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
    return DeepI2PCLI(
        model_class=LightningModule,
        datamodule_class=LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        save_config_kwargs={"overwrite": True},
        args=argv,
    )
