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
applied to the tracked results afterwards, not to the choice of the prior).

With `refit_frames`, each success is also refit together with the RANSAC inliers of the last few
accepted localizations, carried along the same VO (`window_refit`): one frame at night sees only the
headlit road a few metres ahead, where its heading trades against its sideways position; the frames
before it saw the same road at other distances.

It is causal and reads no ground truth; the VO is the stage-1 VO of both drives.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from selfsup_jax.data.transforms import invert
from selfsup_jax.geometry import StereoCamera, points_to_stereo, se3
from selfsup_jax.localization import consistency, metrics
from selfsup_jax.localization.localize import Correspondences
from selfsup_jax.plain import dataclass_from_config


@dataclasses.dataclass(frozen=True)
class TrackingSettings:
    """window: how many repeat frames back an accepted localization may serve as the prior (0 = no
    tracking: every frame uses the keyframe prior). search_radius_px: the dense search window and the
    classical match gate around each point's predicted pixel. max_translation (m), max_rotation_deg:
    RANSAC's bound around the prior (a few frames of VO drift and the localization's own error must
    fit inside). fallback: a tracked frame that fails is localized again with the keyframe prior.
    gain: a tracked success is reported (and carried on) as prior · exp(gain · log(prior⁻¹ · estimate)),
    a constant-gain filter of the localizations along the VO (1 = the estimate itself, no filtering).
    refit_frames: a success is refit together with the RANSAC inliers of up to this many earlier
    accepted localizations of the previous `window` repeat frames, carried along both drives' VO
    (`window_refit`; 0 = each frame alone). refit_threshold_px: a carried correspondence joins that
    refit only while the pose, carried back to its own frame, explains it within this many pixels in
    (u, v, d), the units of the localization's RANSAC threshold. A refit that leaves the tracked bound
    around the prior is not taken (the frame keeps its own estimate)."""

    window: int = 0
    search_radius_px: float = 12.0
    max_translation: float = 0.5
    max_rotation_deg: float = 3.0
    fallback: bool = False
    gain: float = 1.0
    refit_frames: int = 0
    refit_threshold_px: float = 2.0

    def __post_init__(self):
        for name in ("window", "refit_frames"):
            if getattr(self, name) < 0:
                raise ValueError(f"tracking setting '{name}' must be >= 0 (0 = off), got {getattr(self, name)}")
        for name in ("search_radius_px", "max_translation", "max_rotation_deg", "refit_threshold_px"):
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
    came from it (False: keyframe prior, for lack of a track or as the fallback). supports: (F,) the
    RANSAC inlier `Correspondences` of each successful frame's localization (what its window refit
    started from), None for a failed frame or where localize_one returned none.
    """

    T_map_live: np.ndarray
    success: np.ndarray
    num_inliers: np.ndarray
    attempted: np.ndarray
    tracked: np.ndarray
    supports: tuple = ()


@jax.jit
def _scaled(D, gain):
    return se3.exp(gain * se3.log(D))


def blend(T_a: np.ndarray, T_b: np.ndarray, gain: float) -> np.ndarray:
    """T_a · exp(gain · log(T_a⁻¹ · T_b)): the pose `gain` of the way from T_a to T_b along the geodesic."""
    D = invert(np.asarray(T_a, np.float64)) @ np.asarray(T_b, np.float64)  # small: float32 suffices for it
    return np.asarray(T_a, np.float64) @ np.asarray(_scaled(jnp.asarray(D, jnp.float32), gain), np.float64)


def window_refit(T_est: np.ndarray, support: Correspondences, earlier: Sequence[tuple[Correspondences, np.ndarray]],
                 camera: Any, threshold_px: float, size: int | None = None) -> tuple[np.ndarray, int]:
    """One frame's pose refit with the inlier correspondences of earlier frames, along both drives' VO.

    Frame n's pose T = T_{K_n L_n} is fit to its own inlier correspondences and to those of earlier
    frames j. Frame j's correspondence (live point p, map point q, each in its own camera) is explained
    by T carried back to frame j along both drives' VO, T_{K_j K_n} T T_{L_n L_j}, and its residual is
    measured where it was observed: between that pose's image of p and q's, in stereo coordinates
    (u, v, d), pixels. The fit is Gauss-Newton on the sum of squared residuals (every correspondence
    counts alike: in (u, v, d) a far point's error is a fraction of a pixel, not the metres its depth
    spans). Points seen a few metres earlier lie at other depths along the road than the current
    frame's: at night, where one frame's points sit on the headlit patch in front of the car and its
    heading trades against its sideways position, the window separates the two. A correspondence
    joins the fit only while the pose explains it within `threshold_px`: starting from `T_est`, twice
    (select, fit, select, fit), so an earlier frame that disagrees drops out. Correspondences with a
    weight of 0 are left out; the others count alike, unless the correspondences carry (u, v)
    information matrices (`Correspondences.information`, `localization.match_information`): then each
    (u, v) residual r counts as rᵀ Λ r (the selection still measures plain pixels).

    Args:
      T_est: (4, 4) the frame's own estimate T_{K_n L_n}.
      support: its inlier `Correspondences` (weights 0 outside the inliers).
      earlier: one (Correspondences, carrying) pair per earlier frame j: its inlier correspondences and
        the (2, 4, 4) stack of T_{K_n K_j} and T_{L_n L_j} that carry its map and live points.
      camera: stereo intrinsics; threshold_px: pixels in (u, v, d).
      size: pad the window to this many frames, so that one program serves every frame (None: as given).
    Returns:
      (T_{K_n L_n} (4, 4), how many of the window's correspondences it explains).
    """
    frames = [(support, np.stack([np.eye(4), np.eye(4)]))] + list(earlier)
    size = max(size or 0, len(frames))
    padding = (jax.tree_util.tree_map(np.zeros_like, support), np.stack([np.eye(4), np.eye(4)]))
    frames += [padding] * (size - len(frames))
    stacked = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *[f for f, _ in frames])
    carry = np.stack([t for _, t in frames]).astype(np.float32)
    T, count = _window_refit(jnp.asarray(T_est, jnp.float32), stacked, carry, StereoCamera.from_calibration(camera)
                             if not isinstance(camera, StereoCamera) else camera, float(threshold_px))
    return np.asarray(T, np.float64), int(count)


# Gauss-Newton steps after each selection of the explained correspondences, and selections.
_GN_STEPS, _SELECTIONS = 4, 2


@jax.jit
def _window_refit(T_est, c: Correspondences, carry, camera, threshold):
    T_map_inv, T_live = se3.inverse(carry[:, 0]), carry[:, 1]  # (W, 4, 4) T_{K_j K_n}, T_{L_n L_j}
    selected = c.valid & (c.weights > 0)
    reference = points_to_stereo(jnp.where(selected[..., None], c.map_points, jnp.array([0.0, 0.0, 1.0])), camera)

    def residuals(T):
        """(W, N, 3) (u, v, d) residuals of each frame's correspondences under T carried back to it,
        and (W, N) whether its live point lands in front of its keyframe's camera."""
        back = jnp.einsum("wij,jk,wkl->wil", T_map_inv, T, T_live)  # T_{K_j K_n} T T_{L_n L_j}
        moved = jnp.einsum("wij,wnj->wni", back[:, :3, :3], c.live_points) + back[:, None, :3, 3]
        ahead = moved[..., 2] > 1e-3
        uvd = points_to_stereo(jnp.where(ahead[..., None], moved, jnp.array([0.0, 0.0, 1.0])), camera)
        return uvd - reference, ahead

    def whitened(r):
        """Residuals scaled by the square root of each correspondence's (u, v) information."""
        if root is None:
            return r
        return jnp.concatenate([jnp.einsum("wnij,wnj->wni", root, r[..., :2]), r[..., 2:]], axis=-1)

    root = None
    if c.information is not None:
        values, vectors = jnp.linalg.eigh(c.information)
        root = jnp.einsum("wnij,wnj,wnkj->wnik", vectors, jnp.sqrt(jnp.maximum(values, 0.0)), vectors)

    def explained(T):
        r, ahead = residuals(T)
        return selected & ahead & (jnp.sum(jnp.square(r), axis=-1) < threshold ** 2)

    def step(T, keep):
        # Gauss-Newton on T = exp(ξ) T, with the 6 columns of the Jacobian by forward differentiation.
        r = lambda xi: whitened(residuals(se3.exp(xi) @ T)[0])  # noqa: E731
        J = jax.jacfwd(r)(jnp.zeros(6, T.dtype))  # (W, N, 3, 6)
        m = keep.astype(T.dtype)[..., None, None]
        H = jnp.einsum("wnki,wnkj->ij", m * J, J) + 1e-6 * jnp.eye(6, dtype=T.dtype)
        g = jnp.einsum("wnki,wnk->i", m * J, r(jnp.zeros(6, T.dtype)))
        T_new = se3.exp(-jnp.linalg.solve(H, g)) @ T
        return jnp.where((jnp.sum(keep) >= 3) & jnp.all(jnp.isfinite(T_new)), T_new, T)

    T = T_est
    for _ in range(_SELECTIONS):
        keep = explained(T)
        for _ in range(_GN_STEPS):
            T = step(T, keep)
    return T, jnp.sum(explained(T))


LocalizeOne = Callable[[int, "np.ndarray | None"], tuple]


def track(localize_one: LocalizeOne, teach_frames: np.ndarray, live_frames: np.ndarray, teach_poses: np.ndarray,
          repeat_poses: np.ndarray, settings: TrackingSettings, camera: Any = None) -> Track:
    """Localizes every live frame in order, each with the prior of the last accepted one.

    Args:
      localize_one: (i, prior) -> (T_map_live (4, 4), success, num_inliers, support) of live frame i
        against its keyframe; prior None = the keyframe prior (untracked settings), else a (4, 4)
        T_map_live guess (tracked settings). support: the inlier `localize.Correspondences` (weights 0
        outside the inliers), needed by `settings.refit_frames` (else it may be None or left out).
      teach_frames, live_frames: (F,) map keyframe and live frame index of each estimate; live_frames
        increasing.
      teach_poses, repeat_poses: (N, 4, 4) T_{k,0} of the teach and repeat drives' VO.
      settings: `TrackingSettings` (window > 0).
      camera: stereo intrinsics, needed by `settings.refit_frames`.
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
    if settings.refit_frames and camera is None:
        raise ValueError("tracking setting 'refit_frames' needs the stereo camera (track(camera=...))")
    supports: list = [None] * n
    last = None  # index of the last accepted localization
    accepted = []  # (index, inlier correspondences) of the latest accepted localizations, for the refit
    for i in range(n):
        here = (teach_frames[i], live_frames[i])
        recent = last is not None and settings.window > 0 and live_frames[i] - live_frames[last] <= settings.window
        prior = consistency.carried(T[last], teach_poses, repeat_poses, (teach_frames[last], live_frames[last]),
                                    here) if recent else None
        T_i, ok, count, support = _result(localize_one(i, prior), settings)
        tracked[i] = attempted[i] = prior is not None
        if prior is not None and not ok and settings.fallback:
            T_i, ok, count, support = _result(localize_one(i, None), settings)
            tracked[i] = False
        if ok and settings.refit_frames:
            earlier = [(c, _carrying(teach_poses, repeat_poses, (teach_frames[j], live_frames[j]), here))
                       for j, c in accepted if live_frames[i] - live_frames[j] <= settings.window]
            T_refit, _ = window_refit(T_i, support, earlier, camera, settings.refit_threshold_px,
                                      size=settings.refit_frames + 1)
            # Kept only within the tracked bound around the prior, measured as RANSAC measures it: the
            # correction T_refit · prior⁻¹ (`localize.pose_from_correspondences`).
            correction = T_refit @ invert(np.asarray(prior, np.float64)) if tracked[i] else np.eye(4)
            dt, dr = metrics.pose_errors(correction, np.eye(4))
            if dt <= settings.max_translation and dr <= settings.max_rotation_deg:
                T_i = T_refit
        if tracked[i] and ok and settings.gain < 1.0:
            T_i = blend(prior, T_i, settings.gain)
        T[i], success[i], inliers[i] = np.asarray(T_i, np.float64), bool(ok), int(count)
        if success[i]:
            last = i
            supports[i] = support
            if settings.refit_frames:
                accepted = (accepted + [(i, support)])[-settings.refit_frames:]
    return Track(T, success, inliers, attempted, tracked, tuple(supports))


def _result(out: tuple, settings: TrackingSettings) -> tuple:
    """localize_one's answer as (T, success, num_inliers, support)."""
    T_i, ok, count, support = (tuple(out) + (None,))[:4]
    if settings.refit_frames and ok and support is None:
        raise ValueError("tracking setting 'refit_frames' needs localize_one to return its inlier correspondences")
    return T_i, ok, count, support


def _carrying(teach_poses, repeat_poses, from_frames, to_frames) -> np.ndarray:
    """(2, 4, 4): T_{K_n K_j} and T_{L_n L_j}, which carry frame j's map and live points into frame n."""
    (k_j, l_j), (k_n, l_n) = from_frames, to_frames
    return np.stack([teach_poses[k_n] @ invert(teach_poses[k_j]), repeat_poses[l_n] @ invert(repeat_poses[l_j])])
