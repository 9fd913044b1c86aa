"""``deepi2p evaluate``: run a split through a model and its pose solvers, in
the model's own test loop (``Trainer.test``; the per-pair record is that of a
:class:`~deepi2p.callbacks.RegistrationRecorder` attached to it, a
:class:`~deepi2p.callbacks.PairRecord`).

The model and data come from :func:`deepi2p.build.build` (a ``deepi2p fit``
config and a checkpoint, or a checkpoint alone); a model's ``solving.oracle``
(:class:`~deepi2p.solvers.OracleLabels`) gives its solvers the ground-truth
labels instead of the network's, optionally corrupted. An
:class:`EvaluationWriter` gathers the test run's pairs and writes:

- ``metrics.json``: per solver ``n``, ``rte_mean``, ``rte_std``, ``rte_median``,
  ``rre_mean``, ``rre_std``, ``rre_median``, ``rre_geodesic_mean``,
  ``success_rate`` (a failed solve is never a success), ``failure_rate`` (the
  share of solves the solver reported as failed), ``time_per_frame``; and ``frustum_accuracy`` and
  ``frustum_iou`` (inside class) of the frustum labels the solvers were given
  (the model's predictions at 0.5, or the oracle labels after corruption);
- ``per_sample.csv``: one row per pair and solver, with its identifiers, the
  true heading, the signed heading error, the pair's frustum accuracy and its
  predicted and true pose (``G_pred_00`` .. ``G_pred_33``, ``G_gt_00`` ..
  ``G_gt_33``: a failed solve's pose is the identity it is scored at);
- ``histograms.png`` (Fig. 4), ``classification.png`` (Fig. 5, first pair),
  ``iterations.png`` (Fig. 3, the first inverse-projection solver on that pair),
  ``yaw_errors.png`` (the signed heading errors) and ``accuracy_by_yaw.png``
  (frustum accuracy and success binned by the true heading).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import math
import warnings
from pathlib import Path

import torch
from lightning.pytorch import LightningDataModule, LightningModule, Trainer

from .callbacks import RegistrationRecorder
from .datasets.datamodules import training_places
from .errors import UserError
from .files import write_atomic
from .geometry import random_yaw_pose, registration_errors, registration_success
from .trainer import check_device

SUMMARY_KEYS = (
    "n",
    "rte_mean",
    "rte_std",
    "rte_median",
    "rre_mean",
    "rre_std",
    "rre_median",
    "rre_geodesic_mean",
    "rre_geodesic_median",
    "success_rate",
    "failure_rate",
)


class EvaluationWriter(RegistrationRecorder):
    """Gathers the pairs a test run solves (the rows its test step returns)
    and at its end writes ``metrics.json``, ``per_sample.csv`` and the figures
    into ``output`` (:func:`write_outputs`; None: writes nothing); the summary,
    rows and first batch stay in :attr:`summary`, :attr:`rows`, :attr:`first`.

    Args:
        output: the folder written; refused at the run's start when it holds
            a ``metrics.json`` and ``overwrite`` is false.
        split: the split scored, as metrics.json records it.
        extra: more of metrics.json (the checkpoint, the oracle, the places).
    """

    def __init__(self, output: str | None = None, overwrite: bool = False, split: str = "test", extra=None) -> None:
        super().__init__(stages=("test",))
        self.output, self.split, self.extra = None if output is None else Path(output), split, dict(extra or {})
        if self.output is not None:
            self.check_output(self.output, overwrite)
        self.summary: dict = {}
        self.rows: list[dict] = []
        self.first: dict = {}

    @staticmethod
    def check_output(output: str | Path, overwrite: bool) -> None:
        """A :class:`UserError` when ``output`` holds an evaluation and ``overwrite`` is false."""
        if (Path(output) / "metrics.json").exists() and not overwrite:
            raise UserError(f"{Path(output) / 'metrics.json'} exists: choose another --output or pass --overwrite true")

    def on_test_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        record = self.records["test"]
        summary = {
            "split": self.split,
            "frustum_accuracy": record.correct / record.total if record.total else None,
            "frustum_iou": record.intersection / record.union if record.union else None,
            "solvers": {},
            # everything the test loop logged (losses, a depth network's errors, ...)
            "logged": {name: float(value) for name, value in trainer.callback_metrics.items() if value.numel() == 1},
        }
        for name, computed in record.results.items():
            entry = {key: computed[key] for key in SUMMARY_KEYS}
            entry["n"] = int(entry["n"])
            entry["time_per_frame"] = record.seconds[name] / max(entry["n"], 1)
            summary["solvers"][name] = entry
        self.summary, self.rows, self.first = summary | self.extra, record.rows(), record.first
        if self.output is not None:
            write_outputs(self.output, self.summary, self.rows, self.first)


def evaluate(
    model: LightningModule,
    datamodule: LightningDataModule,
    split: str = "test",
    max_batches: int | None = None,
    device: str = "cpu",
    trainer: Trainer | None = None,
    writer: EvaluationWriter | None = None,
) -> tuple[dict, list[dict], dict]:
    """Evaluate ``model`` on a split of ``datamodule`` through its own test
    loop (Lightning's ``Trainer.test``: the ``test_step`` that ``deepi2p fit``
    runs, its solvers given the network's labels or, with the model's
    ``solving.oracle``, ground truth's), gathered by ``writer`` (default: one
    that writes nothing) in ``trainer`` (default: a quiet one on ``device``,
    ``max_batches`` batches).

    Returns ``(summary, rows, first)``: the metrics.json content, per-pair rows and
    the first batch with its labels (for the classification figure)."""
    if split not in ("val", "test"):
        raise UserError(f"--split must be val or test, got {split!r}")
    writer = writer or EvaluationWriter(split=split)
    if trainer is None:
        target = check_device(device)
        trainer = Trainer(
            accelerator={"cuda": "gpu"}.get(target.type, target.type),
            devices=[target.index] if target.index is not None else 1,
            logger=False,
            enable_checkpointing=False,
            enable_model_summary=False,
            limit_test_batches=1.0 if max_batches is None else max_batches,
        )
    datamodule.setup("validate" if split == "val" else "test")
    loader = datamodule.val_dataloader() if split == "val" else datamodule.test_dataloader()
    trainer.callbacks.append(writer)
    try:
        with quiet_lightning():
            trainer.test(model, dataloaders=loader, verbose=False)
    finally:
        trainer.callbacks.remove(writer)
    return writer.summary, writer.rows, writer.first


@contextlib.contextmanager
def quiet_lightning():
    """Lightning's start-up lines (accelerators, tips, batch limits) and its
    pytree deprecation warning left out of an evaluation's output."""
    logger = logging.getLogger("lightning.pytorch")
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)")
            yield
    finally:
        logger.setLevel(level)


def place_record(datamodule, split: str, checkpoint: dict | None) -> dict:
    """The places of the scored ``split`` (``<root folder>/<place>``), those
    the ``checkpoint``'s model trained on (None: not recorded, or no
    checkpoint) and the places they share: what metrics.json says of whether
    a number comes from places the weights have seen."""
    scored = datamodule.places(split) if hasattr(datamodule, "places") else []
    trained = training_places(checkpoint) if checkpoint is not None else None
    shared = sorted(set(scored) & set(trained)) if trained is not None else None
    return {"scored": scored, "trained": trained, "shared_with_training": shared}


def trained_places_warning(record: dict, ckpt_path: str, split: str) -> str | None:
    """What to warn of a :func:`place_record` whose scored places the weights trained on (None: nothing)."""
    shared = record["shared_with_training"]
    if not shared:
        return None
    return (
        f"{ckpt_path} was trained on {', '.join(shared)}, which the {split} split scores: "
        "its numbers are not for unseen places"
    )


def trivial_baselines(datamodule, split: str = "test", seed: int = 0) -> dict:
    """What a model that learned nothing scores on ``split``: the accuracy of
    labelling every point outside, and the success rates of two guessed poses:
    the unperturbed one (identity: what the augmentation is centred on) and a
    random yaw drawn from the augmentation's own yaw range."""
    loader = datamodule.test_dataloader() if split == "test" else datamodule.val_dataloader()
    augmentation = getattr(datamodule, "options", {}).get("augmentation")
    yaw_range = float(augmentation.rotation_range[1]) if augmentation is not None else math.pi
    generator = torch.Generator().manual_seed(seed)
    outside = total = pairs = 0
    successes = {"identity": 0, "random_yaw": 0}
    for batch in loader:
        labels = batch["frustum_label"].bool()
        outside += int((~labels).sum())
        total += labels.numel()
        guesses = {
            "identity": torch.eye(4).expand(len(labels), 4, 4),
            "random_yaw": random_yaw_pose(len(labels), yaw_range, (0.0, 0.0, 0.0), generator=generator),
        }
        for name, guess in guesses.items():
            errors = registration_errors(guess, batch["G_gt"])
            successes[name] += int(registration_success(errors["rte"], errors["rre"]).sum())
        pairs += len(labels)
    return {
        "all_outside_accuracy": outside / max(total, 1),
        "inside_fraction": 1 - outside / max(total, 1),
        "identity_success_rate": successes["identity"] / max(pairs, 1),
        "random_yaw_success_rate": successes["random_yaw"] / max(pairs, 1),
        "random_yaw_range": yaw_range,
    }


def format_table(summary: dict) -> str:
    """The metrics as a fixed-width table for the terminal."""
    header = (
        f"{'solver':<28} {'n':>5} {'RTE mean':>9} {'RTE med':>8} {'RRE mean':>9} {'RRE med':>8} {'success':>8} "
        f"{'failed':>7} {'s/frame':>8}"
    )
    lines = [header, "-" * len(header)]
    for name, m in summary["solvers"].items():
        lines.append(
            f"{name:<28} {m['n']:>5d} {m['rte_mean']:>9.3f} {m['rte_median']:>8.3f} {m['rre_mean']:>9.3f} "
            f"{m['rre_median']:>8.3f} {m['success_rate']:>8.1%} {m['failure_rate']:>7.1%} {m['time_per_frame']:>8.3f}"
        )
    if summary.get("frustum_accuracy") is not None:
        lines.append(
            f"labels given to the solvers: frustum accuracy {summary['frustum_accuracy']:.2%}, "
            f"inside-class IoU {summary['frustum_iou'] or 0.0:.2%}"
        )
    return "\n".join(lines)


def write_outputs(output: Path, summary: dict, rows: list[dict], first: dict) -> None:
    """metrics.json (atomically), per_sample.csv and the figures into ``output``."""
    from .figures import (
        accuracy_by_yaw,
        classification_figure,
        error_histograms,
        solver_iterations_figure,
        yaw_error_histogram,
    )

    table = io.StringIO(newline="")
    writer = csv.DictWriter(table, fieldnames=list(rows[0]) if rows else ["solver"])
    writer.writeheader()
    writer.writerows(rows)
    write_atomic(output / "per_sample.csv", table.getvalue().encode())
    errors: dict[str, dict[str, list]] = {}
    for row in rows:
        entry = errors.setdefault(row["solver"], {"rte": [], "rre": [], "yaw_error": [], "success": []})
        entry["rte"].append(row["rte"])
        entry["rre"].append(row["rre"])
        entry["yaw_error"].append(row["yaw_error_deg"])
        entry["success"].append(row["success"])
    if errors:
        error_histograms(errors, output / "histograms.png")
        yaw_error_histogram({name: e["yaw_error"] for name, e in errors.items()}, output / "yaw_errors.png")
        # the pairs of one solver: each solver sees the same pairs and labels
        pairs = [row for row in rows if row["solver"] == rows[0]["solver"]]
        accuracy_by_yaw(
            [row["true_yaw_deg"] for row in pairs],
            [row["frustum_accuracy"] for row in pairs],
            {name: e["success"] for name, e in errors.items()},
            output / "accuracy_by_yaw.png",
        )
    if first:
        batch = first["batch"]
        classification_figure(
            batch["image"][0],
            batch["points"][0],
            batch["G_gt"][0],
            batch["K"][0],
            batch["frustum_label"][0],
            first["frustum"][0],
            output / "classification.png",
        )
        solver_iterations_figure(first.get("solvers", []), batch, first["labels"], output / "iterations.png")
    # metrics.json last: its presence says the evaluation finished.
    write_atomic(output / "metrics.json", (json.dumps(_finite(summary), indent=2) + "\n").encode())


def _finite(value):
    # JSON has no Infinity: failed solves give infinite means, written as null.
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
