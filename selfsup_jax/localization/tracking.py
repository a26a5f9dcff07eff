"""Teach & repeat tracking: each localization is searched near the previous one, carried along the VO.

A repeat drive is localized frame after frame against the taught drive. Once a frame is localized,
the next one is already known to within a few frames of VO drift: the last accepted localization
T_{K_m L_m}, carried along the teach VO from keyframe K_m to K_n and along the repeat VO from live
frame L_m to L_n (`consistency.carried`), predicts T_{K_n L_n}. `track` uses that prediction as the
prior of the next localization (`localize.localize_dense(prior=...)`, `pose_from_matches(prior=...)`):
dense matches are searched in a small window around each point's predicted position, classical
matches are kept only near it, and RANSAC may move the pose only a little from it. A consistent set
of wrong matches far from the track, the blunder that a weak matcher's RANSAC otherwise returns at
night, is then out of reach.

A frame without a recent accepted localization (the first one, or after `window` frames of
failures) is localized with the keyframe prior alone (the untracked settings), which is how a wrong
track is left; with `fallback`, so is every tracked frame whose tracked search fails (more successes,
more of them wrong at night). A wrong first localization that RANSAC accepts starts a wrong track,
which lasts until its frames fail within the tracked bound (the consistency check, `consistency`, is
applied to the tracked results afterwards, not to the choice of the prior). It is causal and reads no ground truth; the VO is the stage-1 VO of
both drives.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from selfsup_jax.data.transforms import invert
from selfsup_jax.geometry import se3
from selfsup_jax.localization import consistency
from selfsup_jax.plain import dataclass_from_config


@dataclasses.dataclass(frozen=True)
class TrackingSettings:
    """window: how many repeat frames back an accepted localization may serve as the prior (0 = no
    tracking: every frame uses the keyframe prior). search_radius_px: the dense search window and the
    classical match gate around each point's predicted pixel. max_translation (m), max_rotation_deg:
    RANSAC's bound around the prior (a few frames of VO drift and the localization's own error must
    fit inside). fallback: a tracked frame that fails is localized again with the keyframe prior.
    gain: a tracked success is reported (and carried on) as prior · exp(gain · log(prior⁻¹ · estimate)),
    a constant-gain filter of the localizations along the VO (1 = the estimate itself, no filtering)."""

    window: int = 0
    search_radius_px: float = 12.0
    max_translation: float = 0.5
    max_rotation_deg: float = 3.0
    fallback: bool = False
    gain: float = 1.0

    def __post_init__(self):
        if self.window < 0:
            raise ValueError(f"tracking setting 'window' must be >= 0 (0 = off), got {self.window}")
        for name in ("search_radius_px", "max_translation", "max_rotation_deg"):
            if not getattr(self, name) > 0:
                raise ValueError(f"tracking setting '{name}' must be > 0, got {getattr(self, name)!r}")
        if not 0.0 < self.gain <= 1.0:
            raise ValueError(f"tracking setting 'gain' must be in (0, 1] (1 = no filtering), got {self.gain!r}")

    @classmethod
    def from_config(cls, config: Any) -> "TrackingSettings":
        return dataclass_from_config(cls, config, "tracking settings")

    def tracked(self, settings):
        """The `LocalizationSettings` of a tracked frame: this window and bound, the rest unchanged."""
        return dataclasses.replace(settings, search_radius_px=self.search_radius_px,
                                   max_translation=self.max_translation, max_rotation_deg=self.max_rotation_deg)


@dataclasses.dataclass
class Track:
    """What `track` returns, per live frame in the repeat drive's order.

    T_map_live: (F, 4, 4); success: (F,) bool; num_inliers: (F,) int; attempted: (F,) bool, a tracked
    search was made (a recent accepted localization existed); tracked: (F,) bool, the reported estimate
    came from it (False: keyframe prior, for lack of a track or as the fallback).
    """

    T_map_live: np.ndarray
    success: np.ndarray
    num_inliers: np.ndarray
    attempted: np.ndarray
    tracked: np.ndarray


@jax.jit
def _scaled(D, gain):
    return se3.exp(gain * se3.log(D))


def blend(T_a: np.ndarray, T_b: np.ndarray, gain: float) -> np.ndarray:
    """T_a · exp(gain · log(T_a⁻¹ · T_b)): the pose `gain` of the way from T_a to T_b along the geodesic."""
    D = invert(np.asarray(T_a, np.float64)) @ np.asarray(T_b, np.float64)  # small: float32 suffices for it
    return np.asarray(T_a, np.float64) @ np.asarray(_scaled(jnp.asarray(D, jnp.float32), gain), np.float64)


LocalizeOne = Callable[[int, "np.ndarray | None"], tuple[np.ndarray, bool, int]]


def track(localize_one: LocalizeOne, teach_frames: np.ndarray, live_frames: np.ndarray, teach_poses: np.ndarray,
          repeat_poses: np.ndarray, settings: TrackingSettings) -> Track:
    """Localizes every live frame in order, each with the prior of the last accepted one.

    Args:
      localize_one: (i, prior) -> (T_map_live (4, 4), success, num_inliers) of live frame i against its
        keyframe; prior None = the keyframe prior (untracked settings), else a (4, 4) T_map_live
        guess (tracked settings).
      teach_frames, live_frames: (F,) map keyframe and live frame index of each estimate; live_frames
        increasing.
      teach_poses, repeat_poses: (N, 4, 4) T_{k,0} of the teach and repeat drives' VO.
      settings: `TrackingSettings` (window > 0).
    Returns:
      `Track`.
    """
    teach_frames, live_frames = np.asarray(teach_frames), np.asarray(live_frames)
    if np.any(np.diff(live_frames) <= 0):
        raise ValueError("live_frames must be increasing (the repeat drive's order)")
    n = len(live_frames)
    T = np.tile(np.eye(4), (n, 1, 1))
    success, inliers, tracked = np.zeros(n, bool), np.zeros(n, np.int64), np.zeros(n, bool)
    attempted = np.zeros(n, bool)
    last = None  # index of the last accepted localization
    for i in range(n):
        prior = None
        if last is not None and settings.window > 0 and live_frames[i] - live_frames[last] <= settings.window:
            prior = consistency.carried(T[last], teach_poses, repeat_poses, (teach_frames[last], live_frames[last]),
                                        (teach_frames[i], live_frames[i]))
        T_i, ok, count = localize_one(i, prior)
        tracked[i] = attempted[i] = prior is not None
        if prior is not None and not ok and settings.fallback:
            T_i, ok, count = localize_one(i, None)
            tracked[i] = False
        if tracked[i] and ok and settings.gain < 1.0:
            T_i = blend(prior, T_i, settings.gain)
        T[i], success[i], inliers[i] = np.asarray(T_i, np.float64), bool(ok), int(count)
        if success[i]:
            last = i
    return Track(T, success, inliers, attempted, tracked)
