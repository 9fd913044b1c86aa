"""What DeepI2P and DirectRegression share: the optimiser and its schedule,
the solver seat (every method's poses of a batch, :meth:`RegistrationModule.record_solve`,
the one loop of the validation / test hooks and of ``deepi2p evaluate``), the
registration metrics they log per method, and, from
:class:`~deepi2p.tasks.checkpoints.CheckpointHooks`, what their checkpoints
hold. The per-pair records are the callbacks'
(:class:`~deepi2p.callbacks.RegistrationRecorder`)."""

from __future__ import annotations

import time
from typing import Any, NamedTuple

import torch
from lightning.pytorch import LightningModule
from torch import nn
from torchmetrics import MeanMetric

from ..errors import SettingError
from ..geometry import RegistrationMetrics
from ..solvers import Labels, OracleLabels, SolverResult
from ..upgrade import as_instance
from .checkpoints import CheckpointHooks
from .schedule import Schedule, Solving

STAGES = ("val", "test")


class Solved(NamedTuple):
    """One solved batch, what :meth:`RegistrationModule.record_solve` and the
    validation / test steps that solve return (Lightning hands it to the
    callbacks' ``on_{validation,test}_batch_end``): the ``batch``, the
    ``labels`` the methods were given, and per method name its scored
    :class:`~deepi2p.solvers.SolverResult` (a failed solve at the pose it is
    scored at) and its ``seconds``."""

    batch: dict
    labels: Labels
    results: dict[str, SolverResult]
    seconds: dict[str, float]


class RegistrationModule(CheckpointHooks, LightningModule):
    """Base of the LightningModules that output poses.

    Adam with a step decay (:class:`Schedule`). One :class:`~deepi2p.geometry.RegistrationMetrics` per
    method (solver) per stage, logged at epoch end as ``<stage>/<method>/rte``,
    ``rre``, ``rre_geodesic`` and ``success``, and ``<stage>/success``, the best
    method's success rate (what checkpoints monitor). Every solve goes through
    :meth:`record_solve`, with the network's labels or, given
    ``solving.oracle`` (:class:`~deepi2p.tasks.Solving`), the ground truth's;
    the steps return its :class:`Solved`, from which callbacks
    (:class:`~deepi2p.callbacks.RegistrationRecorder`) keep the pairs.
    Validation and test losses are pair-weighted means over the whole split
    (:meth:`_log_losses`), the same in one process as in many.
    """

    loss_names: tuple[str, ...] = ("loss",)

    def __init__(self, methods: list[str], schedule: Schedule, solving: Solving = Solving()) -> None:
        super().__init__()
        self.losses = nn.ModuleDict({f"{stage}_{name}": MeanMetric() for stage in STAGES for name in self.loss_names})
        self.schedule = as_instance(schedule, Schedule)
        self.solving = as_instance(solving, Solving)
        self._track(methods)

    def _track(self, methods: list[str]) -> None:
        """One :class:`RegistrationMetrics` per method per stage (the methods' names are log keys)."""
        if len(set(methods)) != len(methods):
            raise SettingError(f"solver names must be unique (they name the log keys), got {methods}")
        self.registration = nn.ModuleDict(
            {stage: nn.ModuleDict({name: RegistrationMetrics() for name in methods}) for stage in STAGES}
        )

    def replace_solvers(self, solvers: list) -> None:
        """Solve with ``solvers`` from now on, their metrics in place of the
        configured solvers': one checkpoint scored by other solvers (Table 1's
        rows, ``deepi2p register``'s solver). For the models that take
        ``solvers``."""
        if not hasattr(self, "solvers"):
            raise TypeError(f"{type(self).__name__} takes no solvers")
        self._track([solver.name for solver in solvers])
        self.solvers = list(solvers)

    def solve(
        self,
        batch: dict,
        out: Any,
        batch_idx: int,
        labels: OracleLabels | None = None,
    ) -> tuple[Labels, dict[str, SolverResult], dict[str, float]]:
        """The poses of one batch by every method: ``(labels, results,
        seconds)``, the labels the methods were given (``{}`` for a method
        that takes none), and per method name its
        :class:`~deepi2p.solvers.SolverResult` and its seconds. ``out``: the
        network's output on ``batch``; ``labels``: a label source that
        replaces the network's (``deepi2p evaluate --oracle``), which a
        method without labels refuses."""
        raise NotImplementedError(f"{type(self).__name__} does not solve poses")

    def run_solvers(
        self, batch: dict, labels: Labels, relabel=None
    ) -> tuple[dict[str, SolverResult], dict[str, float]]:
        """Every solver of :attr:`solvers` on ``batch`` with ``labels`` (and
        ``relabel``, see :meth:`~deepi2p.solvers.PoseSolver.solve`): their
        results and seconds by name, for a :meth:`solve` that gives its labels
        to pose solvers."""
        results, seconds = {}, {}
        for solver in self.solvers:
            start = time.perf_counter()
            results[solver.name] = solver.solve(batch, labels, relabel)
            seconds[solver.name] = time.perf_counter() - start
        return results, seconds

    def should_solve(self, stage: str, batch_idx: int) -> bool:
        """Whether the ``stage``'s batch ``batch_idx`` is solved: every test
        batch; in validation (never its sanity check) the first
        ``solving.max_batches`` (None: all) of every
        ``solving.every_n_epochs``-th epoch. Never without a method."""
        if not self.registration[stage]:
            return False
        if stage == "test":
            return True
        if self._trainer is not None and self.trainer.sanity_checking:
            return False
        if self.solving.max_batches is not None and batch_idx >= self.solving.max_batches:
            return False
        return (self.current_epoch + 1) % self.solving.every_n_epochs == 0

    def record_solve(self, stage: str, batch: dict, out: Any, batch_idx: int) -> Solved:
        """Solve one batch with :meth:`solve` (the subclass's; the network's
        output ``out``, the labels of ``solving.oracle`` if set), add it to
        the stage's metrics and return it (what the step returns)."""
        labels, results, seconds = self.solve(batch, out, batch_idx, labels=self.solving.oracle)
        results = {name: result.scored() for name, result in results.items()}
        for name, result in results.items():
            self.registration[stage][name].update(result.pose, batch["G_gt"], result.success)
        return Solved(batch, labels, results, seconds)

    def _log_losses(self, stage: str, losses: dict[str, torch.Tensor], batch_size: int) -> None:
        """Log ``losses`` (keyed by :attr:`loss_names`) as ``<stage>/<name>``:
        per step and epoch in training; in validation and test as metrics that
        sum over every pair of every process, so that a split the processes
        share unevenly gives the one-process number (a per-process mean
        averaged over processes would not)."""
        if stage == "train":
            self.log_dict(
                {f"train/{name}": value for name, value in losses.items()},
                on_step=True,
                on_epoch=True,
                batch_size=batch_size,
            )
            return
        for name, value in losses.items():
            metric = self.losses[f"{stage}_{name}"]
            metric.update(value.detach(), weight=batch_size)
            self.log(f"{stage}/{name}", metric, on_step=False, on_epoch=True, batch_size=batch_size)

    def configure_optimizers(self):
        optimizer = torch.optim.Adam(self.parameters(), lr=self.schedule.lr)
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda epoch: self.schedule.factor(epoch))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}

    def _log_registration(self, stage: str) -> None:
        best = None
        for name, metric in self.registration[stage].items():
            if metric.update_count == 0:
                continue
            result = metric.compute()
            self.log_dict(
                {
                    f"{stage}/{name}/rte": result["rte_mean"].float(),
                    f"{stage}/{name}/rre": result["rre_mean"].float(),
                    f"{stage}/{name}/rre_geodesic": result["rre_geodesic_mean"].float(),
                    f"{stage}/{name}/success": result["success_rate"].float(),
                    f"{stage}/{name}/failure_rate": result["failure_rate"].float(),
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
