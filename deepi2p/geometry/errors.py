"""Registration errors as published (DeepI2P, CorrI2P, VP2P-Match, CoFiI2P) and a
torchmetrics ``Metric`` that accumulates them across batches and processes.

``P_diff = inv(G_pred) @ G_gt``; RTE is the norm of its translation, RRE the sum
of the absolute 'xzy' Euler angles of its rotation (scipy), RRE geodesic its
rotation angle. Failed solves are kept: a mean is over all pairs.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torchmetrics import Metric

from .transforms import invert

SUCCESS_RTE = 2.0
SUCCESS_RRE = 5.0


def registration_errors(G_pred: torch.Tensor, G_gt: torch.Tensor) -> dict[str, torch.Tensor]:
    """Errors of predicted poses ``(B, 4, 4)`` against ground truth ``(B, 4, 4)``.

    Returns ``rte`` (m), ``rre`` (deg, Euler-sum 'xzy'), ``rre_geodesic`` (deg),
    each ``(B,)`` float64 on the device of ``G_gt``. A non-finite predicted pose
    gets infinite errors, so it counts as a failure.
    """
    G_pred = G_pred.detach().to(torch.float64)
    G_gt = G_gt.detach().to(torch.float64)
    finite = torch.isfinite(G_pred).flatten(1).all(1)
    eye = torch.eye(4, dtype=torch.float64, device=G_gt.device).expand_as(G_pred)
    P_diff = invert(torch.where(finite[:, None, None], G_pred, eye)) @ G_gt
    rte = torch.linalg.norm(P_diff[:, :3, 3], dim=-1)
    R = P_diff[:, :3, :3]
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    rre_geodesic = torch.rad2deg(torch.arccos(cos))
    R_np = _nearest_rotation(R.cpu().numpy())
    euler = Rotation.from_matrix(R_np).as_euler("xzy", degrees=True)
    rre = torch.from_numpy(np.abs(euler).sum(-1)).to(G_gt.device)
    inf = torch.full_like(rte, float("inf"))
    return {
        "rte": torch.where(finite, rte, inf),
        "rre": torch.where(finite, rre, inf),
        "rre_geodesic": torch.where(finite, rre_geodesic, inf),
    }


def _nearest_rotation(R: np.ndarray) -> np.ndarray:
    # scipy rejects matrices that drift from orthonormal after float32 products.
    U, _, Vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, -1] *= d[..., None]
    return U @ Vt


def registration_success(
    rte: torch.Tensor, rre: torch.Tensor, max_rte: float = SUCCESS_RTE, max_rre: float = SUCCESS_RRE
) -> torch.Tensor:
    """Success mask: RTE < 2 m and RRE < 5 deg (DeepI2P / CorrI2P protocol)."""
    return (rte < max_rte) & (rre < max_rre)


class RegistrationMetrics(Metric):
    """Accumulates per-pair RTE / RRE / RRE geodesic and reports their mean, std,
    median and the success rate over every pair seen, on all processes.

    ``update(G_pred (B, 4, 4), G_gt (B, 4, 4))``; ``compute()`` returns a dict with
    ``n``, ``rte_mean``, ``rte_std``, ``rte_median``, the same for ``rre`` and
    ``rre_geodesic``, and ``success_rate``. Per-pair errors stay available
    through :meth:`per_sample` for histograms. Infinite errors (failed solves)
    make the means infinite by design: a failure is never dropped.
    """

    full_state_update = False

    def __init__(self, max_rte: float = SUCCESS_RTE, max_rre: float = SUCCESS_RRE, **kwargs) -> None:
        super().__init__(**kwargs)
        self.max_rte = max_rte
        self.max_rre = max_rre
        for name in ("rte", "rre", "rre_geodesic"):
            self.add_state(name, default=[], dist_reduce_fx="cat")

    def update(self, G_pred: torch.Tensor, G_gt: torch.Tensor) -> None:
        errors = registration_errors(G_pred, G_gt)
        for name, value in errors.items():
            getattr(self, name).append(value)

    def per_sample(self) -> dict[str, torch.Tensor]:
        """Per-pair errors ``(n,)`` seen so far (after a ``compute``, on all processes)."""
        out = {}
        for name in ("rte", "rre", "rre_geodesic"):
            values = getattr(self, name)
            if isinstance(values, list):
                values = torch.cat(values) if values else torch.zeros(0, dtype=torch.float64)
            out[name] = values
        return out

    def compute(self) -> dict[str, torch.Tensor]:
        errors = self.per_sample()
        out: dict[str, torch.Tensor] = {"n": torch.tensor(float(errors["rte"].numel()))}
        for name, values in errors.items():
            out[f"{name}_mean"] = values.mean() if values.numel() else torch.tensor(float("nan"))
            out[f"{name}_std"] = values.std(unbiased=False) if values.numel() else torch.tensor(float("nan"))
            out[f"{name}_median"] = values.median() if values.numel() else torch.tensor(float("nan"))
        success = registration_success(errors["rte"], errors["rre"], self.max_rte, self.max_rre)
        out["success_rate"] = success.double().mean() if success.numel() else torch.tensor(float("nan"))
        return out
