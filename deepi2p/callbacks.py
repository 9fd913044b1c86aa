"""Lightning callbacks: the per-pair record of the solved validation / test pairs (what ``deepi2p
evaluate`` writes), the paper's figures and the predicted labels into the run folder, a
checkpoint callback whose ``last.ckpt`` ends at the final step, and a progress bar with the
whole run's ETA."""

from __future__ import annotations

import io
import math
import time
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch import Callback, LightningModule, Trainer, callbacks
from lightning.pytorch.callbacks import BasePredictionWriter, TQDMProgressBar
from lightning.pytorch.loggers import WandbLogger

from .figures import classification_figure, error_histograms, solver_iterations_figure
from .files import SHIPPED_WEIGHTS, write_atomic
from .geometry import RegistrationMetrics, invert, pose_yaw, registration_success
from .tasks.base import STAGES, Solved


class ModelCheckpoint(callbacks.ModelCheckpoint):
    """Lightning's ``ModelCheckpoint`` whose ``last.ckpt`` holds the final
    weights once training ends.

    Lightning writes ``last.ckpt`` only together with another checkpoint, so
    with ``every_n_train_steps`` a finished run would keep the weights of its last
    multiple of that interval (configs/synthetic.yaml: step 1600 of 1628), and ``deepi2p
    evaluate --ckpt_path .../last.ckpt`` would evaluate stale weights. At the end
    of training this one writes ``last.ckpt`` again when the final step has
    not been saved. Under ``fast_dev_run``, which promises no checkpoints, it
    writes none: Lightning's own ``on_train_end`` would write a last
    checkpoint there (``last-v1.ckpt`` beside a real run's ``last.ckpt`` in
    the same folder), and ``--ckpt_path last`` resumes from the newest one.
    """

    def on_train_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if trainer.fast_dev_run:
            return
        super().on_train_end(trainer, pl_module)
        if self.save_last and trainer.global_step != self._last_global_step_saved:
            self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))


class RunProgressBar(TQDMProgressBar):
    """Lightning's progress bar with the whole run's progress beside each
    epoch's: ``run`` (per cent of the planned steps, or of ``max_time`` when
    that ends the run first) and ``eta`` (wall time left, validation
    included, from the pace so far). Lightning's own bar times one epoch."""

    def on_train_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        super().on_train_start(trainer, pl_module)
        self._started = time.monotonic()
        self._first_step = trainer.global_step

    def get_metrics(self, trainer: Trainer, pl_module: LightningModule) -> dict:
        metrics = super().get_metrics(trainer, pl_module)
        done = run_fraction(trainer, self._first_step)
        if done > 0:
            elapsed = time.monotonic() - self._started
            metrics["run"] = f"{done:.0%}"
            metrics["eta"] = _clock(elapsed * (1 - done) / done)
        return metrics


def run_fraction(trainer: Trainer, first_step: int = 0) -> float:
    """Share of the run done, in [0, 1]: steps taken since ``first_step`` of
    those planned, or the time used of ``max_time`` where that is further."""
    planned = trainer.estimated_stepping_batches - first_step
    done = (trainer.global_step - first_step) / planned if planned and planned != float("inf") else 0.0
    timer = next((c for c in trainer.callbacks if isinstance(c, callbacks.Timer)), None)
    limit = timer.time_remaining("train") if timer is not None else None
    if limit is not None and timer.time_elapsed("train") > 0:
        done = max(done, timer.time_elapsed("train") / (timer.time_elapsed("train") + limit))
    return min(max(done, 0.0), 1.0)


def _clock(seconds: float) -> str:
    minutes, secs = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}"


def _pose_columns(prefix: str, pose: torch.Tensor) -> dict[str, float]:
    """A ``(4, 4)`` pose as 16 row-major columns ``<prefix>_<row><col>``."""
    return {f"{prefix}_{r}{c}": float(pose[r, c]) for r in range(4) for c in range(4)}


class PairRecord:
    """One stage's solves over a split, pair by pair: each pair's identifiers,
    true heading, signed heading error and the accuracy of the frustum labels
    the solvers were given; each solver's total time; those labels' accuracy
    and inside-class IoU over the split; the first batch for the figures; each
    pair's predicted and true pose, ``G_pred_<row><col>`` and
    ``G_gt_<row><col>`` (16 values each, the pose a failed solve is scored
    at), from which its errors can be recomputed apart from the metrics; and,
    once :meth:`compute` has run, each solver's summary (:attr:`results`, the
    :class:`~deepi2p.geometry.RegistrationMetrics` the module logs) and
    per-pair errors (:attr:`errors`). What ``deepi2p evaluate`` writes. Per
    process: under DDP each rank holds its own pairs and per-pair errors (the
    summaries are over every rank's pairs, as the logged metrics are)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.pairs: dict[str, list[dict]] = {}
        self.seconds: dict[str, float] = {}
        self.correct = self.total = self.intersection = self.union = 0
        self.first: dict = {}
        self.metrics: dict[str, RegistrationMetrics] = {}
        self.results: dict[str, dict[str, float]] = {}
        self.errors: dict[str, dict[str, torch.Tensor]] = {}

    def update(self, solved: Solved, solvers: list = ()) -> None:
        """Add one solved batch (what a validation / test step returns); ``solvers``: the model's, for the figures."""
        batch, labels, results, seconds = solved
        for name, result in results.items():
            if name not in self.metrics:
                self.metrics[name] = RegistrationMetrics().to(batch["G_gt"].device)
            self.metrics[name].update(result.pose, batch["G_gt"], result.success)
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

    def compute(self) -> None:
        """Each solver's summary into :attr:`results` (floats: ``n``,
        ``rte_mean``, ..., ``success_rate``, ``failure_rate``, see
        :class:`~deepi2p.geometry.RegistrationMetrics`) and its per-pair
        ``rte``, ``rre``, ``rre_geodesic`` and ``solved`` ``(n,)`` tensors into
        :attr:`errors`, in the order of the pairs. Under DDP every rank calls it
        (the summaries gather the ranks' pairs)."""
        for name, metric in self.metrics.items():
            self.results[name] = {key: float(value) for key, value in metric.compute().items()}
            self.errors[name] = metric.per_sample()

    def rows(self) -> list[dict]:
        """One row per pair and solver, after :meth:`compute`: the pair's
        record with its ``rte``, ``rre``, ``rre_geodesic`` and ``success``
        (a pair whose solve failed is no success)."""
        rows = []
        for name, pairs in self.pairs.items():
            error = self.errors[name]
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


class RegistrationRecorder(Callback):
    """Keeps the pairs a registration model solves in validation and test: the
    :class:`~deepi2p.tasks.base.Solved` batches its steps
    return, per stage in a :class:`PairRecord` of :attr:`records`, begun
    afresh each epoch and computed at its end (the rows, summaries and
    per-pair errors of the last epoch stay until the next one starts).
    :func:`deepi2p.scoring.evaluate` attaches one to its ``Trainer.test``;
    other outputs of the steps (none, a loss) are passed over.

    Args:
        stages: the stages recorded, of ``val`` and ``test``.
    """

    def __init__(self, stages: tuple[str, ...] = STAGES) -> None:
        if not set(stages) <= set(STAGES):
            raise ValueError(f"RegistrationRecorder: stages are of {STAGES}, got {stages}")
        self.records = {stage: PairRecord() for stage in stages}

    def _start(self, stage: str) -> None:
        if stage in self.records:
            self.records[stage].reset()

    def _add(self, stage: str, pl_module: LightningModule, outputs: Any) -> None:
        if stage in self.records and isinstance(outputs, Solved):
            self.records[stage].update(outputs, getattr(pl_module, "solvers", []))

    def _end(self, stage: str) -> None:
        if stage in self.records:
            self.records[stage].compute()

    def on_validation_epoch_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._start("val")

    def on_test_epoch_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._start("test")

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        self._add("val", pl_module, outputs)

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        self._add("test", pl_module, outputs)

    def on_validation_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._end("val")

    def on_test_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._end("test")


class FigureCallback(RegistrationRecorder):
    """After each validation epoch, writes into the run folder's ``figures/``
    ``epoch_XXX_classification.png`` (Fig. 5, first validation pair),
    ``epoch_XXX_iterations.png`` (Fig. 3: the inverse-projection solver's LM
    iterations on that pair with the model's labels) and, when solvers ran,
    ``epoch_XXX_histograms.png`` (Fig. 4, the errors of the validation pairs
    it records as a :class:`RegistrationRecorder`), and logs them to wandb
    when a WandbLogger is attached.

    Args:
        every_n_epochs: write figures every n-th validation epoch.
    """

    def __init__(self, every_n_epochs: int = 1) -> None:
        super().__init__(stages=("val",))
        self.every_n_epochs = every_n_epochs
        self._first_batch: dict | None = None

    def _due(self, trainer: Trainer) -> bool:
        return (
            not trainer.sanity_checking
            and (trainer.current_epoch + 1) % self.every_n_epochs == 0
            and trainer.is_global_zero
        )

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        super().on_validation_batch_end(trainer, pl_module, outputs, batch, batch_idx, dataloader_idx)
        if batch_idx == 0 and self._due(trainer):
            self._first_batch = batch

    # on_validation_end, after the epoch-end hooks: the record's per-pair errors are computed
    def on_validation_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if not self._due(trainer):
            return
        folder = Path(trainer.log_dir or trainer.default_root_dir) / "figures"
        epoch = f"epoch_{trainer.current_epoch:03d}"
        written = {}
        batch, self._first_batch = self._first_batch, None
        if batch is not None:
            with torch.no_grad():
                out = pl_module(batch)
            if isinstance(out, dict) and "frustum_logits" in out:
                pred = out["frustum_logits"][0].argmax(0).bool()
                written["classification"] = classification_figure(
                    batch["image"][0],
                    batch["points"][0],
                    batch["G_gt"][0],
                    batch["K"][0],
                    batch["frustum_label"][0],
                    pred,
                    folder / f"{epoch}_classification.png",
                    title=f"epoch {trainer.current_epoch}: frustum classification",
                )
                solvers = getattr(pl_module, "solvers", [])
                if solvers:
                    from .tasks.deepi2p_module import predicted_labels

                    labels = predicted_labels(out)
                    path = solver_iterations_figure(solvers, batch, labels, folder / f"{epoch}_iterations.png")
                    if path is not None:
                        written["iterations"] = path
        errors = self.records["val"].errors
        if errors:
            per_solver = {name: {k: v.cpu().numpy() for k, v in e.items()} for name, e in errors.items()}
            written["histograms"] = error_histograms(per_solver, folder / f"{epoch}_histograms.png")
        for logger in trainer.loggers:
            if isinstance(logger, WandbLogger):
                # one key per figure: wandb expects the images of a key to share a size
                for name, path in written.items():
                    logger.log_image(key=f"figures/{name}", images=[str(path)], step=trainer.global_step)


# what a prediction file keeps of its batch, beside the predictions: the
# points the labels belong to (the sampled, perturbed cloud), how to map them
# back (G_r), the ground truth where the data has it and which pair they came from
PREDICTION_CONTEXT = ("points", "G_r", "G_gt", "K", "frustum_label", "sequence", "image_frame", "cloud_frame")


class PredictionWriter(BasePredictionWriter):
    """``deepi2p predict`` writes each batch's predictions to
    ``<run folder>/predictions/batch_XXXXX.pt`` (``torch.load`` it): the
    module's ``predict_step`` output (``frustum_prob``, ``grid_prob``,
    ``grid_pred``) and, from the batch, :data:`PREDICTION_CONTEXT`. Each file is
    written atomically; DDP ranks write their own batches (``rank_R`` in the name).
    A folder that already holds prediction files is refused, not overwritten.

    Args:
        output_dir: folder for the files (default: ``predictions/`` in the run folder).
    """

    def __init__(self, output_dir: str | None = None) -> None:
        super().__init__(write_interval="batch")
        self.output_dir = output_dir
        self.written = 0

    @staticmethod
    def _rank(trainer: Trainer) -> str:
        return f"_rank_{trainer.global_rank}" if trainer.world_size > 1 else ""

    def folder(self, trainer: Trainer) -> Path:
        return (
            Path(self.output_dir)
            if self.output_dir
            else Path(trainer.log_dir or trainer.default_root_dir) / "predictions"
        )

    def on_predict_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self.written = 0
        # each DDP rank checks only its own files: another rank may already be writing
        earlier = sorted(self.folder(trainer).glob(f"batch_*{self._rank(trainer)}.pt"))
        if earlier:
            raise FileExistsError(
                f"{self.folder(trainer)}: {len(earlier)} prediction file(s) of an earlier run are there; "
                "write elsewhere (--trainer.default_root_dir, or the loggers' save_dir) or remove them"
            )

    def write_on_batch_end(
        self, trainer, pl_module, prediction: Any, batch_indices, batch, batch_idx: int, dataloader_idx: int = 0
    ) -> None:
        record = {k: v.detach().cpu() if torch.is_tensor(v) else v for k, v in dict(prediction).items()}
        record.update(
            {
                k: batch[k].detach().cpu() if torch.is_tensor(batch[k]) else batch[k]
                for k in PREDICTION_CONTEXT
                if k in batch
            }
        )
        buffer = io.BytesIO()
        torch.save(record, buffer)
        write_atomic(self.folder(trainer) / f"batch_{batch_idx:05d}{self._rank(trainer)}.pt", buffer.getvalue())
        self.written += 1

    def on_predict_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if trainer.is_global_zero:
            print(f"wrote {self.written} batch file(s) of predictions to {self.folder(trainer)}")


class InitWeights(Callback):
    """Start training from another run's weights: fine-tuning, e.g. a
    synthetic-world checkpoint on a few real frames. Only the network's
    weights are taken (not its optimiser, epoch or schedule), once, when a
    fit starts from scratch; a run resumed with ``--ckpt_path`` keeps its own.

    Args:
        checkpoint: a ``.ckpt`` of the same model class and configuration, or
            ``shipped``: the weights installed with the package
            (:data:`deepi2p.files.SHIPPED_WEIGHTS`), found from any directory.
    """

    def __init__(self, checkpoint: str) -> None:
        self.checkpoint = checkpoint

    def on_fit_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if trainer.ckpt_path is not None or trainer.global_step > 0:
            return
        path = SHIPPED_WEIGHTS if self.checkpoint == "shipped" else Path(self.checkpoint)
        if not path.is_file():
            raise FileNotFoundError(f"InitWeights: {path}: checkpoint not found")
        state = torch.load(path, map_location=pl_module.device, weights_only=False).get("state_dict")
        if state is None:
            raise ValueError(f"InitWeights: {path} holds no state_dict (not a Lightning checkpoint)")
        # A checkpoint's state_dict holds the network alone (the metrics' states are not persistent).
        missing, unexpected = pl_module.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise ValueError(
                f"InitWeights: {path} does not fit this model: missing {missing[:5]}, "
                f"unexpected {unexpected[:5]} (of {len(missing)} / {len(unexpected)})"
            )
