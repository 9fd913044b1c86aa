"""What DeepI2P and DirectRegression share: the optimiser and its schedule,
hyperparameters that rebuild the model from a ``deepi2p fit`` checkpoint,
the evaluation of the poses (registration metrics per method and the per-pair
record, the one loop of the validation / test hooks and of ``deepi2p
evaluate``), and the random state in the checkpoint (a resumed run continues
the draws of an uninterrupted one)."""

from __future__ import annotations

import inspect
import math
import random
import time
import warnings
from dataclasses import dataclass, is_dataclass
from typing import Any

import numpy as np
import torch
from lightning.pytorch import LightningModule
from torch import nn
from torchmetrics import MeanMetric

from ..components import as_instance
from ..datasets.settings import as_dict
from ..errors import SettingError
from ..geometry import RegistrationMetrics, invert, pose_yaw, registration_success
from ..solvers import Labels, OracleLabels, SolverResult
from .image_encoders import without_pretrained_weights

STAGES = ("val", "test")
# The checkpoint key of the random states (see on_save_checkpoint).
RNG_KEY = "deepi2p_rng_states"


def _is_config(value: Any) -> bool:
    """Plain configuration (what a checkpoint can hold without pickling)."""
    if isinstance(value, dict):
        return all(_is_config(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return all(_is_config(v) for v in value)
    return value is None or isinstance(value, (str, int, float, bool))


def _pose_columns(prefix: str, pose: torch.Tensor) -> dict[str, float]:
    """A ``(4, 4)`` pose as 16 row-major columns ``<prefix>_<row><col>``."""
    return {f"{prefix}_{r}{c}": float(pose[r, c]) for r in range(4) for c in range(4)}


class PairRecord:
    """One stage's solves over a split, pair by pair, beside the metrics that
    :class:`RegistrationModule` logs: each pair's identifiers, true heading,
    signed heading error and the accuracy of the frustum labels the solvers
    were given; each solver's total time; those labels' accuracy and
    inside-class IoU over the split; the first batch for the figures; each
    pair's predicted and true pose, ``G_pred_<row><col>`` and
    ``G_gt_<row><col>`` (16 values each, the pose a failed solve is scored at),
    from which its errors can be recomputed apart from the metrics. What
    ``deepi2p evaluate`` writes. Per process: under DDP each rank holds its
    own pairs (the logged metrics are synchronised)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.pairs: dict[str, list[dict]] = {}
        self.seconds: dict[str, float] = {}
        self.correct = self.total = self.intersection = self.union = 0
        self.first: dict = {}

    def update(
        self,
        batch: dict,
        labels: Labels,
        results: dict[str, SolverResult],
        seconds: dict[str, float],
        solvers: list = (),
    ) -> None:
        """Add one batch: the ``(labels, results, seconds)`` of a ``solve`` hook."""
        G_gt = batch["G_gt"].detach().cpu().double()
        pair_accuracy = torch.full((len(G_gt),), math.nan)
        if "frustum" in labels:
            frustum = labels["frustum"]
            given = frustum > 0.5 if frustum.is_floating_point() else frustum.bool()
            truth = batch["frustum_label"].bool()
            pair_accuracy = (given == truth).float().mean(1).cpu()
            self.correct += int((given == truth).sum())
            self.total += given.numel()
            self.intersection += int((given & truth).sum())
            self.union += int((given | truth).sum())
            if not self.first:
                self.first = {"batch": batch, "frustum": given, "labels": labels, "solvers": list(solvers)}
        true_yaw = pose_yaw(G_gt)
        for name, result in results.items():
            self.seconds[name] = self.seconds.get(name, 0.0) + seconds[name]
            G_pred = result.pose.detach().cpu().double()
            # signed heading error in (-pi, pi]: inv(G_pred) @ G_gt's yaw
            yaw_error = pose_yaw(invert(G_pred) @ G_gt)
            for i in range(len(G_gt)):
                self.pairs.setdefault(name, []).append(
                    {
                        "solver": name,
                        "sequence": batch["sequence"][i] if "sequence" in batch else "",
                        "image_frame": int(batch["image_frame"][i]) if "image_frame" in batch else -1,
                        "cloud_frame": int(batch["cloud_frame"][i]) if "cloud_frame" in batch else -1,
                        "solver_success": bool(result.success[i]),
                        "cost": float(result.cost[i]),
                        "true_yaw_deg": math.degrees(float(true_yaw[i])),
                        "yaw_error_deg": math.degrees(float(yaw_error[i])),
                        "frustum_accuracy": float(pair_accuracy[i]),
                        **_pose_columns("G_pred", G_pred[i]),
                        **_pose_columns("G_gt", G_gt[i]),
                    }
                )

    def rows(self, errors: dict[str, dict[str, torch.Tensor]]) -> list[dict]:
        """One row per pair and solver: the pair's record with its ``rte``,
        ``rre``, ``rre_geodesic`` and ``success`` from ``errors`` (the metrics'
        per-pair errors, :attr:`RegistrationModule.registration_errors`, in the
        order of the pairs); a pair whose solve failed is no success."""
        rows = []
        for name, pairs in self.pairs.items():
            error = errors[name]
            success = registration_success(error["rte"], error["rre"], solved=error["solved"])
            for i, pair in enumerate(pairs):
                rows.append(
                    {
                        **pair,
                        "rte": float(error["rte"][i]),
                        "rre": float(error["rre"][i]),
                        "rre_geodesic": float(error["rre_geodesic"][i]),
                        "success": bool(success[i]),
                    }
                )
        return rows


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


class RegistrationModule(LightningModule):
    """Base of the LightningModules that output poses.

    Adam with a step decay (:class:`Schedule`). One :class:`~deepi2p.geometry.RegistrationMetrics` per
    method (solver) per stage, logged at epoch end as ``<stage>/<method>/rte``,
    ``rre``, ``rre_geodesic`` and ``success``, and ``<stage>/success``, the best
    method's success rate (what checkpoints monitor); the summaries and the
    per-pair errors of the last epoch stay in :attr:`registration_results` and
    :attr:`registration_errors` ``[stage][method]`` (dicts of floats and of
    ``(n,)`` tensors), and its pairs in :attr:`records` ``[stage]``
    (:class:`PairRecord`). Every solve goes through :meth:`record_solve`, with
    the network's labels or, while :attr:`label_source` is set (``deepi2p
    evaluate --oracle``), with that source's. Validation and test losses
    are pair-weighted means over the whole split (:meth:`_log_losses`), the
    same in one process as in many.
    """

    loss_names: tuple[str, ...] = ("loss",)
    # which validation batches are solved (:meth:`should_solve`); a subclass's constructor may set them
    solve_every_n_epochs: int = 1
    max_solve_batches: int | None = None

    def __init__(self, methods: list[str], schedule: Schedule) -> None:
        super().__init__()
        self.losses = nn.ModuleDict({f"{stage}_{name}": MeanMetric() for stage in STAGES for name in self.loss_names})
        self.schedule = as_instance(schedule, Schedule)
        self._track(methods)
        self.registration_errors: dict[str, dict[str, dict[str, torch.Tensor]]] = {stage: {} for stage in STAGES}
        self.registration_results: dict[str, dict[str, dict[str, float]]] = {stage: {} for stage in STAGES}
        self.records = {stage: PairRecord() for stage in STAGES}
        # the labels the hooks give the solvers; None: the network's own
        self.label_source: OracleLabels | None = None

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
        :attr:`max_solve_batches` (None: all) of every
        :attr:`solve_every_n_epochs`-th epoch. Never without a method."""
        if not self.registration[stage]:
            return False
        if stage == "test":
            return True
        if self._trainer is not None and self.trainer.sanity_checking:
            return False
        if self.max_solve_batches is not None and batch_idx >= self.max_solve_batches:
            return False
        return (self.current_epoch + 1) % self.solve_every_n_epochs == 0

    def record_solve(self, stage: str, batch: dict, out: Any, batch_idx: int) -> None:
        """Solve one batch with :meth:`solve` (the subclass's; the network's
        output ``out``, the labels of :attr:`label_source` if set) and add it
        to the stage's metrics and :attr:`records`."""
        labels, results, seconds = self.solve(batch, out, batch_idx, labels=self.label_source)
        results = {name: result.scored() for name, result in results.items()}
        for name, result in results.items():
            self.registration[stage][name].update(result.pose, batch["G_gt"], result.success)
        self.records[stage].update(batch, labels, results, seconds, getattr(self, "solvers", []))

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

    def _save_hyperparameters(self, components: tuple[str, ...]) -> None:
        """``save_hyperparameters()`` of the subclass's ``__init__``, keeping the
        ``components`` arguments only as configuration. Built by LightningCLI
        (``deepi2p fit``), the hyperparameters are its config, components and
        solvers as ``{"class_path", "init_args"}``, and
        :meth:`load_from_checkpoint` rebuilds the model from them alone. Built
        in Python, the components are modules: they are left out (pass them to
        :meth:`load_from_checkpoint`), never pickled."""
        with warnings.catch_warnings():
            # a module component is dropped below, or kept as LightningCLI's config: no checkpoint holds it twice
            warnings.filterwarnings("ignore", message=r"Attribute '\w+' is an instance of `nn.Module`")
            self.save_hyperparameters(frame=inspect.currentframe().f_back)
        for name in components:
            if not _is_config(self.hparams.get(name)):
                self.hparams.pop(name, None)
                self._hparams_initial.pop(name, None)
        # settings groups as plain mappings: a checkpoint keeps them without pickling a class
        for name, value in list(self.hparams.items()):
            if is_dataclass(value):
                self.hparams[name] = self._hparams_initial[name] = as_dict(value)

    @classmethod
    def load_from_checkpoint(
        cls, checkpoint_path, map_location=None, hparams_file=None, strict=None, weights_only=None, **kwargs
    ):
        """Lightning's, with the image encoder's ImageNet weights not fetched
        (the checkpoint's replace them; a model trained with ``pretrained:
        true`` loads offline), and the settings of a checkpoint written before
        the settings groups read into them (:func:`deepi2p.upgrade.model_settings`)."""
        from ..upgrade import upgraded_checkpoint

        with without_pretrained_weights():
            return super().load_from_checkpoint(
                upgraded_checkpoint(checkpoint_path, weights_only),
                map_location,
                hparams_file,
                strict,
                weights_only,
                **kwargs,
            )

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        """Store the process's random states: training draws its augmentation
        and shuffling from them, so a run resumed from an epoch's end goes on
        exactly as the uninterrupted run would have."""
        _, keys, pos, has_gauss, gauss = np.random.get_state()
        # tensors and plain numbers only: the CLI reads checkpoints with weights_only
        numpy_state = {
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": pos,
            "has_gauss": has_gauss,
            "gauss": gauss,
        }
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
        optimizer = torch.optim.Adam(self.parameters(), lr=self.schedule.lr)
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda epoch: self.schedule.factor(epoch))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}

    def _log_registration(self, stage: str) -> None:
        best = None
        for name, metric in self.registration[stage].items():
            if metric.update_count == 0:
                continue
            result = metric.compute()
            self.registration_errors[stage][name] = metric.per_sample()
            self.registration_results[stage][name] = {key: float(value) for key, value in result.items()}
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

    def _start_epoch(self, stage: str) -> None:
        self.records[stage].reset()
        self.registration_results[stage] = {}
        self.registration_errors[stage] = {}

    def on_validation_epoch_start(self) -> None:
        self._start_epoch("val")

    def on_test_epoch_start(self) -> None:
        self._start_epoch("test")

    def on_validation_epoch_end(self) -> None:
        self._log_registration("val")

    def on_test_epoch_end(self) -> None:
        self._log_registration("test")
