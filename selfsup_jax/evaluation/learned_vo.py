"""Frame-to-frame stereo VO with the learned features through the teach & repeat pipeline.

Each frame k + 1 is localized against frame k (`LearnedMethod.localize`: dense matching, RANSAC):
with the tracked settings around the previous step's motion (constant velocity), and, before a first
success or after a failure, also with the keyframe prior and a few straight drives ahead. A step
whose RANSAC fails repeats the previous motion, as stage 1's VO does. Used by `experiments.learned_vo`
to compare with stage 1's classical VO.
"""

from __future__ import annotations

import jax
import numpy as np

from selfsup_jax.data.transforms import invert
from selfsup_jax.geometry import StereoCamera
from selfsup_jax.localization.tracking import TrackingSettings
from selfsup_jax.odometry.stereo_vo import forward_motion
from selfsup_jax.progress import Progress


def learned_odometry(method, images: list, disparities: list, camera: StereoCamera,
                     tracking: TrackingSettings, T_sv: np.ndarray | None = None,
                     start_forward: tuple[float, ...] = (0.5, 1.0, 2.0),
                     seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(N−1, 4, 4) vo[k] = T_{k+1,k} of consecutive frames, and (N−1,) bool: the step's RANSAC succeeded.

    `method` is an `evaluation.methods.LearnedMethod` (its `features` and `localize`); images and
    disparities are the drive's left images and their disparity maps, in order. Features are extracted
    in batches of `method.batch_size` as the drive advances, so only a few frames' maps are held.

    Step k localizes frame k + 1 (live) against frame k (map): T_map_live = T_{k,k+1} = vo[k]⁻¹. After a
    success the next step tries only that motion (tracked settings). Without one (the first steps, or
    after a failure) a step also tries the keyframe prior (untracked settings) and, with the camera's
    `T_sv`, straight drives of `start_forward` metres (tracked settings, as stage 1's VO starts), and
    keeps the success with most inliers; a step without any success repeats the last motion.
    """
    tracked = tracking.tracked(method.settings)
    base = jax.random.PRNGKey(seed)
    starts = [None] + ([invert(forward_motion(T_sv, d)) for d in start_forward] if T_sv is not None else [])
    chunk = max(1, int(getattr(method, "batch_size", 1)))
    held: dict[int, object] = {}

    def features(k):
        if k not in held:
            for j in [j for j in held if j < k - 1]:
                del held[j]
            frames = list(range(k, min(k + chunk, len(images))))
            held.update(zip(frames, method.features([images[j] for j in frames], [("map", j) for j in frames])))
        return held[k]

    vo, ok = [], []
    motion, failed = None, True  # the last successful step's T_{k,k+1}; whether the step before failed
    progress = Progress("learned VO", total=len(images) - 1, unit="steps")
    for k in range(len(images) - 1):
        best, best_inliers = None, -1
        candidates = ([motion] if motion is not None else []) + (starts if failed else [])
        for prior in candidates:
            est = method.localize([features(k)], [features(k + 1)], [disparities[k]], [disparities[k + 1]],
                                  camera, [np.asarray(jax.random.fold_in(base, k))],
                                  priors=None if prior is None else [prior],
                                  settings=method.settings if prior is None else tracked, batch_size=1)
            inliers = int(np.asarray(est.num_inliers)[0])
            if bool(np.asarray(est.success)[0]) and inliers > best_inliers:
                best, best_inliers = np.asarray(est.T_ts, np.float64)[0], inliers
        failed = best is None
        if best is not None:
            motion = best
        vo.append(invert(best if best is not None else (motion if motion is not None else np.eye(4))))
        ok.append(not failed)
        progress.update()
    progress.close()
    return np.stack(vo), np.asarray(ok)
