"""Lightning callbacks that write the paper's figures into the run folder."""

from __future__ import annotations

from pathlib import Path

import torch
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.loggers import WandbLogger

from .figures import classification_figure, error_histograms, solver_iterations_figure


class FigureCallback(Callback):
    """After each validation epoch, writes into the run folder's ``figures/``
    ``epoch_XXX_classification.png`` (Fig. 5, first validation pair),
    ``epoch_XXX_iterations.png`` (Fig. 3: the inverse-projection solver's LM
    iterations on that pair with the model's labels) and, when solvers ran,
    ``epoch_XXX_histograms.png`` (Fig. 4), and logs them to wandb when a
    WandbLogger is attached.

    Args:
        every_n_epochs: write figures every n-th validation epoch.
    """

    def __init__(self, every_n_epochs: int = 1) -> None:
        self.every_n_epochs = every_n_epochs
        self._first_batch: dict | None = None

    def _due(self, trainer: Trainer) -> bool:
        return not trainer.sanity_checking and (trainer.current_epoch + 1) % self.every_n_epochs == 0 and trainer.is_global_zero

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        if batch_idx == 0 and self._due(trainer):
            self._first_batch = batch

    # on_validation_end, not _epoch_end: the module's epoch-end hook (which
    # computes the per-pair errors) runs after the callbacks' one.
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
                    batch["image"][0], batch["points"][0], batch["G_gt"][0], batch["K"][0],
                    batch["frustum_label"][0], pred, folder / f"{epoch}_classification.png",
                    title=f"epoch {trainer.current_epoch}: frustum classification",
                )
                solvers = getattr(pl_module, "solvers", [])
                if solvers and hasattr(pl_module, "solver_labels"):
                    labels = pl_module.solver_labels(batch, out, 0)
                    path = solver_iterations_figure(solvers, batch, labels, folder / f"{epoch}_iterations.png")
                    if path is not None:
                        written["iterations"] = path
        errors = getattr(pl_module, "registration_errors", {}).get("val", {})
        if errors:
            per_solver = {name: {k: v.cpu().numpy() for k, v in e.items()} for name, e in errors.items()}
            written["histograms"] = error_histograms(per_solver, folder / f"{epoch}_histograms.png")
        for logger in trainer.loggers:
            if isinstance(logger, WandbLogger):
                # one key per figure: wandb expects the images of a key to share a size
                for name, path in written.items():
                    logger.log_image(key=f"figures/{name}", images=[str(path)], step=trainer.global_step)
