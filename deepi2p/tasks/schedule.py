"""The settings groups of every registration model: the optimiser's
``schedule`` (:meth:`~deepi2p.tasks.RegistrationModule.configure_optimizers`)
and the solvers' ``solving`` (:meth:`~deepi2p.tasks.RegistrationModule.should_solve`)."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import SettingError
from ..solvers import OracleLabels


@dataclass(frozen=True)
class Schedule:
    """Adam at ``lr``, the rate multiplied by ``decay`` every ``step_epochs``
    epochs and floored at ``min_lr`` (paper: x0.5 every 20 epochs on KITTI, 10
    on Oxford, floored at 1e-5): every registration model's ``schedule``."""

    lr: float = 1e-3
    step_epochs: int = 20
    decay: float = 0.5
    min_lr: float = 1e-5

    def __post_init__(self) -> None:
        if not (self.lr > 0 and self.step_epochs >= 1 and 0 < self.decay <= 1 and 0 <= self.min_lr):
            raise SettingError(f"schedule: lr > 0, step_epochs >= 1, 0 < decay <= 1 and min_lr >= 0, got {self}")

    def factor(self, epoch: int) -> float:
        """The rate of ``epoch`` (0-based) as a multiple of ``lr``."""
        return max(self.decay ** (epoch // self.step_epochs), self.min_lr / self.lr)


@dataclass(frozen=True)
class Solving:
    """When the solvers run and with which labels: every registration model's
    ``solving``. Validation solves the first ``max_batches`` batches (None:
    all) of every ``every_n_epochs``-th epoch; test solves every batch. The
    solvers get the network's labels, or with ``oracle`` the ground truth's,
    optionally corrupted (:class:`~deepi2p.solvers.OracleLabels`; ``deepi2p
    evaluate --oracle true``: the solvers' upper bound, Table 1)."""

    every_n_epochs: int = 1
    max_batches: int | None = None
    oracle: OracleLabels | None = None

    def __post_init__(self) -> None:
        if self.every_n_epochs < 1 or (self.max_batches is not None and self.max_batches < 0):
            raise SettingError(f"solving: every_n_epochs >= 1 and max_batches >= 0 (or null), got {self}")
