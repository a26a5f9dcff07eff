"""Pose-estimation core: stereo camera model, SE(3), weighted Kabsch, RANSAC.

Everything here is pure, jittable and batched by `jax.vmap` without change.
"""

from selfsup_jax.geometry.kabsch import (
    MIN_TOTAL_WEIGHT,
    kabsch_three_points,
    polar_rotation,
    weighted_kabsch,
)
from selfsup_jax.geometry.ransac import DEFAULT_THRESHOLDS, PoseEstimate, ransac_pose
from selfsup_jax.geometry.se3 import (
    compose,
    exp,
    from_rotation_translation,
    hat,
    inverse,
    log,
    path_errors,
    rotation_angle,
    transform_points,
)
from selfsup_jax.geometry.stereo import (
    StereoCamera,
    inverse_depth_weights,
    points_to_stereo,
    stereo_to_points,
)

__all__ = [
    "DEFAULT_THRESHOLDS", "MIN_TOTAL_WEIGHT", "PoseEstimate", "StereoCamera", "compose", "exp",
    "from_rotation_translation", "hat", "inverse", "inverse_depth_weights",
    "kabsch_three_points", "log", "path_errors",
    "points_to_stereo", "polar_rotation", "ransac_pose", "rotation_angle", "stereo_to_points",
    "transform_points", "weighted_kabsch",
]
