"""Trajectories from frame-to-frame odometry."""

from __future__ import annotations

import numpy as np


def chain_odometry(vo: np.ndarray) -> np.ndarray:
    """Poses of every frame relative to the first, from frame-to-frame odometry.

    Args:
      vo: (N−1, 4, 4) float64, vo[k] = T_{k+1,k}.
    Returns:
      (N, 4, 4) float64 T_{k,0}.
    """
    vo = np.asarray(vo, dtype=np.float64)
    if vo.ndim != 3 or vo.shape[1:] != (4, 4):
        raise ValueError(f"vo must have shape (N-1, 4, 4), got {vo.shape}")
    poses = np.empty((len(vo) + 1, 4, 4))
    poses[0] = np.eye(4)
    for k, T in enumerate(vo):
        poses[k + 1] = T @ poses[k]
    return poses
