"""What DeepI2P and DirectRegression share: the optimiser and its schedule,
hyperparameters that rebuild the model from a ``deepi2p fit`` checkpoint,
registration metrics per method, and the random state in the checkpoint (a
resumed run continues the draws of an uninterrupted one)."""

from __future__ import annotations

import inspect
import random
from typing import Any, TypeVar

import numpy as np
import torch
from lightning.pytorch import LightningModule
from lightning.pytorch.cli import instantiate_class
from torch import nn
from torchmetrics import MeanMetric

from ..geometry import RegistrationMetrics
from .image_encoders import without_pretrained_weights

STAGES = ("val", "test")
# The checkpoint key of the random states (see on_save_checkpoint).
RNG_KEY = "deepi2p_rng_states"

T = TypeVar("T")


def as_component(value: T | dict[str, Any], base: type[T]) -> T:
    """``value`` if it is a ``base``; a ``{"class_path", "init_args"}`` mapping
    (how LightningCLI writes a component, and how checkpoints of deepi2p 0.x
    store them) built with Lightning's :func:`instantiate_class`."""
    if isinstance(value, dict):
        value = instantiate_class((), value)
    if not isinstance(value, base):
        raise TypeError(f"expected a {base.__name__}, got {type(value).__name__}")
    return value


def _is_config(value: Any) -> bool:
    """Plain configuration (what a checkpoint can hold without pickling)."""
    if isinstance(value, dict):
        return all(_is_config(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return all(_is_config(v) for v in value)
    return value is None or isinstance(value, (str, int, float, bool))


class RegistrationModule(LightningModule):
    """Base of the LightningModules that output poses.

    Adam with a step decay (paper: x0.5 every 20 epochs on KITTI, 10 on Oxford,
    floored at 1e-5). One :class:`~deepi2p.geometry.RegistrationMetrics` per
    method (solver) per stage, logged at epoch end as ``<stage>/<method>/rte``,
    ``rre``, ``rre_geodesic`` and ``success``, and ``<stage>/success``, the best
    method's success rate (what checkpoints monitor); the per-pair errors of the last
    epoch stay in :attr:`registration_errors` ``[stage][method]`` (dict of
    ``(n,)`` tensors) for histograms and figures. Validation and test losses
    are pair-weighted means over the whole split (:meth:`_log_losses`), the
    same in one process as in many.
    """

    loss_names: tuple[str, ...] = ("loss",)

    def __init__(self, methods: list[str], lr: float, lr_step_epochs: int, lr_decay: float, lr_min: float) -> None:
        super().__init__()
        self.losses = nn.ModuleDict({f"{stage}_{name}": MeanMetric() for stage in STAGES for name in self.loss_names})
        self.lr = lr
        self.lr_step_epochs = lr_step_epochs
        self.lr_decay = lr_decay
        self.lr_min = lr_min
        self.registration = nn.ModuleDict(
            {stage: nn.ModuleDict({name: RegistrationMetrics() for name in methods}) for stage in STAGES}
        )
        self.registration_errors: dict[str, dict[str, dict[str, torch.Tensor]]] = {stage: {} for stage in STAGES}

    def _log_losses(self, stage: str, losses: dict[str, torch.Tensor], batch_size: int) -> None:
        """Log ``losses`` (keyed by :attr:`loss_names`) as ``<stage>/<name>``:
        per step and epoch in training; in validation and test as metrics that
        sum over every pair of every process, so that a split the processes
        share unevenly gives the one-process number (a per-process mean
        averaged over processes would not)."""
        if stage == "train":
            self.log_dict({f"train/{name}": value for name, value in losses.items()}, on_step=True, on_epoch=True, batch_size=batch_size)
            return
        for name, value in losses.items():
            metric = self.losses[f"{stage}_{name}"]
            metric.update(value.detach(), weight=batch_size)
            self.log(f"{stage}/{name}", metric, on_step=False, on_epoch=True, batch_size=batch_size)

    def _save_hyperparameters(self, components: tuple[str, ...]) -> None:
        """``save_hyperparameters()`` of the subclass's ``__init__``, keeping the
        ``components`` arguments only as configuration. Built by LightningCLI
        (``deepi2p fit``), the hyperparameters are its config, components and
        solvers as ``{"class_path", "init_args"}``, and
        :meth:`load_from_checkpoint` rebuilds the model from them alone. Built
        in Python, the components are modules: they are left out (pass them to
        :meth:`load_from_checkpoint`), never pickled."""
        self.save_hyperparameters(frame=inspect.currentframe().f_back)
        for name in components:
            if not _is_config(self.hparams.get(name)):
                self.hparams.pop(name, None)
                self._hparams_initial.pop(name, None)

    @classmethod
    def load_from_checkpoint(cls, checkpoint_path, map_location=None, hparams_file=None, strict=None, weights_only=None, **kwargs):
        """Lightning's, with the image encoder's ImageNet weights not fetched
        (the checkpoint's replace them; a model trained with ``pretrained:
        true`` loads offline)."""
        with without_pretrained_weights():
            return super().load_from_checkpoint(checkpoint_path, map_location, hparams_file, strict, weights_only, **kwargs)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        """Store the process's random states: training draws its augmentation
        and shuffling from them, so a run resumed from an epoch's end goes on
        exactly as the uninterrupted run would have."""
        _, keys, pos, has_gauss, gauss = np.random.get_state()
        # tensors and plain numbers only: the CLI reads checkpoints with weights_only
        numpy_state = {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": pos, "has_gauss": has_gauss, "gauss": gauss}
        checkpoint[RNG_KEY] = {"torch": torch.get_rng_state(), "numpy": numpy_state, "python": random.getstate()}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        states = checkpoint.get(RNG_KEY)
        if states is None:
            return
        torch.set_rng_state(states["torch"])
        n = states["numpy"]
        np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
        random.setstate(states["python"])

    def configure_optimizers(self):
        optimizer = torch.optim.Adam(self.parameters(), lr=self.lr)
        floor = self.lr_min / self.lr

        def factor(epoch: int) -> float:
            return max(self.lr_decay ** (epoch // self.lr_step_epochs), floor)

        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}

    def _log_registration(self, stage: str) -> None:
        best = None
        for name, metric in self.registration[stage].items():
            if metric.update_count == 0:
                continue
            result = metric.compute()
            self.registration_errors[stage][name] = metric.per_sample()
            self.log_dict(
                {
                    f"{stage}/{name}/rte": result["rte_mean"].float(),
                    f"{stage}/{name}/rre": result["rre_mean"].float(),
                    f"{stage}/{name}/rre_geodesic": result["rre_geodesic_mean"].float(),
                    f"{stage}/{name}/success": result["success_rate"].float(),
                }
            )
            metric.reset()
            best = result["success_rate"] if best is None else torch.maximum(best, result["success_rate"])
        if best is not None:
            # one key whatever the solvers are called: checkpoints monitor it
            self.log(f"{stage}/success", best.float())

    def on_validation_epoch_end(self) -> None:
        self._log_registration("val")

    def on_test_epoch_end(self) -> None:
        self._log_registration("test")
