"""Pose solvers: frustum labels (or grid labels) + K -> camera pose."""

from .base import PoseSolver, SolverResult

__all__ = ["PoseSolver", "SolverResult"]
