"""The pose's inliers under the true pose: residuals by depth and their share of the pose error.

Analysis only (`experiments.inlier_residuals`): it reads ground-truth poses to measure, never to feed
training or matching.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from selfsup_jax.geometry import StereoCamera, points_to_stereo, se3

DEPTH_BINS = (0.0, 5.0, 10.0, 15.0, 30.0, np.inf)


@dataclasses.dataclass(frozen=True)
class FrameResiduals:
    """One frame's inliers under its true pose: depth (N,) m, residual (N, 3) (u, v, d) px, live u (N,)
    px, and each inlier's linearised share of the pose correction (N, 6), [translation (m), rotation (rad)] (`se3.exp`'s order)
    (the left perturbation exp(ξ) T_true that the frame's own inliers pull towards)."""

    depth: np.ndarray
    residual: np.ndarray
    live_u: np.ndarray
    share: np.ndarray


def frame_residuals(live_points: np.ndarray, map_points: np.ndarray, T_true: np.ndarray,
                    camera: StereoCamera) -> FrameResiduals:
    """Residuals and linearised correction shares of correspondences (live point, its matched map point).

    r(T) = g(T p) − g(q) in (u, v, d) (g the stereo projection); the shares are −H⁻¹ Jᵢᵀ rᵢ at T_true
    with H = Σ Jᵢᵀ Jᵢ, so that they sum to the Gauss-Newton step of all of them.
    """
    p = jnp.asarray(live_points, jnp.float32)
    reference = points_to_stereo(jnp.asarray(map_points, jnp.float32), camera)
    T_true = jnp.asarray(T_true, jnp.float32)

    def residual(xi):
        T = se3.exp(xi) @ T_true
        return points_to_stereo(p @ T[:3, :3].T + T[:3, 3], camera) - reference

    r = residual(jnp.zeros(6))
    J = jax.jacfwd(residual)(jnp.zeros(6))  # (N, 3, 6)
    H = np.einsum("nki,nkj->ij", np.asarray(J, np.float64), np.asarray(J, np.float64))
    g = np.einsum("nki,nk->ni", np.asarray(J, np.float64), np.asarray(r, np.float64))
    share = -np.linalg.solve(H + 1e-9 * np.eye(6), g.T).T
    live_uv = points_to_stereo(p, camera)
    return FrameResiduals(np.asarray(live_points)[:, 2], np.asarray(r, np.float64), np.asarray(live_uv)[:, 0], share)


def depth_table(frames: list[FrameResiduals], bins=DEPTH_BINS) -> list[dict]:
    """Per depth bin: inliers, their mean (du, dv, dd), and the mean over frames of the bin's share of
    the rotation about the camera's y axis (degrees) and of the translation along its x (cm)."""
    depth = np.concatenate([f.depth for f in frames])
    residual = np.concatenate([f.residual for f in frames])
    rows = []
    for lo, hi in zip(bins[:-1], bins[1:]):
        m = (depth >= lo) & (depth < hi)
        shares = np.array([f.share[(f.depth >= lo) & (f.depth < hi)].sum(axis=0) for f in frames])
        rows.append({"depth": (lo, hi), "inliers": int(m.sum()), "share_of_inliers": float(m.mean()),
                     "mean_residual_px": residual[m].mean(axis=0).tolist() if m.any() else [np.nan] * 3,
                     "yaw_share_deg": float(np.degrees(shares[:, 4].mean())),
                     "x_share_cm": float(100 * shares[:, 0].mean())})
    return rows
