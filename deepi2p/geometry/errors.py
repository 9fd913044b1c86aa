"""Registration errors as published (DeepI2P, CorrI2P, VP2P-Match, CoFiI2P) and a
torchmetrics ``Metric`` that accumulates them across batches and processes.

``P_diff = inv(G_pred) @ G_gt``; RTE is the norm of its translation, RRE the sum
of the absolute 'xzy' Euler angles of its rotation (scipy), RRE geodesic its
rotation angle. Failed solves are kept: a mean is over all pairs, and a pair
whose solver reported a failure is never a success, whatever pose it returned
(a failed solve returns its prior, often the identity, which a small
perturbation would otherwise score as registered).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torchmetrics import Metric

from .transforms import invert

SUCCESS_RTE = 2.0
SUCCESS_RRE = 5.0
ERRORS = ("rte", "rre", "rre_geodesic")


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
    rte: torch.Tensor,
    rre: torch.Tensor,
    max_rte: float = SUCCESS_RTE,
    max_rre: float = SUCCESS_RRE,
    solved: torch.Tensor | None = None,
) -> torch.Tensor:
    """Success mask: RTE < 2 m and RRE < 5 deg (DeepI2P / CorrI2P protocol),
    and, when ``solved (B,)`` bool is given, only where the solver succeeded.

    >>> registration_success(torch.tensor([0.5, 0.5, 3.0]), torch.tensor([1.0, 1.0, 1.0]),
    ...                      solved=torch.tensor([True, False, True])).tolist()
    [True, False, False]
    """
    success = (rte < max_rte) & (rre < max_rre)
    return success if solved is None else success & solved.to(success.device).bool()


class RegistrationMetrics(Metric):
    """Accumulates per-pair RTE / RRE / RRE geodesic and reports their mean, std,
    median and the success rate over every pair seen, on all processes.

    ``update(G_pred (B, 4, 4), G_gt (B, 4, 4), solved (B,) bool = all True)``;
    ``compute()`` returns a dict with ``n``, ``rte_mean``, ``rte_std``,
    ``rte_median``, the same for ``rre`` and ``rre_geodesic``, ``success_rate``
    (a pair whose solve failed is not a success) and ``failure_rate`` (the
    share of failed solves). Per-pair errors (and ``solved``) stay available
    through :meth:`per_sample` for histograms. A failed solve's errors are
    those of the pose it returned, kept in the means; infinite errors
    (non-finite poses) make the means infinite by design: a failure is never
    dropped.
    """

    full_state_update = False

    def __init__(self, max_rte: float = SUCCESS_RTE, max_rre: float = SUCCESS_RRE, **kwargs) -> None:
        super().__init__(**kwargs)
        self.max_rte = max_rte
        self.max_rre = max_rre
        for name in (*ERRORS, "solved"):
            self.add_state(name, default=[], dist_reduce_fx="cat")

    def update(self, G_pred: torch.Tensor, G_gt: torch.Tensor, solved: torch.Tensor | None = None) -> None:
        errors = registration_errors(G_pred, G_gt)
        for name, value in errors.items():
            getattr(self, name).append(value)
        if solved is None:
            solved = torch.ones(len(G_gt), dtype=torch.bool)
        self.solved.append(solved.detach().to(G_gt.device).bool())

    def per_sample(self) -> dict[str, torch.Tensor]:
        """Per-pair ``rte``, ``rre``, ``rre_geodesic`` ``(n,)`` float64 and
        ``solved`` ``(n,)`` bool seen so far (after a ``compute``, on all processes)."""
        out = {}
        for name in (*ERRORS, "solved"):
            values = getattr(self, name)
            if isinstance(values, list):
                dtype = torch.bool if name == "solved" else torch.float64
                values = torch.cat(values) if values else torch.zeros(0, dtype=dtype)
            out[name] = values
        return out

    def compute(self) -> dict[str, torch.Tensor]:
        errors = self.per_sample()
        nan = torch.tensor(float("nan"))
        out: dict[str, torch.Tensor] = {"n": torch.tensor(float(errors["rte"].numel()))}
        for name in ERRORS:
            values = errors[name]
            out[f"{name}_mean"] = values.mean() if values.numel() else nan
            out[f"{name}_std"] = values.std(unbiased=False) if values.numel() else nan
            out[f"{name}_median"] = values.median() if values.numel() else nan
        success = registration_success(errors["rte"], errors["rre"], self.max_rte, self.max_rre, errors["solved"])
        out["success_rate"] = success.double().mean() if success.numel() else nan
        out["failure_rate"] = (~errors["solved"]).double().mean() if success.numel() else nan
        return out
