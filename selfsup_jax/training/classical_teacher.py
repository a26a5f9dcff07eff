"""A classical teacher for cross-drive training pairs: the SIFT stereo + RANSAC pose of the pair.

The learned E-step starts from a random network, whose matches across lighting are tens of pixels
off; its pose is then a loose consensus that teaches the network little. A classical detector needs
no training and no ground truth: SIFT keypoints of the two images, matched with the ratio test both
ways and a mutual check, lifted to 3-D by the pair's own stereo disparity and fed to the same RANSAC
+ weighted refit as localization (`localize.pose_from_matches`, with 512 hypotheses: SIFT's matches
are mostly right, unlike the learned ones that the evaluation's 2048 are for). Where that pose is well supported
(enough inliers, and enough of the matches agree with it) it is the pair's teacher; elsewhere (most
night pairs, where SIFT finds few matches) the learned E-step stays the teacher.

Reads no ground truth. The pose of a pair depends on the pair only (the RANSAC key is derived from
the row), so a resumed run sees the same teachers.
"""

from __future__ import annotations

import dataclasses
import threading
import zlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from selfsup_jax import geometry
from selfsup_jax.localization import classical
from selfsup_jax.localization.localize import LocalizationSettings, keypoint_points, pose_from_matches


class ClassicalPose(NamedTuple):
    """The classical teacher's answer for one pair.

    T_ts: (4, 4) float64 source → target pose (the identity when not accepted).
    accepted: the pose is well supported and may teach.
    num_inliers: RANSAC inliers; num_matches: descriptor matches with a 3-D point on both sides.
    """

    T_ts: np.ndarray
    accepted: bool
    num_inliers: int
    num_matches: int


# Localization's pipeline: 2 px in (u, v, d), refit, depth weighting, no 3-D point across a depth
# edge, 512 hypotheses.
DEFAULT_SETTINGS = LocalizationSettings(num_hypotheses=512, threshold=2.0, min_inliers=10, refit=True,
                                        depth_weighting=True, depth_edge_px=1.0)


@jax.jit
def _pose(trg_kp, src_kp, matches, trg_disp, src_disp, camera, key):
    settings = DEFAULT_SETTINGS
    src_pts, src_valid = keypoint_points(src_kp, src_disp, camera, settings)
    trg_pts, trg_valid = keypoint_points(trg_kp, trg_disp, camera, settings)
    weights = jnp.ones(src_kp.shape[:1], jnp.float32)
    estimate = pose_from_matches(src_pts, src_valid, trg_pts, trg_valid, matches, weights, camera, key, settings)
    safe = jnp.where(matches >= 0, matches, 0)
    usable = (matches >= 0) & src_valid & trg_valid[safe]
    return estimate, jnp.sum(usable)


@dataclasses.dataclass
class ClassicalTeacher:
    """SIFT (or ORB / AKAZE) stereo pose of a pair, accepted when well supported.

    Attributes:
      method: 'sift', 'orb' or 'akaze' (`localization.classical`).
      max_keypoints: detector budget per image.
      ratio: Lowe's ratio of the matcher.
      min_inliers: a pose is accepted with at least this many RANSAC inliers ...
      min_inlier_ratio: ... that are at least this share of the usable matches (a consistent refit:
        a loose consensus among many wrong matches is refused).
      seed: RANSAC seed (each pair's key is derived from it and the pair).
    """

    method: str = "sift"
    max_keypoints: int = 500
    ratio: float = 0.8
    min_inliers: int = 30
    min_inlier_ratio: float = 0.3
    seed: int = 0

    def __post_init__(self):
        if not classical.available(self.method):
            raise ValueError(f"train.classical_teacher: OpenCV {self.method!r} is not available in this build")
        self._lock = threading.Lock()
        self._detector = classical.make_detector(self.method, self.max_keypoints)
        self._cache: dict[tuple, ClassicalPose] = {}
        self.asked = self.accepted = 0

    def _features(self, image: np.ndarray) -> classical.ClassicalFeatures:
        image = np.asarray(image)
        if image.dtype != np.uint8:
            image = np.clip(np.round(image * 255.0), 0, 255).astype(np.uint8)
        return classical.detect(self.method, self._detector, image, self.max_keypoints)

    def pose(self, row: tuple, src_image: np.ndarray, trg_image: np.ndarray, src_disparity: np.ndarray,
             trg_disparity: np.ndarray, camera: geometry.StereoCamera) -> ClassicalPose:
        """The teacher of one pair `row` (source experience, frame, target experience, frame).

        Images (H, W, 3) RGB (uint8, or float in [0, 1]); disparities (H, W), NaN or ≤ 0 unknown.
        Answers are cached per row.
        """
        # One answer at a time: the OpenCV detector is shared, and a row is computed once.
        with self._lock:
            if row in self._cache:
                return self._cache[row]
            answer = self._compute(row, src_image, trg_image, src_disparity, trg_disparity, camera)
            self._cache[row] = answer
            self.asked += 1
            self.accepted += int(answer.accepted)
        return answer

    def _compute(self, row, src_image, trg_image, src_disparity, trg_disparity, camera) -> ClassicalPose:
        src, trg = self._features(src_image), self._features(trg_image)
        matches = classical.match(self.method, src, trg, self.ratio)
        key = jax.random.fold_in(jax.random.key(self.seed), zlib.crc32(repr(row).encode()) & 0x7FFFFFFF)
        estimate, usable = jax.device_get(_pose(
            jnp.asarray(trg.keypoints), jnp.asarray(src.keypoints), jnp.asarray(matches),
            jnp.asarray(trg_disparity, jnp.float32), jnp.asarray(src_disparity, jnp.float32), camera, key))
        inliers, usable = int(estimate.num_inliers), int(usable)
        accepted = bool(estimate.success) and inliers >= self.min_inliers \
            and inliers >= self.min_inlier_ratio * max(usable, 1) and bool(np.all(np.isfinite(estimate.T_ts)))
        return ClassicalPose(np.asarray(estimate.T_ts, np.float64) if accepted else np.eye(4),
                             accepted, inliers, usable)


def from_config(train_config, seed: int = 0) -> ClassicalTeacher | None:
    """The teacher a training config asks for (`train.classical_teacher`, '' = none)."""
    method = str(train_config.get("classical_teacher", "") or "")
    if not method:
        return None
    if method not in classical.METHODS:
        raise ValueError(f"config field 'train.classical_teacher' must be '' or one of {classical.METHODS}, "
                         f"got {method!r}")
    return ClassicalTeacher(method=method,
                            min_inliers=int(train_config.get("classical_min_inliers", 30)),
                            min_inlier_ratio=float(train_config.get("classical_min_inlier_ratio", 0.3)),
                            seed=seed)
