"""NumPy helpers for 4x4 rigid transforms read from files (the jitted geometry lives in `geometry`)."""

from __future__ import annotations

import numpy as np


def invert(T_ab: np.ndarray) -> np.ndarray:
    """T_ba of (..., 4, 4) rigid transforms T_ab."""
    T_ab = np.asarray(T_ab, dtype=np.float64)
    C_ba = np.swapaxes(T_ab[..., :3, :3], -1, -2)
    T_ba = np.zeros_like(T_ab)
    T_ba[..., :3, :3] = C_ba
    T_ba[..., :3, 3] = -np.einsum("...ij,...j->...i", C_ba, T_ab[..., :3, 3])
    T_ba[..., 3, 3] = 1.0
    return T_ba


def from_rows(rows: np.ndarray) -> np.ndarray:
    """(N, 12) row-major [C | r] rows -> (N, 4, 4) transforms."""
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, 12)
    T = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    T[:, :3, :] = rows.reshape(-1, 3, 4)
    return T


def nearest_rigid(T: np.ndarray) -> np.ndarray:
    """Projects the rotation block of a (4, 4) transform onto SO(3) (values printed to ~6 digits)."""
    T = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    T[:3, :3] = U @ D @ Vt
    T[3] = [0.0, 0.0, 0.0, 1.0]
    return T


def quaternion_to_rotation(q_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z), any norm -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation between (N, 4) unit quaternions at fractions (N,) in [0, 1]."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)[:, None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    # q and -q are the same rotation: take the short way round.
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-9
    safe = np.where(small, 1.0, sin_theta)
    w0 = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(small, t, np.sin(t * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)
