"""Frame-to-frame stereo VO with the learned features through the teach & repeat pipeline.

Each frame k + 1 is localized against frame k (`LearnedMethod.localize`: dense matching, RANSAC): the
first step with the keyframe prior (no motion), every later one with the tracked settings around the
previous step's motion (constant velocity). A step whose RANSAC fails repeats the previous motion, as
stage 1's VO does. Used by `experiments.learned_vo` to compare with stage 1's classical VO.
"""

from __future__ import annotations

import jax
import numpy as np

from selfsup_jax.data.transforms import invert
from selfsup_jax.geometry import StereoCamera
from selfsup_jax.localization.tracking import TrackingSettings
from selfsup_jax.progress import Progress


def learned_odometry(method, images: list, disparities: list, camera: StereoCamera,
                     tracking: TrackingSettings, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(N−1, 4, 4) vo[k] = T_{k+1,k} of consecutive frames, and (N−1,) bool: the step's RANSAC succeeded.

    `method` is an `evaluation.methods.LearnedMethod` (its `features` and `localize`); images and
    disparities are the drive's left images and their disparity maps, in order.

    Step k localizes frame k + 1 (live) against frame k (map): T_map_live = T_{k,k+1} = vo[k]⁻¹.
    """
    features = method.features(images, [("map", k) for k in range(len(images))])
    tracked = tracking.tracked(method.settings)
    base = jax.random.PRNGKey(seed)
    vo, ok = [], []
    motion = None  # the previous step's T_{k,k+1}
    progress = Progress("learned VO", total=len(images) - 1, unit="steps")
    for k in range(len(images) - 1):
        est = method.localize([features[k]], [features[k + 1].features], [disparities[k]], [disparities[k + 1]],
                              camera, [np.asarray(jax.random.fold_in(base, k))],
                              priors=None if motion is None else [motion],
                              settings=method.settings if motion is None else tracked, batch_size=1)
        success = bool(np.asarray(est.success)[0])
        T = np.asarray(est.T_ts, np.float64)[0] if success else (np.eye(4) if motion is None else motion)
        motion = T
        vo.append(invert(T))
        ok.append(success)
        progress.update()
    progress.close()
    return np.stack(vo), np.asarray(ok)
