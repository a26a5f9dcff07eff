"""Stereo visual odometry for experiences without odometry, and its drift evaluation."""

from selfsup_jax.odometry.direct import DirectParams, DirectResult, align_direct, fill_pixels, select_pixels
from selfsup_jax.odometry.evaluation import odometry_drift, per_frame_errors
from selfsup_jax.odometry.stereo_vo import VOParams, detect, estimate_odometry, match_ratio, refine_pose
from selfsup_jax.odometry.trajectory import chain_odometry

__all__ = ["DirectParams", "DirectResult", "VOParams", "align_direct", "chain_odometry", "detect",
           "estimate_odometry", "fill_pixels", "match_ratio", "odometry_drift", "per_frame_errors", "refine_pose",
           "select_pixels"]
