"""The Direct Regression baseline (paper supp. C.2): the pose from global features."""

from __future__ import annotations

import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from torch import nn

from ..geometry import make_pose
from ..models.image_encoders import ImageEncoder
from ..models.point_encoders import PointEncoder
from ..solvers.base import SolverResult
from ..upgrade import as_instance
from .base import RegistrationModule, Solved
from .schedule import Schedule

COMPONENTS = ("point_encoder", "image_encoder")


class DirectRegression(RegistrationModule):
    """Regress the pose from the global point and image features (supp. C.2).

    ``[P3, I3]`` -> MLP -> translation ``t^ (B, 3)`` and axis-angle ``e^ (B, 3)``;
    ``forward(batch) -> G (B, 4, 4)``, point-cloud frame -> camera frame. Loss
    ``||t^ - t|| + rotation_weight ||f(e^) - R||_F`` against ``G_gt``, with
    ``f`` kornia's axis-angle to rotation. Its errors are logged like a
    solver's, as ``<stage>/regression/rte`` etc.

    Args:
        point_encoder, image_encoder: as in :class:`DeepI2P`.
        hidden: widths of the MLP's hidden layers.
        rotation_weight: weight of the rotation term.
        schedule: Adam's rate and its step decay (:class:`~deepi2p.tasks.Schedule`).
    """

    method = "regression"
    loss_names = ("loss", "translation_loss", "rotation_loss")

    def __init__(
        self,
        point_encoder: PointEncoder,
        image_encoder: ImageEncoder,
        hidden: tuple[int, ...] = (512, 256),
        rotation_weight: float = 1.0,
        schedule: Schedule = Schedule(),
    ) -> None:
        super().__init__([self.method], schedule)
        self._save_hyperparameters(COMPONENTS)
        self.point_encoder = as_instance(point_encoder, PointEncoder)
        self.image_encoder = as_instance(image_encoder, ImageEncoder)
        self.rotation_weight = rotation_weight
        widths = [self.point_encoder.out_channels[2] + self.image_encoder.out_channels[2], *hidden]
        layers: list[nn.Module] = []
        for c_in, c_out in zip(widths[:-1], widths[1:]):
            layers += [nn.Linear(c_in, c_out), nn.BatchNorm1d(c_out), nn.ReLU(inplace=True)]
        self.regressor = nn.Sequential(*layers, nn.Linear(widths[-1], 6))

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        point = self.point_encoder(batch["points"], batch["features"], batch.get("nodes1"), batch.get("nodes2"))
        image = self.image_encoder(batch["image"])
        out = self.regressor(torch.cat([point.P3, image.I3], 1))
        return make_pose(axis_angle_to_rotation_matrix(out[:, 3:]), out[:, :3])

    def loss(self, G: torch.Tensor, G_gt: torch.Tensor) -> dict[str, torch.Tensor]:
        """``loss``, ``translation`` and ``rotation`` terms (batch means) of
        predicted poses ``G (B, 4, 4)`` against ``G_gt (B, 4, 4)``."""
        G_gt = G_gt.to(G.dtype)
        translation = torch.linalg.norm(G[:, :3, 3] - G_gt[:, :3, 3], dim=-1).mean()
        rotation = torch.linalg.matrix_norm(G[:, :3, :3] - G_gt[:, :3, :3]).mean()
        return {"loss": translation + self.rotation_weight * rotation, "translation": translation, "rotation": rotation}

    def _step(self, batch: dict[str, torch.Tensor], stage: str) -> tuple[torch.Tensor, torch.Tensor]:
        G = self(batch)
        terms = self.loss(G, batch["G_gt"])
        self._log_losses(
            stage, {f"{name}_loss" if name != "loss" else name: value for name, value in terms.items()}, G.shape[0]
        )
        return G, terms["loss"]

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        return self._step(batch, "train")[1]

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> Solved | None:
        G, _ = self._step(batch, "val")
        return self.record_solve("val", batch, G.detach(), batch_idx) if self.should_solve("val", batch_idx) else None

    def test_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> Solved:
        G, _ = self._step(batch, "test")
        return self.record_solve("test", batch, G.detach(), batch_idx)

    @torch.no_grad()
    def solve(self, batch: dict[str, torch.Tensor], out: torch.Tensor, batch_idx: int, labels=None):
        """The regressed pose as a solver result, ``({}, {"regression": result}, {"regression": 0.0})``,
        the interface of :meth:`DeepI2P.solve` for ``deepi2p evaluate``."""
        if labels is not None:
            raise ValueError("DirectRegression regresses the pose from features: it has no labels for --oracle")
        B = out.shape[0]
        result = SolverResult(
            out, torch.zeros(B, device=out.device), torch.ones(B, dtype=torch.bool, device=out.device)
        )
        return {}, {self.method: result}, {self.method: 0.0}

    def predict_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> dict[str, torch.Tensor]:
        """``{"pose": (B, 4, 4)}``, point-cloud frame -> camera frame."""
        return {"pose": self(batch)}
