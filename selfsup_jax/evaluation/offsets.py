"""Signed feature offsets by depth: the table that shows a bias a pose fit turns into a rotation.

`signed_bias` is shared by the analyses `experiments.match_precision` (matches against ground-truth
projections) and `experiments.same_pose` (matches between two renders of one pose, `sift_offsets`
and `learned_offsets`). Analysis only: nothing here feeds training or matching.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import cv2
import jax.numpy as jnp
import numpy as np

from selfsup_jax.features import matching

# Learned matches are searched within this many pixels of the keypoint (a tracked localization's window).
SEARCH_RADIUS_PX = 12.0

# Depth bins of the signed-error table (metres).
DEPTH_BINS = (0.0, 5.0, 10.0, 15.0, 30.0, np.inf)


class BiasRow(NamedTuple):
    """Signed match errors in one depth bin: matches in the bin, those within `within` px, their mean
    du and dv (pixels, match − truth; NaN when none) and the bin's median |error|."""

    lo: float
    hi: float
    count: int
    within: int
    mean_du: float
    mean_dv: float
    median_error: float


def signed_bias(errors_uv: np.ndarray, depth: np.ndarray, bins=DEPTH_BINS, within: float = 3.0) -> list[BiasRow]:
    """The signed mean error of the matches within `within` px of the truth, by depth bin.

    Args:
      errors_uv: (N, 2) match − true projection, pixels.
      depth: (N,) the live points' depths, metres.
      bins: increasing bin edges; bin i is [bins[i], bins[i + 1]).
      within: the matches that enter the means (a RANSAC inlier's scale; the far tail of wrong
        matches would swamp a bias of a fraction of a pixel).
    """
    errors_uv = np.asarray(errors_uv, np.float64).reshape(-1, 2)
    depth = np.asarray(depth, np.float64).reshape(-1)
    if len(errors_uv) != len(depth):
        raise ValueError(f"signed_bias: {len(errors_uv)} errors but {len(depth)} depths")
    norm = np.linalg.norm(errors_uv, axis=1)
    rows = []
    for lo, hi in zip(bins[:-1], bins[1:]):
        in_bin = (depth >= lo) & (depth < hi)
        close = in_bin & (norm < within)
        mean = errors_uv[close].mean(axis=0) if close.any() else np.full(2, np.nan)
        rows.append(BiasRow(float(lo), float(hi), int(in_bin.sum()), int(close.sum()), float(mean[0]),
                            float(mean[1]), float(np.median(norm[in_bin])) if in_bin.any() else float("nan")))
    return rows


def _depth_at(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    height, width = depth.shape
    col = np.clip(np.round(uv[:, 0]).astype(int), 0, width - 1)
    row = np.clip(np.round(uv[:, 1]).astype(int), 0, height - 1)
    return depth[row, col]


def sift_offsets(map_image: np.ndarray, live_image: np.ndarray, depth: np.ndarray,
                 ratio: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """SIFT matches of two (H, W, 3) uint8 renders of one pose.

    Returns (N, 2) offsets (map keypoint − live keypoint, pixels) and (N,) the depth at each live
    keypoint (`depth`: (H, W) metres, inf for the sky).
    """
    sift = cv2.SIFT_create()
    grey = lambda x: cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)  # noqa: E731
    kl, dl = sift.detectAndCompute(grey(live_image), None)
    km, dm = sift.detectAndCompute(grey(map_image), None)
    if dl is None or dm is None or len(km) < 2:
        return np.zeros((0, 2)), np.zeros(0)
    live_uv, map_uv = [], []
    for pair in cv2.BFMatcher(cv2.NORM_L2).knnMatch(dl, dm, k=2):
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
            live_uv.append(kl[pair[0].queryIdx].pt)
            map_uv.append(km[pair[0].trainIdx].pt)
    live_uv, map_uv = np.asarray(live_uv, np.float64).reshape(-1, 2), np.asarray(map_uv, np.float64).reshape(-1, 2)
    return map_uv - live_uv, _depth_at(depth, live_uv)


def learned_offsets(dense: Callable, temperature: float, map_image: np.ndarray, live_image: np.ndarray,
                    depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The network's dense matches of the live keypoints over the map render (`sift_offsets`' outputs).

    Args:
      dense: image (H, W, 3) uint8 -> `inference.DenseFeatures` (jitted); temperature: the model's
        matching temperature.
    """
    f_map, f_live = dense(jnp.asarray(map_image)), dense(jnp.asarray(live_image))
    known = np.isfinite(depth) & (depth > 0)
    keypoints = f_live.features.keypoints
    match = matching.dense_match(f_live.features.descriptors, f_map.descriptor_maps, temperature, 2, 2,
                                 trg_valid=jnp.asarray(known), src_uv=keypoints, search_radius=SEARCH_RADIUS_PX)
    live_uv = np.asarray(keypoints, np.float64)
    z = _depth_at(depth, live_uv)
    keep = np.asarray(match.valid) & np.isfinite(z)
    return (np.asarray(match.uv, np.float64) - live_uv)[keep], z[keep]
