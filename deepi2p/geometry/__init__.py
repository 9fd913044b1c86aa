"""The geometry core: frames, projection, labels and registration errors.

Pure, batched tensor functions that import nothing else of deepi2p. Conventions
(frames, shapes, metric definitions) follow docs/conventions.md.
"""

from .camera import (
    GRID_CELL,
    Z_MIN,
    crop_intrinsics,
    flip_intrinsics,
    frustum_labels,
    grid_cell_centres,
    grid_labels,
    inside_image,
    nearest_grid_cells,
    project_points_masked,
    scale_intrinsics,
)
from .errors import RegistrationMetrics, registration_errors, registration_success
from .transforms import (
    compose,
    invert,
    make_pose,
    pose_from_centre,
    pose_yaw,
    random_se3,
    random_yaw_pose,
    rotation_about_axis,
    rotation_about_y,
    se3_exp,
    se3_log,
    transform_points,
    upright_pose,
    yaw_translation_pose,
)

__all__ = [
    "GRID_CELL",
    "Z_MIN",
    "RegistrationMetrics",
    "compose",
    "crop_intrinsics",
    "flip_intrinsics",
    "frustum_labels",
    "grid_cell_centres",
    "nearest_grid_cells",
    "grid_labels",
    "inside_image",
    "invert",
    "make_pose",
    "pose_from_centre",
    "pose_yaw",
    "project_points_masked",
    "random_se3",
    "random_yaw_pose",
    "registration_errors",
    "registration_success",
    "rotation_about_axis",
    "rotation_about_y",
    "scale_intrinsics",
    "se3_exp",
    "se3_log",
    "transform_points",
    "upright_pose",
    "yaw_translation_pose",
]
