"""The optimiser's schedule of every registration model (its ``schedule``
settings group, :meth:`~deepi2p.tasks.RegistrationModule.configure_optimizers`)."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import SettingError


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
