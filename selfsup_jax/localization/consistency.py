"""Temporal consistency of teach & repeat localizations along both drives' visual odometry.

A repeat drive is localized frame after frame against the taught one, and both drives have their own
VO. Two localizations m < n of the same repeat then predict each other: carried along the teach VO from
keyframe K_m to K_n and along the repeat VO from live frame L_m to L_n,

    T_{K_n L_n} ≈ T_{K_n K_m} · T_{K_m L_m} · T_{L_m L_n},

with an error of a few frames of VO drift. A RANSAC blunder (a consistent set of wrong matches) agrees
with no recent localization, and two blunders on different frames rarely agree with each other. So
`confirmed` keeps a successful localization only where a successful one of the previous `window`
repeat frames, carried this way, agrees with it within a translation and a rotation tolerance (the
drift of a few metres of VO stays well under them). It is causal: a repeat run online can apply it as
each frame arrives. No ground truth is involved.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from selfsup_jax.data.transforms import invert
from selfsup_jax.localization import metrics


@dataclasses.dataclass(frozen=True)
class ConsistencySettings:
    """window: how many repeat frames back a successful localization may confirm a later one (0 = no
    check); max_translation (m) and max_rotation_deg: the largest disagreement still called agreement."""
    window: int = 0
    max_translation: float = 0.15
    max_rotation_deg: float = 1.5

    def __post_init__(self):
        if self.window < 0 or self.max_translation <= 0 or self.max_rotation_deg <= 0:
            raise ValueError(f"consistency settings must have window >= 0 and positive tolerances, got {self}")

    @classmethod
    def from_config(cls, config) -> "ConsistencySettings":
        return cls(window=int(config.window), max_translation=float(config.max_translation),
                   max_rotation_deg=float(config.max_rotation_deg))


def carried(T_map_live: np.ndarray, teach_poses: np.ndarray, repeat_poses: np.ndarray,
            from_frames: tuple[int, int], to_frames: tuple[int, int]) -> np.ndarray:
    """The localization T_{K_m L_m} carried to (K_n, L_n) along both drives' VO.

    Args:
      T_map_live: (4, 4) T_{K_m L_m} (live camera → map camera).
      teach_poses, repeat_poses: (N, 4, 4) T_{k,0} of each drive (`odometry.chain_odometry` of its VO).
      from_frames: (K_m, L_m), the map keyframe and live frame of the localization.
      to_frames: (K_n, L_n).
    Returns:
      (4, 4) T_{K_n K_m} · T_{K_m L_m} · T_{L_m L_n}.
    """
    (k_m, l_m), (k_n, l_n) = from_frames, to_frames
    T_kn_km = teach_poses[k_n] @ invert(teach_poses[k_m])
    T_lm_ln = repeat_poses[l_m] @ invert(repeat_poses[l_n])
    return T_kn_km @ np.asarray(T_map_live, np.float64) @ T_lm_ln


def confirmed(T_map_live: np.ndarray, success: np.ndarray, teach_frames: np.ndarray, live_frames: np.ndarray,
              teach_poses: np.ndarray, repeat_poses: np.ndarray, settings: ConsistencySettings) -> np.ndarray:
    """Which successful localizations an earlier one confirms (`settings.window` = 0: all of them).

    Args:
      T_map_live: (F, 4, 4) estimates, in the order of the repeat drive.
      success: (F,) bool, RANSAC's verdict.
      teach_frames, live_frames: (F,) map keyframe and live frame index of each estimate.
      teach_poses, repeat_poses: (N, 4, 4) T_{k,0} of the teach and repeat drives' VO.
      settings: window and tolerances.
    Returns:
      (F,) bool: success and agreement with at least one successful estimate of the previous
      `settings.window` live frames, carried to this frame. The first successful frame has nothing
      to agree with and is not confirmed.
    """
    success = np.asarray(success, bool)
    if settings.window == 0:
        return success.copy()
    live_frames, teach_frames = np.asarray(live_frames), np.asarray(teach_frames)
    if np.any(np.diff(live_frames) <= 0):
        raise ValueError("live_frames must be increasing (the repeat drive's order)")
    out = np.zeros_like(success)
    earlier: list[int] = []  # successful estimates so far, newest last
    for n in np.flatnonzero(success):
        recent = [m for m in earlier if live_frames[n] - live_frames[m] <= settings.window]
        for m in reversed(recent):
            predicted = carried(T_map_live[m], teach_poses, repeat_poses, (teach_frames[m], live_frames[m]),
                                (teach_frames[n], live_frames[n]))
            dt, dr = metrics.pose_errors(T_map_live[n], predicted)  # of predicted⁻¹ · estimate
            if dt <= settings.max_translation and dr <= settings.max_rotation_deg:
                out[n] = True
                break
        earlier.append(int(n))
    return out
