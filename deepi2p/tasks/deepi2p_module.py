"""The DeepI2P classifier (paper Sec. 4) as a LightningModule."""

from __future__ import annotations

import torch
from torchmetrics import MetricCollection
from torchmetrics.classification import (
    BinaryAccuracy,
    BinaryJaccardIndex,
    BinaryPrecision,
    BinaryRecall,
    MulticlassAccuracy,
)

from ..models.decoder import Decoder
from ..models.fusion import Fusion
from ..models.heads import FrustumHead, GridHead
from ..models.image_encoders import ImageEncoder
from ..models.losses import ClassifierLoss
from ..models.point_encoders import PointEncoder
from ..solvers import Labels, OracleLabels, PoseSolver, SolverResult
from ..upgrade import as_instance
from .base import RegistrationModule, Solved
from .schedule import Schedule, Solving

COMPONENTS = ("point_encoder", "image_encoder", "fusion", "decoder")
# The checkpoint key of the solvers a model was validated with (see on_save_checkpoint).
SOLVERS_KEY = "deepi2p_solvers"


class DeepI2P(RegistrationModule):
    """Frustum and grid classification of every point (paper Sec. 4.1).

    ``forward(batch) -> {"frustum_logits": (B, 2, N), "grid_logits": (B, L, N)}``
    with ``L = (H/32)(W/32)``. The batch holds ``image (B, 3, H, W)`` in [0, 1],
    ``points (B, N, 3)``, ``features (B, N, F)``, ``K (B, 3, 3)``, ``G_gt
    (B, 4, 4)``, ``frustum_label (B, N)`` bool, ``grid_label (B, N)`` long (-1
    outside) and optionally the nodes ``nodes1 (B, M1, 3)``, ``nodes2 (B, M2, 3)``.

    Validation and test run every solver on the predictions (frustum-inside
    probabilities, or grid cells of the points predicted inside for grid
    solvers) and log their RTE / RRE (see :class:`RegistrationModule`).

    Args:
        point_encoder, image_encoder, fusion, decoder: the swappable parts; their
            channel widths must agree (checked here).
        image_size: ``(H, W)`` of the input images (multiples of 32; from the
            command line the data's ``preprocessing.image_size``, linked).
        solvers: pose solvers run in validation and test. A ``deepi2p fit``
            checkpoint rebuilds them with the model, and records their configs
            and latest validation success under ``SOLVERS_KEY`` (``deepi2p
            register``'s default solver).
        loss: the frustum loss (focal, the reference code's, or
            cross-entropy) and its weight against the grid cross-entropy's
            (:class:`~deepi2p.models.losses.ClassifierLoss`).
        frustum_context, grid_context: width of a pair context in that head
            (:class:`~deepi2p.models.heads.PairContext`: each point's decoder
            features joined with their max and mean over the pair's cloud
            before the logits); 0, the paper: each point classified from its
            own features alone.
        schedule: Adam's rate and its step decay (:class:`~deepi2p.tasks.Schedule`;
            the paper's: x0.5 every 20 epochs on KITTI, 10 on Oxford).
        solving: when validation solves (every n-th epoch, at most so many
            batches; test solves every batch) and with which labels (the
            network's, or ground truth's: :class:`~deepi2p.tasks.Solving`).
    """

    loss_names = ("loss", "frustum_loss", "grid_loss")

    def __init__(
        self,
        point_encoder: PointEncoder,
        image_encoder: ImageEncoder,
        fusion: Fusion,
        decoder: Decoder,
        image_size: tuple[int, int] = (160, 512),
        solvers: list[PoseSolver] | None = None,
        loss: ClassifierLoss = ClassifierLoss(),
        frustum_context: int = 0,
        grid_context: int = 0,
        schedule: Schedule = Schedule(),
        solving: Solving = Solving(),
    ) -> None:
        solvers = [as_instance(solver, PoseSolver) for solver in solvers or []]
        super().__init__([solver.name for solver in solvers], schedule, solving)
        self.solvers = solvers
        self._save_hyperparameters((*COMPONENTS, "solvers"))
        self.point_encoder = as_instance(point_encoder, PointEncoder)
        self.image_encoder = as_instance(image_encoder, ImageEncoder)
        self.fusion = as_instance(fusion, Fusion)
        self.decoder = as_instance(decoder, Decoder)
        # the fusion's and decoder's widths and image size are the encoders' and the data's
        self.fusion.bind(self.point_encoder.out_channels, self.image_encoder.out_channels, tuple(image_size))
        self.decoder.bind(self.point_encoder.out_channels, self.image_encoder.out_channels)

        self.image_size = tuple(image_size)
        self.frustum_head = FrustumHead(self.decoder.out_channels, frustum_context)
        self.grid_head = GridHead(self.decoder.out_channels, self.image_size, context=grid_context)
        self.loss = as_instance(loss, ClassifierLoss)

        def classification_metrics(stage: str) -> MetricCollection:
            # Precision / recall / IoU of the inside class: about 80 % of a
            # KITTI cloud is outside, so accuracy alone flatters a model.
            frustum = {
                "frustum_acc": BinaryAccuracy(),
                "frustum_precision": BinaryPrecision(),
                "frustum_recall": BinaryRecall(),
                "frustum_iou": BinaryJaccardIndex(),
            }
            return MetricCollection(frustum, prefix=f"{stage}/")

        # Keyed "<stage>_frustum" / "<stage>_grid": a bare "train" key would clash with Module.train.
        self.classification = torch.nn.ModuleDict()
        for stage in ("train", "val", "test"):
            self.classification[f"{stage}_frustum"] = classification_metrics(stage)
            self.classification[f"{stage}_grid"] = MulticlassAccuracy(
                self.grid_head.num_cells, average="micro", ignore_index=-1
            )

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        points = batch["points"]
        point = self.point_encoder(points, batch["features"], batch.get("nodes1"), batch.get("nodes2"))
        image = self.image_encoder(batch["image"])
        fused = self.fusion(image, point)
        features = self.decoder(points, point, image, fused)
        return {"frustum_logits": self.frustum_head(features), "grid_logits": self.grid_head(features)}

    def training_losses(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The training objective of ``forward``'s ``out`` on ``batch``: ``loss``,
        the configured weighted sum of ``frustum_loss`` and ``grid_loss`` (:attr:`loss`)."""
        return self.loss(out, batch)

    def _step(self, batch: dict[str, torch.Tensor], stage: str) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        out = self(batch)
        losses = self.training_losses(out, batch)
        B = batch["points"].shape[0]
        prob = out["frustum_logits"].softmax(1)[:, 1]
        frustum_metrics = self.classification[f"{stage}_frustum"]
        grid_metric = self.classification[f"{stage}_grid"]
        frustum_metrics.update(prob, batch["frustum_label"].long())
        grid_metric.update(out["grid_logits"].argmax(1), batch["grid_label"])
        self._log_losses(stage, losses, B)
        self.log_dict(frustum_metrics, on_step=False, on_epoch=True, batch_size=B)
        self.log(f"{stage}/grid_acc", grid_metric, on_step=False, on_epoch=True, batch_size=B)
        return out, losses["loss"]

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        return self._step(batch, "train")[1]

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> Solved | None:
        out, _ = self._step(batch, "val")
        return self.record_solve("val", batch, out, batch_idx) if self.should_solve("val", batch_idx) else None

    def test_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> Solved | None:
        out, _ = self._step(batch, "test")
        return self.record_solve("test", batch, out, batch_idx) if self.should_solve("test", batch_idx) else None

    def predict_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> dict[str, torch.Tensor]:
        """``frustum_prob (B, N)`` of 'inside', ``grid_prob (B, N)`` of the best
        cell and ``grid_pred (B, N)`` long, the cell of each point predicted
        inside and -1 elsewhere (a grid label, as solvers take it)."""
        out = self(batch)
        return _predictions(out)

    @torch.no_grad()
    def solve(
        self,
        batch: dict[str, torch.Tensor],
        out: dict[str, torch.Tensor],
        batch_idx: int,
        labels: OracleLabels | None = None,
    ) -> tuple[Labels, dict[str, SolverResult], dict[str, float]]:
        """Run every solver on this batch: ``(labels, results, seconds)``, keyed by
        label kind and by solver name. The labels are the network's predictions
        in ``out`` (a :class:`~deepi2p.solvers.Reclassified` solver asks the
        network again for its moved clouds), or those of the label source
        ``labels`` (:class:`~deepi2p.solvers.OracleLabels`: ground truth,
        optionally corrupted; exact labels need no second look). Used by the
        validation / test hooks and by ``deepi2p evaluate`` / ``register``."""
        if labels is None:
            given = predicted_labels(out)
            relabel = lambda moved: predicted_labels(self(moved))  # noqa: E731
        else:
            given, relabel = labels(batch, batch_idx), None
        results, seconds = self.run_solvers(batch, given, relabel)
        return given, results, seconds

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        """Keep the solvers as configs with their latest ``val/<name>/success``
        (None before a validation that ran them): what ``deepi2p register``
        defaults to, also for a model built in Python."""
        super().on_save_checkpoint(checkpoint)
        metrics = self._trainer.callback_metrics if self._trainer is not None else {}

        def success(name: str) -> float | None:
            value = metrics.get(f"val/{name}/success")
            return None if value is None else float(value)

        checkpoint[SOLVERS_KEY] = [
            {"name": s.name, "config": s.config, "val_success": success(s.name)} for s in self.solvers
        ]


def _predictions(out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    frustum_prob = out["frustum_logits"].softmax(1)[:, 1]
    grid_prob, grid_cell = out["grid_logits"].softmax(1).max(1)
    grid_pred = torch.where(frustum_prob > 0.5, grid_cell, torch.full_like(grid_cell, -1))
    return {"frustum_prob": frustum_prob, "grid_prob": grid_prob, "grid_pred": grid_pred}


def predicted_labels(out: dict[str, torch.Tensor]) -> Labels:
    """The solvers' labels from the network's output: ``frustum`` (B, N) the
    probability of 'inside', ``grid`` (B, N) the most likely cell (-1 where
    the point is more likely outside)."""
    predicted = _predictions(out)
    return {"frustum": predicted["frustum_prob"], "grid": predicted["grid_pred"]}
