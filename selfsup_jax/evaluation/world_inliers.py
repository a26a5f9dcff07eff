"""ORB and SIFT on a generated world: keypoint counts and ORB inliers between experiences at the same
place (ground truth chooses the places; evaluation only). Part of `experiments.world_report`.

- `feature_counts`: ORB / SIFT keypoints per image.
- `orb_inlier_matrix`: ORB matched across experiences at the same place, 3-D points from SGBM, RANSAC
  inliers (the classical localization pipeline of `selfsup_jax.localization`), by experience pair;
  `pair_means` and `inliers_by_gap` summarise it.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np

from selfsup_jax.data import Dataset, StereoCalibration
from selfsup_jax.data.disparity import compute_disparity
from selfsup_jax.localization import classical
from selfsup_jax.localization.localize import LocalizationSettings, keypoint_points, pose_from_matches
from selfsup_jax.progress import Progress


def feature_counts(images: Sequence[np.ndarray], max_keypoints: int = 1000) -> dict[str, float]:
    """Mean ORB and SIFT keypoint counts over (H, W, 3) uint8 images (project detectors)."""
    out = {}
    for method in ("orb", "sift"):
        detector = classical.make_detector(method, max_keypoints)
        out[method] = float(np.mean([classical.detect(method, detector, im, max_keypoints).count
                                     for im in images]))
    return out


class OrbInliers:
    """ORB inlier counts between the same place in two experiences, through the project's
    classical localization pipeline (ORB, ratio + mutual matching, SGBM 3-D points, RANSAC)."""

    def __init__(self, calib: StereoCalibration, max_keypoints: int = 500, seed: int = 0,
                 settings: LocalizationSettings = LocalizationSettings()):
        self.calib, self.max_keypoints, self.settings = calib, max_keypoints, settings
        self.detector = classical.make_detector("orb", max_keypoints)
        self.key = jax.random.key(seed)

        def pose(live_kp, live_disp, map_kp, map_disp, matches, key):
            live_points, live_valid = keypoint_points(live_kp, live_disp, calib, settings)
            map_points, map_valid = keypoint_points(map_kp, map_disp, calib, settings)
            weights = (matches >= 0).astype(np.float32)
            return pose_from_matches(live_points, live_valid, map_points, map_valid, matches, weights,
                                     calib, key, settings).num_inliers

        self._pose = jax.jit(pose)

    def features(self, left: np.ndarray, right: np.ndarray):
        """(ClassicalFeatures, disparity (H, W) float32 NaN-invalid) of one stereo frame."""
        feats = classical.detect("orb", self.detector, left, self.max_keypoints)
        return feats, compute_disparity(left, right, calibration=self.calib)

    def inliers(self, live, map_) -> int:
        (live_f, live_d), (map_f, map_d) = live, map_
        matches = classical.match("orb", live_f, map_f)
        self.key, sub = jax.random.split(self.key)
        return int(self._pose(live_f.keypoints, live_d, map_f.keypoints, map_d, matches, sub))


def orb_inlier_matrix(dataset: Dataset, frames: np.ndarray, calib: StereoCalibration,
                      progress: bool = True) -> np.ndarray:
    """(E, E, P) ORB RANSAC inliers between experiences a (map) and b (live) at P places; the
    diagonal (an experience against itself) is NaN.

    Args:
      frames: (E, P) frame index of each place in each experience (`place_frames`).
    """
    num_exp, num_places = frames.shape
    orb = OrbInliers(calib)
    feats = [[orb.features(*dataset[e].stereo(int(frames[e, p]))) for p in range(num_places)]
             for e in range(num_exp)]
    out = np.full((num_exp, num_exp, num_places), np.nan)
    bar = Progress("ORB inliers", total=num_exp * (num_exp - 1) // 2, unit="pairs") if progress else None
    for a in range(num_exp):
        for b in range(a + 1, num_exp):
            for p in range(num_places):
                out[a, b, p] = out[b, a, p] = orb.inliers(feats[b][p], feats[a][p])
            if bar:
                bar.update()
    if bar:
        bar.close()
    return out


def pair_means(matrix: np.ndarray) -> np.ndarray:
    """(E, E) mean over places of an (E, E, P) inlier matrix; NaN on the diagonal."""
    out = np.full(matrix.shape[:2], np.nan)
    for a in range(matrix.shape[0]):
        for b in range(matrix.shape[1]):
            if a != b:
                out[a, b] = np.nanmean(matrix[a, b])
    return out


def inliers_by_gap(matrix: np.ndarray) -> dict[int, float]:
    """Mean inliers (over places and pairs) for each experience-index gap |a − b| ≥ 1."""
    num_exp = matrix.shape[0]
    return {g: float(np.mean([np.nanmean(matrix[a, a + g]) for a in range(num_exp - g)]))
            for g in range(1, num_exp)}
