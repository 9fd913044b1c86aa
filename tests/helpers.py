"""What the tests of several modules share: a per-pair row's errors recomputed from its poses."""

from __future__ import annotations

import math

import numpy as np


def errors_from_poses(row: dict) -> tuple[float, float, float]:
    """RTE, RRE (Euler-sum 'xzy') and the geodesic RRE of a per-pair row's
    ``G_pred_ij`` / ``G_gt_ij``, by the published definitions, in numpy."""
    from scipy.spatial.transform import Rotation

    pred, truth = (np.array([[row[f"{p}_{i}{j}"] for j in range(4)] for i in range(4)]) for p in ("G_pred", "G_gt"))
    # inv(G_pred) @ G_gt, with the rigid inverse written out
    rotation = pred[:3, :3].T @ truth[:3, :3]
    translation = pred[:3, :3].T @ (truth[:3, 3] - pred[:3, 3])
    euler = Rotation.from_matrix(rotation).as_euler("xzy", degrees=True)
    geodesic = math.degrees(math.acos(np.clip((np.trace(rotation) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(translation)), float(np.abs(euler).sum()), geodesic
