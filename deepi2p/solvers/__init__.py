"""Pose solvers: frustum labels (or grid labels) + K -> camera pose.

Every solver is a :class:`PoseSolver`; LightningCLI resolves them by class name
(``class_path: InverseProjectionSolver, init_args: {dof: 2d}``); the
inverse-projection solver's functional core is :mod:`deepi2p.solvers.core`.
"""

from .base import Labels, PoseSolver, SolverResult
from .clouds import CloudRegistration, FeatureRANSAC, FeatureSettings, GroundTruthICP, iss_keypoints
from .grid_pnp import GridPnPSolver, MatchPnPSolver, pnp_ransac
from .inverse_projection import (
    PAPER_COST,
    ROBUST_OPTIONS,
    FrustumCost,
    InverseProjectionSolver,
    SolverSchedule,
    SolverTrace,
    TraceStage,
)
from .labels import OracleLabels
from .noise import (
    corrupt_labels,
    flip_far_edges,
    flip_near_boundary,
    flip_random,
    frustum_boundary_distance,
    grid_from_frustum,
    shift_cells,
)
from .reclassify import Reclassified

__all__ = [
    "CloudRegistration",
    "FeatureRANSAC",
    "FeatureSettings",
    "GroundTruthICP",
    "iss_keypoints",
    "PAPER_COST",
    "ROBUST_OPTIONS",
    "FrustumCost",
    "GridPnPSolver",
    "MatchPnPSolver",
    "InverseProjectionSolver",
    "Labels",
    "OracleLabels",
    "PoseSolver",
    "Reclassified",
    "SolverResult",
    "SolverSchedule",
    "SolverTrace",
    "TraceStage",
    "corrupt_labels",
    "flip_far_edges",
    "flip_near_boundary",
    "flip_random",
    "frustum_boundary_distance",
    "grid_from_frustum",
    "pnp_ransac",
    "shift_cells",
]
