"""Pose from grid labels by RANSAC EPnP (paper Sec. 5, "grid classification").

Each point labelled inside the frustum is matched to the centre of its
predicted 32 x 32 px grid cell, and OpenCV's ``solvePnPRansac`` with EPnP finds
the pose, in units of cells: ``K`` scaled by 1/32, reprojection threshold 0.6
cells, 500 iterations (the reference code's settings).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from ..geometry import GRID_CELL, grid_cell_centres, make_pose
from .base import PoseSolver, SolverResult


class GridPnPSolver(PoseSolver):
    """RANSAC EPnP on points and the centres of their predicted grid cells.

    Args:
        reprojection_threshold: RANSAC inlier threshold, in grid cells.
        iterations: RANSAC iterations.
        confidence: RANSAC confidence.
        min_points: fewer points labelled inside than this is a failed solve
            (EPnP needs at least 4).
        seed: seed of OpenCV's random generator, set before each solve.

    Call with ``points (B, N, 3)``, ``labels (B, N)`` long grid cells (-1: outside),
    ``K (B, 3, 3)``, ``image_size (H, W)``. ``cost`` is the fraction of labelled
    points that are not RANSAC inliers. A failed solve gives the identity, an
    infinite cost and ``success`` False: so does an EPnP answer that no
    registration can be, a camera farther from the cloud's origin than the
    cloud's farthest point, or one with fewer than ``min_points`` inliers in
    front of it (EPnP on wrong cells can return cameras millions of metres
    away, which would swamp every mean).
    """

    label_kind = "grid"

    def __init__(
        self,
        reprojection_threshold: float = 0.6,
        iterations: int = 500,
        confidence: float = 0.99,
        min_points: int = 6,
        seed: int = 0,
    ) -> None:
        self.reprojection_threshold = reprojection_threshold
        self.iterations = iterations
        self.confidence = confidence
        self.min_points = max(min_points, 4)
        self.seed = seed

    def __call__(
        self,
        points: torch.Tensor,
        labels: torch.Tensor,
        K: torch.Tensor,
        image_size: tuple[int, int],
    ) -> SolverResult:
        B = points.shape[0]
        # Pixels -> cells: u_cell = u / cell, so the centre of cell (c, r) is (c + 0.5, r + 0.5).
        K_cell = K.detach().double().cpu().clone()
        K_cell[:, :2] /= GRID_CELL
        centres = grid_cell_centres(labels.clamp_min(0), image_size).double().cpu() / GRID_CELL
        points_np = points.detach().double().cpu().numpy()
        poses, costs = np.tile(np.eye(4), (B, 1, 1)), np.full(B, np.inf)
        inside = (labels >= 0).cpu().numpy()
        for b in range(B):
            pose, cost = self._solve(points_np[b], centres[b].numpy(), inside[b], K_cell[b].numpy())
            if pose is not None:
                poses[b], costs[b] = pose, cost
        pose = torch.from_numpy(poses).to(points.dtype if points.dtype.is_floating_point else torch.float32)
        cost = torch.from_numpy(costs)
        device = points.device
        return SolverResult(pose=pose.to(device), cost=cost.to(device), success=torch.isfinite(cost).to(device))

    def _solve(self, points: np.ndarray, centres: np.ndarray, inside: np.ndarray, K: np.ndarray):
        """One item: ``(pose (4, 4), outlier fraction)``, or ``(None, None)`` if it fails."""
        pose, inlier_fraction = pnp_ransac(
            points[inside],
            centres[inside],
            K,
            self.reprojection_threshold,
            self.iterations,
            self.confidence,
            self.min_points,
            self.seed,
            cloud=points,
        )
        return (None, None) if pose is None else (pose, 1.0 - inlier_fraction)


def pnp_ransac(
    object_points: np.ndarray,
    image_points: np.ndarray,
    K: np.ndarray,
    threshold_px: float,
    iterations: int = 500,
    confidence: float = 0.99,
    min_points: int = 6,
    seed: int = 0,
    cloud: np.ndarray | None = None,
) -> tuple[np.ndarray | None, float | None]:
    """RANSAC EPnP (OpenCV's ``solvePnPRansac``) on 2D-3D matches, with the
    sanity checks of :class:`GridPnPSolver`.

    Args:
        object_points: ``(n, 3)`` float64 points in the point-cloud frame (m).
        image_points: ``(n, 2)`` float64 pixels matched to them (OpenCV's
            convention, pixel centres at integers), in the units of ``K``.
        K: ``(3, 3)`` intrinsics.
        threshold_px: RANSAC inlier threshold (reprojection error, in the
            units of ``image_points``).
        iterations, confidence: RANSAC's.
        min_points: fewer matches than this (at least 4, what EPnP needs) is a
            failed solve, and so is a pose with fewer inliers in front of the camera.
        seed: seed of OpenCV's random generator, set before the solve.
        cloud: ``(N, 3)`` the whole cloud: a camera farther from its origin
            than its farthest point is a failed solve (default: ``object_points``).

    Returns ``(pose (4, 4), inlier fraction)``, pose mapping the point-cloud
    frame to the camera frame, or ``(None, None)`` where the solve fails
    (too few or non-finite matches, a degenerate configuration, an
    implausible camera).
    """
    min_points = max(min_points, 4)
    finite = np.isfinite(object_points).all(1) & np.isfinite(image_points).all(1)
    if len(object_points) < min_points or not finite.all() or not np.isfinite(K).all():
        return None, None
    cv2.setRNGSeed(seed)
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            object_points,
            image_points,
            K,
            None,
            iterationsCount=iterations,
            reprojectionError=threshold_px,
            confidence=confidence,
            flags=cv2.SOLVEPNP_EPNP,
        )
    except cv2.error:
        # Degenerate configurations (e.g. collinear points) make EPnP throw.
        return None, None
    if not ok or inliers is None or not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
        return None, None
    R, _ = cv2.Rodrigues(rvec)
    centre = -R.T @ tvec[:, 0]
    depth = (object_points[inliers[:, 0]] @ R.T + tvec[:, 0])[:, 2]
    farthest = np.linalg.norm(object_points if cloud is None else cloud, axis=1).max()
    if np.linalg.norm(centre) > farthest or (depth > 0).sum() < min_points:
        return None, None
    pose = make_pose(torch.from_numpy(R), torch.from_numpy(tvec[:, 0])).numpy()
    return pose, len(inliers) / len(object_points)


class MatchPnPSolver(PoseSolver):
    """RANSAC EPnP (:func:`pnp_ransac`) on 2D-3D matches: the pose of
    2D3D-MatchNet (:class:`~deepi2p.tasks.MatchNet2D3D`). Its labels
    (``"matches"``) are, per pair, the matched cloud points ``(n, 3)`` and
    their pixels ``(n, 2)`` (float64 arrays). Logged as ``2D3D-MatchNet``.

    Args:
        threshold_px: RANSAC inlier threshold (px).
        iterations, confidence: RANSAC's.
        min_points: fewest matches, and fewest inliers in front of the
            camera, of a successful solve (at least 4).
        seed: OpenCV's RANSAC seed, set before each solve.
    """

    label_kind = "matches"

    def __init__(
        self,
        threshold_px: float = 3.0,
        iterations: int = 2000,
        confidence: float = 0.999,
        min_points: int = 6,
        seed: int = 0,
    ) -> None:
        self.threshold_px = threshold_px
        self.iterations = iterations
        self.confidence = confidence
        self.min_points = max(min_points, 4)
        self.seed = seed

    @property
    def name(self) -> str:
        return "2D3D-MatchNet"

    def solve(self, batch: dict, labels: dict, relabel=None) -> SolverResult:
        matches = labels[self.label_kind]
        poses, costs = np.tile(np.eye(4), (len(matches), 1, 1)), np.full(len(matches), np.inf)
        for b, (object_points, image_points) in enumerate(matches):
            cloud = batch["points"][b].detach().double().cpu().numpy()
            K = batch["K"][b].detach().double().cpu().numpy()
            pose, inliers = pnp_ransac(
                object_points,
                image_points,
                K,
                self.threshold_px,
                self.iterations,
                self.confidence,
                self.min_points,
                self.seed,
                cloud=cloud,
            )
            if pose is not None:
                poses[b], costs[b] = pose, 1.0 - inliers
        device = batch["points"].device
        cost = torch.from_numpy(costs).float().to(device)
        return SolverResult(torch.from_numpy(poses).float().to(device), cost, torch.isfinite(cost))
