"""Pose metrics shared by evaluation, validation monitoring and the match report (ground truth: evaluation only).

Every localization figure is read next to the trivial "no motion" answer (T = identity): a method whose
errors an identity estimate also reaches has not shown anything. The helpers here give

- `vehicle_offsets`: the longitudinal, lateral and yaw offsets of a camera-frame relative pose
  expressed in the vehicle frame (`T_vs · T · T_sv`), via `geometry.path_errors` with a true pose of
  identity;
- `slope_through_origin`: the least-squares slope of estimated against true offsets through the
  origin (1 for a perfect estimate, 0 for the identity);
- `share_below`: the share of all frames whose |error| is below a reference's |error| on the same frame
  (failed frames count as not below);
- `pose_errors` / `identity_comparison`: translation and rotation errors of relative poses and those of
  the identity on the same pairs (the identity's are |t_gt| and the angle of C_gt);
- `target_visibility`: which ground-truth projections of source points the target camera sees (in
  the image, not behind the target's own surface), for the match report.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from selfsup_jax.geometry import path_errors

# Below this sum of squared true offsets the slope is undefined (None): every true offset is zero.
_MIN_SUM_SQUARES = 1e-12


def vehicle_offsets(T_ts: np.ndarray, T_sv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Offsets of camera-frame relative poses, in the vehicle frame.

    The vehicle-frame pose is `V = T_vs · T_ts · T_sv` (T_vs = T_sv⁻¹): the source (live) vehicle seen
    from the target (map) vehicle. This is `geometry.path_errors(T_ts, identity, T_sv)`.

    Args:
      T_ts: (..., 4, 4) camera-frame relative poses (source camera → target camera).
      T_sv: (4, 4) (or broadcastable (..., 4, 4)) vehicle → sensor.
    Returns:
      (longitudinal, lateral, yaw), each (...,) float64: V's x and y translation (metres; x forward,
      y left) and its yaw about vehicle z (radians, in (−π, π]).
    """
    T_ts = jnp.asarray(T_ts, jnp.float32)
    identity = jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), T_ts.shape)
    out = path_errors(T_ts, identity, jnp.asarray(T_sv, jnp.float32))
    return tuple(np.asarray(x, np.float64) for x in out)


def slope_through_origin(estimated: np.ndarray, true: np.ndarray, mask: np.ndarray | None = None) -> float | None:
    """Least-squares slope of `estimated` against `true` through the origin: Σ est·true / Σ true².

    Args:
      estimated, true: (F,) values (e.g. estimated and true lateral offsets).
      mask: optional (F,) bool, the frames to use (e.g. the successful ones).
    Returns:
      The slope, or None when no frame is used or every used true value is zero.
    """
    estimated, true = np.asarray(estimated, np.float64), np.asarray(true, np.float64)
    if mask is not None:
        keep = np.asarray(mask, bool)
        estimated, true = estimated[keep], true[keep]
    denominator = float(np.sum(true * true))
    if true.size == 0 or denominator <= _MIN_SUM_SQUARES:
        return None
    return float(np.sum(estimated * true) / denominator)


def share_below(errors: np.ndarray, reference: np.ndarray, success: np.ndarray | None = None) -> float | None:
    """Share of all frames whose |error| is strictly below |reference| on the same frame.

    Args:
      errors: (F,) a method's per-frame errors.
      reference: (F,) the reference's (e.g. the identity estimate's) errors on the same frames.
      success: optional (F,) bool; a failed frame counts as not below.
    Returns:
      The share in [0, 1] over all F frames, or None when F = 0.
    """
    errors, reference = np.abs(np.asarray(errors, np.float64)), np.abs(np.asarray(reference, np.float64))
    if errors.size == 0:
        return None
    below = errors < reference
    if success is not None:
        below &= np.asarray(success, bool)
    return float(np.mean(below))


def target_visibility(uv: np.ndarray, depth: np.ndarray, target_disparity: np.ndarray, target_valid: np.ndarray,
                      fu: float, baseline: float, depth_tolerance: float = 0.05,
                      depth_margin_m: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Whether points projected into the target camera lie in its view and are not hidden there.

    A point is in view when its depth is positive and its nearest pixel (pixel centres at integer
    (u, v)) lies inside the image. It is occluded when the target's own depth at that pixel, fu·b / d
    from its disparity map, is known and the point lies more than `depth_tolerance` · that depth +
    `depth_margin_m` beyond it. Where the target disparity is unknown a point in view is not occluded.

    Args:
      uv: (N, 2) projected (u, v) pixels in the target image.
      depth: (N,) the points' depths (z) in the target camera frame, metres.
      target_disparity: (H, W) target disparity in pixels.
      target_valid: (H, W) bool, where that disparity is known (and positive).
      fu, baseline: the target camera's focal length (px) and stereo baseline (m).
      depth_tolerance, depth_margin_m: the occlusion margin (relative, absolute).
    Returns:
      (in_view, occluded): (N,) bool each; occluded implies in_view.
    """
    uv, depth = np.asarray(uv, np.float64), np.asarray(depth, np.float64)
    height, width = np.shape(target_valid)
    pixel = np.rint(np.where(np.isfinite(uv), uv, -1.0)).astype(np.int64)
    in_view = ((depth > 0) & (pixel[:, 0] >= 0) & (pixel[:, 0] < width) & (pixel[:, 1] >= 0)
               & (pixel[:, 1] < height))
    u, v = np.where(in_view, pixel[:, 0], 0), np.where(in_view, pixel[:, 1], 0)
    disparity = np.asarray(target_disparity, np.float64)[v, u]
    known = in_view & np.asarray(target_valid, bool)[v, u] & np.isfinite(disparity) & (disparity > 0)
    target_depth = fu * baseline / np.where(known, disparity, 1.0)
    occluded = known & (depth > (1.0 + depth_tolerance) * target_depth + depth_margin_m)
    return in_view, occluded


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation angle (deg) of the error transform T_gt⁻¹ · T_est.

    Args:
      T_est, T_gt: (..., 4, 4) estimated and reference poses.
    Returns:
      (translation, rotation), each (...) float64.
    """
    T_err = np.linalg.inv(np.asarray(T_gt, np.float64)) @ np.asarray(T_est, np.float64)
    translation = np.linalg.norm(T_err[..., :3, 3], axis=-1)
    R = T_err[..., :3, :3]
    # atan2 of the sine (half the skew part's norm) and the cosine: accurate at small angles, where
    # arccos of a cosine near 1 leaves ~1e-6° of rounding.
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return translation, np.degrees(np.arctan2(np.linalg.norm(skew, axis=-1) / 2.0, cos))


def identity_comparison(T_est: np.ndarray, T_gt: np.ndarray, success: np.ndarray) -> dict:
    """An estimate's pose errors next to the identity's ("no motion") on the same pairs.

    Args:
      T_est: (K, 4, 4) estimated relative poses.
      T_gt: (K, 4, 4) true relative poses.
      success: (K,) bool, the estimator's success flag (a failed pair never beats the identity).
    Returns:
      dict with median_identity_translation_error_m (median |t_gt|), median_identity_rotation_error_deg
      (median angle of C_gt) and share_beats_identity (share of all K pairs that succeeded with a
      translation error below |t_gt|); each None when K = 0.
    """
    T_gt = np.asarray(T_gt, np.float64)
    if len(T_gt) == 0:
        return {"median_identity_translation_error_m": None, "median_identity_rotation_error_deg": None,
                "share_beats_identity": None}
    translation, _ = pose_errors(T_est, T_gt)
    identity_translation, identity_rotation = pose_errors(np.broadcast_to(np.eye(4), T_gt.shape), T_gt)
    return {
        "median_identity_translation_error_m": float(np.median(identity_translation)),
        "median_identity_rotation_error_deg": float(np.median(identity_rotation)),
        "share_beats_identity": share_below(translation, identity_translation, success),
    }
