"""Stereo visual odometry for experiences without odometry, and its drift evaluation (SPEC §5)."""

from selfsup_jax.odometry.evaluation import odometry_drift
from selfsup_jax.odometry.stereo_vo import VOParams, detect, estimate_odometry, match_ratio, refine_pose
from selfsup_jax.odometry.trajectory import chain_odometry

__all__ = ["VOParams", "chain_odometry", "detect", "estimate_odometry", "match_ratio", "odometry_drift",
           "refine_pose"]
