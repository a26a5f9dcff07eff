"""Classical baselines for the localization table: OpenCV ORB, SIFT and AKAZE.

Detection and descriptor matching run in OpenCV; the 3-D points, RANSAC and refit are the learned
pipeline's (`localize.keypoint_points`, `localize.pose_from_matches`), so the methods differ only in
their keypoints, descriptors and matcher. Matching: k = 2 nearest neighbours both ways (Hamming for
the binary ORB / AKAZE descriptors, L2 for SIFT), Lowe's ratio test in both directions and a mutual
check (`match_descriptors`, which serves any float or binary descriptors). Keypoints are padded to a
fixed count so that every frame reuses one compiled RANSAC.

AKAZE lives in OpenCV's main module up to 4.x; the 5.x wheels on PyPI moved it to contrib
(`cv2.xfeatures2d.AKAZE_create` in opencv-contrib-python-headless), so `available(method)` looks in
both and the evaluation reports a method this build lacks as unavailable instead of failing.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

METHODS = ("orb", "sift", "akaze")


class ClassicalFeatures(NamedTuple):
    """Keypoints of one image, padded to a fixed count.

    keypoints: (K, 2) float32 (u, v) pixels (zeros in the padding).
    descriptors: (K, D) uint8 (ORB, AKAZE) or float32 (SIFT, SuperPoint).
    count: number of real keypoints (the first `count` rows).
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    count: int


_FACTORIES = {"orb": "ORB_create", "sift": "SIFT_create", "akaze": "AKAZE_create"}


def _factory(method: str):
    """OpenCV's constructor of the method: in the main module, else in contrib's `xfeatures2d` (where
    the 5.x contrib wheels keep AKAZE); None when this build has neither."""
    if method not in _FACTORIES:
        raise ValueError(f"unknown classical method {method!r}; expected one of {METHODS}")
    name = _FACTORIES[method]
    return getattr(cv2, name, None) or getattr(getattr(cv2, "xfeatures2d", None), name, None)


def available(method: str) -> bool:
    """Whether this OpenCV build provides the method (main module or contrib's xfeatures2d)."""
    return _factory(method) is not None


def make_detector(method: str, max_keypoints: int) -> cv2.Feature2D:
    """An OpenCV detector + descriptor for 'orb', 'sift' or 'akaze'."""
    if not available(method):
        raise RuntimeError(f"classical method {method!r} is not available in OpenCV {cv2.__version__} "
                           f"(neither cv2.{_FACTORIES[method]} nor cv2.xfeatures2d.{_FACTORIES[method]}; "
                           f"opencv-contrib-python-headless has it)")
    if method == "orb":
        # A small patch size and edge threshold keep keypoints close to the border of small images.
        return cv2.ORB_create(nfeatures=max_keypoints, edgeThreshold=15, patchSize=15)
    if method == "sift":
        return cv2.SIFT_create(nfeatures=max_keypoints)
    if method == "akaze":
        # A lower threshold than OpenCV's default: the default finds very few keypoints on small,
        # dark images.
        return _factory("akaze")(threshold=1e-4)


_NORMS = {"l2": cv2.NORM_L2, "hamming": cv2.NORM_HAMMING}


def _norm(method: str) -> str:
    return "l2" if method == "sift" else "hamming"


def grey(image: np.ndarray) -> np.ndarray:
    """(H, W) uint8 luminance of an (H, W, 3) uint8 RGB image (OpenCV's RGB2GRAY weights)."""
    return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)


def detect(method: str, detector: cv2.Feature2D, image: np.ndarray, max_keypoints: int) -> ClassicalFeatures:
    """Keypoints and descriptors of an (H, W, 3) uint8 RGB image, strongest first, padded to max_keypoints."""
    keypoints, descriptors = detector.detectAndCompute(grey(image), None)
    dim, dtype = (128, np.float32) if method == "sift" else (detector.descriptorSize(), np.uint8)
    if method == "akaze" and descriptors is not None:
        dim = descriptors.shape[1]
    out_kp = np.zeros((max_keypoints, 2), np.float32)
    out_desc = np.zeros((max_keypoints, dim), dtype)
    if descriptors is None or not keypoints:
        return ClassicalFeatures(out_kp, out_desc, 0)
    order = np.argsort([-k.response for k in keypoints], kind="stable")[:max_keypoints]
    count = len(order)
    out_kp[:count] = np.array([keypoints[i].pt for i in order], np.float32)
    out_desc[:count] = descriptors[order]
    return ClassicalFeatures(out_kp, out_desc, count)


def match(method: str, live: ClassicalFeatures, map_: ClassicalFeatures, ratio: float = 0.8) -> np.ndarray:
    """Live → map matches of a method's descriptors (`match_descriptors` in its norm)."""
    return match_descriptors(live, map_, ratio, _norm(method))


def match_descriptors(live: ClassicalFeatures, map_: ClassicalFeatures, ratio: float = 0.8,
                      norm: str = "l2") -> np.ndarray:
    """Live → map matches with the ratio test both ways and a mutual check.

    Args:
      norm: 'l2' (float descriptors) or 'hamming' (binary uint8 descriptors).
    Returns:
      (K_live,) int32 index into the map keypoints, −1 for none (and for the padding).
    """
    matches = np.full(live.keypoints.shape[0], -1, np.int32)
    if live.count < 2 or map_.count < 2:
        return matches
    matcher = cv2.BFMatcher(_NORMS[norm])
    d_live, d_map = live.descriptors[: live.count], map_.descriptors[: map_.count]

    def ratio_nn(a, b) -> np.ndarray:
        nn = np.full(a.shape[0], -1, np.int64)
        for pair in matcher.knnMatch(a, b, k=2):
            if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
                nn[pair[0].queryIdx] = pair[0].trainIdx
        return nn

    forward, backward = ratio_nn(d_live, d_map), ratio_nn(d_map, d_live)
    ok = forward >= 0
    ok[ok] = backward[forward[ok]] == np.flatnonzero(ok)
    matches[: live.count][ok] = forward[ok]
    return matches
