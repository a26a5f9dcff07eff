"""Odometry drift against ground truth (evaluation only; never called on the matching path)."""

from __future__ import annotations

import numpy as np

from selfsup_jax.odometry.trajectory import chain_odometry


def _rotation_angle(C: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (...,) angles in radians."""
    cos = (np.trace(C, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def odometry_drift(vo: np.ndarray, T_world_cam: np.ndarray,
                   segment_fractions: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5)) -> dict[str, float]:
    """Drift of chained odometry relative to the distance travelled.

    Args:
      vo: (N−1, 4, 4) vo[k] = T_{k+1,k}.
      T_world_cam: (N, 4, 4) ground-truth poses.
      segment_fractions: segment lengths (fractions of the path length) of the KITTI-style metric.
    Returns:
      {'path_length_m', 'end_translation_error_m', 'end_translation_drift_pct' (end error ÷ path
      length), 'end_rotation_drift_deg_per_m', 'max_translation_error_pct' (largest position error
      anywhere ÷ path length), 'segment_translation_drift_pct', 'segment_rotation_drift_deg_per_m'
      (KITTI-style: relative pose error of every sub-path of the given lengths ÷ its length, averaged)}.
      Rotation drift is the full 3-D rotation angle, an upper bound of the heading drift.
    """
    T_world_cam = np.asarray(T_world_cam, np.float64)
    T_k0 = chain_odometry(vo)
    if T_k0.shape != T_world_cam.shape:
        raise ValueError(f"vo gives {len(T_k0)} poses but ground truth has {len(T_world_cam)}")
    T_world_est = T_world_cam[0] @ np.linalg.inv(T_k0)
    steps = np.linalg.norm(np.diff(T_world_cam[:, :3, 3], axis=0), axis=1)
    along = np.concatenate([[0.0], np.cumsum(steps)])
    length = float(along[-1])
    error = np.linalg.norm(T_world_est[:, :3, 3] - T_world_cam[:, :3, 3], axis=1)
    end_rotation = _rotation_angle(T_world_est[-1, :3, :3].T @ T_world_cam[-1, :3, :3])
    out = {"path_length_m": length, "end_translation_error_m": float(error[-1])}
    if length <= 0:
        return out
    out["end_translation_drift_pct"] = float(100.0 * error[-1] / length)
    out["end_rotation_drift_deg_per_m"] = float(np.degrees(end_rotation) / length)
    out["max_translation_error_pct"] = float(100.0 * error.max() / length)

    t_errors, r_errors = [], []
    for fraction in segment_fractions:
        seg = fraction * length
        for i in range(len(along)):
            j = int(np.searchsorted(along, along[i] + seg))
            if j >= len(along):
                break
            rel_gt = np.linalg.inv(T_world_cam[i]) @ T_world_cam[j]
            rel_est = np.linalg.inv(T_world_est[i]) @ T_world_est[j]
            diff = np.linalg.inv(rel_est) @ rel_gt
            span = along[j] - along[i]
            t_errors.append(np.linalg.norm(diff[:3, 3]) / span)
            r_errors.append(_rotation_angle(diff[:3, :3]) / span)
    if t_errors:
        out["segment_translation_drift_pct"] = float(100.0 * np.mean(t_errors))
        out["segment_rotation_drift_deg_per_m"] = float(np.degrees(np.mean(r_errors)))
    return out


def per_frame_errors(vo: np.ndarray, T_world_cam: np.ndarray) -> dict[str, np.ndarray]:
    """Error of each frame-to-frame estimate against the ground-truth relative pose.

    Args:
      vo: (N−1, 4, 4) vo[k] = T_{k+1,k}.
      T_world_cam: (N, 4, 4) ground-truth poses.
    Returns:
      {'rotation_deg': (N−1,) angle of vo[k]⁻¹ T_{k+1,k}^true, 'translation_m': (N−1,) norm of its
      translation, 'scale': (N−1,) |t_vo| ÷ |t_true| (NaN where the true step is zero)}.
    """
    T_world_cam = np.asarray(T_world_cam, np.float64)
    vo = np.asarray(vo, np.float64)
    if len(vo) != len(T_world_cam) - 1:
        raise ValueError(f"vo has {len(vo)} steps but ground truth has {len(T_world_cam)} poses")
    true = np.linalg.inv(T_world_cam[1:]) @ T_world_cam[:-1]
    error = np.linalg.inv(vo) @ true
    step = np.linalg.norm(true[:, :3, 3], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(step > 0, np.linalg.norm(vo[:, :3, 3], axis=1) / step, np.nan)
    return {"rotation_deg": np.degrees(_rotation_angle(error[:, :3, :3])),
            "translation_m": np.linalg.norm(error[:, :3, 3], axis=1), "scale": scale}
