"""The Trainer of ``deepi2p fit`` (and of any script that trains a config's
model): Lightning's ``Trainer``, counted batch limits typed as counts, bf16
only where the CPU computes it natively; where a run's ``last.ckpt`` is, and
which torch devices this machine has."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch import Trainer
from lightning.pytorch.callbacks import ProgressBar

from .errors import UserError

log = logging.getLogger(__name__)


def find_last_checkpoint(roots: list[Path]) -> Path | None:
    """The newest ``last*.ckpt`` below any of ``roots`` (each run version keeps its own)."""
    found = [p for root in roots if root.is_dir() for p in root.rglob("last*.ckpt")]
    return max(found, key=lambda p: p.stat().st_mtime) if found else None


def check_device(name: str) -> torch.device:
    """``name`` as a torch device this machine has, or a UserError saying why not."""
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise UserError(f"--device {name}: not a torch device (cpu, cuda, cuda:1, mps)") from None
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if device.type == "cuda" and count == 0:
        raise UserError(f"--device {name}: this machine has no usable CUDA GPU; use --device cpu")
    if device.type == "cuda" and device.index is not None and device.index >= count:
        raise UserError(f"--device {name}: this machine has {count} CUDA GPU(s) (cuda:0 to cuda:{count - 1})")
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise UserError(f"--device {name}: MPS is not available here; use --device cpu")
    if device.type not in ("cpu", "cuda", "mps"):
        raise UserError(f"--device {name}: use cpu, cuda or mps")
    return device


def cpu_has_bf16() -> bool:
    """Whether this CPU computes bf16 natively (oneDNN: AVX512-BF16 or AMX)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


BF16 = ("bf16-mixed", "bf16-true", "bf16")


class DeepI2PTrainer(Trainer):
    """Lightning's ``Trainer`` with ``limit_{train,val,test,predict}_batches``
    typed int before float, so that ``--trainer.limit_val_batches 1`` (or
    ``limit_val_batches: 1`` in YAML) means one batch, as ``Trainer(limit_val_batches=1)``
    does in Python. Lightning annotates them ``float | int``, and the parser,
    taking the first type that fits, turns ``1`` into ``1.0``: every batch.
    ``1.0`` still means all of them, ``0.25`` a quarter.

    A bf16 ``precision`` on a CPU without native bf16 (AVX512-BF16 or AMX)
    trains in ``32-true`` instead, with a warning: there oneDNN emulates bf16,
    far slower than float32 (benchmarks/RESULTS.md, "Training step of the demo
    on a CPU"). ``bf16_fallback: false`` keeps bf16.
    ``enable_progress_bar: false`` also drops a config's progress-bar callback
    (:class:`~deepi2p.callbacks.RunProgressBar`).

    Args:
        bf16_fallback: train in ``32-true`` where bf16 would be emulated on the CPU.
        limit_train_batches: training batches per epoch: an int is a count
            (1 = one batch), a float a fraction (1.0 = all). Default: all.
        limit_val_batches: validation batches, counted or as a fraction. Default: all.
        limit_test_batches: test batches, counted or as a fraction. Default: all.
        limit_predict_batches: prediction batches, counted or as a fraction. Default: all.
    """

    def __init__(
        self,
        *args: Any,
        limit_train_batches: int | float | None = None,
        limit_val_batches: int | float | None = None,
        limit_test_batches: int | float | None = None,
        limit_predict_batches: int | float | None = None,
        bf16_fallback: bool = True,
        **kwargs: Any,
    ) -> None:
        accelerator = kwargs.get("accelerator", "auto")
        on_cpu = accelerator == "cpu" or (accelerator == "auto" and not torch.cuda.is_available())
        if bf16_fallback and str(kwargs.get("precision")) in BF16 and on_cpu and not cpu_has_bf16():
            log.warning(
                "trainer.precision %s: this CPU has no native bf16 (AVX512-BF16 / AMX), where bf16 is emulated at "
                "about a tenth of float32's speed; training in 32-true (--trainer.bf16_fallback false keeps bf16)",
                kwargs["precision"],
            )
            kwargs["precision"] = "32-true"
        callbacks = kwargs.get("callbacks")
        if kwargs.get("enable_progress_bar") is False and callbacks:
            # Lightning refuses a bar callback with the bar turned off: off wins
            callbacks = callbacks if isinstance(callbacks, list) else [callbacks]
            kwargs["callbacks"] = [c for c in callbacks if not isinstance(c, ProgressBar)]
        super().__init__(
            *args,
            limit_train_batches=limit_train_batches,
            limit_val_batches=limit_val_batches,
            limit_test_batches=limit_test_batches,
            limit_predict_batches=limit_predict_batches,
            **kwargs,
        )
