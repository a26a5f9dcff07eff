"""Evaluation of a generated world: does it pose the paper's problem? (ground truth allowed here)

- `place_frames`: the frame of every experience nearest (true position) to chosen places.
- `disparity_accuracy`: SGBM disparity against the exact disparity re-rendered from the world config.
- `photometric_consistency`: right image warped to the left with the exact disparity.

The feature checks of the report (ORB / SIFT counts, ORB inliers between experiences) run the
localization pipeline and live in `selfsup_jax.evaluation.world_inliers`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from selfsup_jax.data import Dataset, StereoCalibration
from selfsup_jax.data.disparity import compute_disparity, params_for_width
from selfsup_jax.world.render import T_left_right, exact_disparity, render_depth, render_stereo
from selfsup_jax.world.scene import World


def place_frames(poses: Sequence[np.ndarray], places: np.ndarray) -> np.ndarray:
    """(E, P) int: per experience, the frame whose camera is nearest to each place.

    Args:
      poses: E arrays (N_e, 4, 4) of T_world_cam (ground truth).
      places: (P, 3) world positions.
    """
    out = np.empty((len(poses), len(places)), np.int64)
    for e, T in enumerate(poses):
        d = np.linalg.norm(T[None, :, :3, 3] - places[:, None], axis=-1)
        out[e] = np.argmin(d, axis=1)
    return out


def reference_places(poses: Sequence[np.ndarray], count: int, margin: int = 2) -> np.ndarray:
    """(count, 3) camera positions of the first experience, evenly spaced in frame index."""
    first = poses[0]
    index = np.linspace(margin, len(first) - 1 - margin, count).round().astype(int)
    return first[index, :3, 3]


def _grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)


def disparity_accuracy(left: np.ndarray, right: np.ndarray, depth: np.ndarray,
                       calib: StereoCalibration) -> dict[str, float]:
    """SGBM (project parameters) against the exact disparity of one pair.

    `coverage` is the fraction of pixels with a finite exact depth, inside the columns SGBM can
    match (u ≥ numDisparities), where SGBM returns a valid value; errors are over pixels valid in both.
    """
    sgbm = compute_disparity(left, right, calibration=calib)
    exact = exact_disparity(depth, calib)
    num = params_for_width(calib.width).num_disparities
    matchable = np.isfinite(depth) & (exact > 0)
    matchable[:, :num] = False
    valid = matchable & np.isfinite(sgbm)
    err = np.abs(sgbm[valid] - exact[valid])
    return {
        "median_abs_error_px": float(np.median(err)) if err.size else float("nan"),
        "mean_abs_error_px": float(np.mean(err)) if err.size else float("nan"),
        "bad_1px": float(np.mean(err > 1.0)) if err.size else float("nan"),
        "coverage": float(valid.sum() / max(matchable.sum(), 1)),
    }


def warp_right_to_left(right: np.ndarray, disparity: np.ndarray) -> np.ndarray:
    """Right image sampled at (u − d, v) for every left pixel (bilinear), same shape as `right`."""
    h, w = disparity.shape
    map_x = (np.arange(w)[None, :] - disparity).astype(np.float32)
    map_y = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, axis=1)
    return cv2.remap(right, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def visible_in_right(depth_left: np.ndarray, depth_right: np.ndarray, calib: StereoCalibration,
                     tolerance: float = 0.01) -> np.ndarray:
    """(H, W) bool: left pixels whose surface point is seen by the right camera (not occluded, not
    out of view, not sky), judged by the right depth at the corresponding pixel."""
    disparity = exact_disparity(depth_left, calib)
    u_right = np.arange(calib.width)[None, :] - disparity
    finite_right = np.where(np.isfinite(depth_right), depth_right, 1e9).astype(np.float32)
    h, w = depth_left.shape
    lo = np.clip(np.floor(u_right).astype(int), 0, w - 1)
    hi = np.clip(lo + 1, 0, w - 1)
    rows = np.arange(h)[:, None]
    # Both neighbours must agree with the left depth, so that pixels next to an occluding edge count
    # as occluded (their interpolated value would mix two surfaces).
    z = depth_left.astype(np.float64)
    ok = (np.abs(finite_right[rows, lo] - z) < tolerance * z) & (np.abs(finite_right[rows, hi] - z) < tolerance * z)
    return np.isfinite(depth_left) & (u_right >= 0) & (u_right <= w - 1) & ok


def photometric_consistency(left: np.ndarray, right: np.ndarray, depth_left: np.ndarray,
                            depth_right: np.ndarray, calib: StereoCalibration) -> dict[str, float]:
    """Mean / median absolute grey difference (0–255) between the left image and the right image
    warped by the exact disparity, over left pixels visible in the right camera."""
    warped = warp_right_to_left(_grey(right), exact_disparity(depth_left, calib))
    visible = visible_in_right(depth_left, depth_right, calib)
    diff = np.abs(_grey(left) - warped)[visible]
    return {"mean_abs_diff": float(diff.mean()) if diff.size else float("nan"),
            "median_abs_diff": float(np.median(diff)) if diff.size else float("nan"),
            "visible_fraction": float(visible.mean())}


def right_depth(world: World, T_world_cam: np.ndarray, calib: StereoCalibration) -> np.ndarray:
    return render_depth(world, np.asarray(T_world_cam) @ T_left_right(calib), calib)


def photometric_report(world: World, dataset: Dataset, experience: int, frames: Sequence[int],
                       calib: StereoCalibration) -> dict[str, Any]:
    """Photometric consistency of stored (noisy) pairs and of noise-free re-renders of the same poses
    (the experience metadata is the conditions dict it was rendered with)."""
    exp = dataset[experience]
    poses = exp.ground_truth()
    conditions = exp.metadata
    stored, clean = [], []
    for k in frames:
        depth_l = render_depth(world, poses[k], calib)
        depth_r = right_depth(world, poses[k], calib)
        left, right = exp.stereo(k)
        stored.append(photometric_consistency(left, right, depth_l, depth_r, calib))
        left0, right0, _ = render_stereo(world, poses[k], calib, conditions, noise_seed=None)
        clean.append(photometric_consistency(left0, right0, depth_l, depth_r, calib))

    def mean(rows, key):
        return float(np.nanmean([r[key] for r in rows]))

    return {"experience": exp.name, "label": exp.metadata.get("label"), "frames": len(frames),
            "stored_mean_abs_diff": mean(stored, "mean_abs_diff"),
            "stored_median_abs_diff": mean(stored, "median_abs_diff"),
            "noise_free_mean_abs_diff": mean(clean, "mean_abs_diff"),
            "noise_free_median_abs_diff": mean(clean, "median_abs_diff"),
            "visible_fraction": mean(stored, "visible_fraction")}
