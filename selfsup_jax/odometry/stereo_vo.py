"""Frame-to-frame stereo visual odometry for experiences recorded without odometry.

Per frame: OpenCV keypoints and descriptors (ORB or SIFT) on the left image where the cached SGBM
disparity is valid, and their stereo coordinates (u, v, d): d bilinearly sampled from the disparity
(invalid where the interpolation cell touches an invalid value), then refined to sub-pixel accuracy by
Lucas–Kanade from the left into the right image (`refine_disparity`; SGBM is biased towards integer
disparities, which biases the VO scale by a few per cent).

Per frame pair k → k+1, candidate poses come from
  1. descriptor matches with a ratio test, guided by the previous motion (constant velocity): only
     targets near each keypoint's predicted position compete (`guided_candidates`);
  2. unguided descriptor matches with a ratio test, when no guided pose is plausible;
  3. Lucas–Kanade tracks of the keypoints (`track_klt`, started at the predicted positions, on
     illumination-normalised images), when the matches leave few inliers, as at night, where noise
     ruins descriptors and the headlight cone moves with the camera. Without a previous motion (the
     first pair, or after a run of fallbacks) they start from no motion and from a few forward
     motions of the vehicle (`VOParams.start_forward`, `forward_motion`).
Descriptor matches are refined to sub-pixel positions by Lucas–Kanade (`refine_matches`). Each set
goes to `ransac_pose` (RANSAC on minimal sets in stereo-image or metric space, weighted SVD refit on the
inliers, weights ∝ disparity² since depth error grows with depth²), followed by a few Gauss–Newton
steps on the Huber-weighted symmetric stereo reprojection error (`refine_pose`). The pose with most
inliers among the plausible ones (close to the previous motion: vehicles move smoothly) is kept; when
there is none, the previous motion is repeated (constant velocity) and the frame is flagged.
Finally the pose is refined by direct photometric alignment of all textured pixels with a depth
(`odometry.direct`), which cuts the night-time rotation error several-fold: sparse points there are
few, noisy and all close to the car.

Ground truth is never read here. Results are cached on disk, keyed by the image contents, the
calibration and every parameter, so a re-run only reads the images to hash them. A cached result is
read in full (its members' CRC-32 checksums are checked as they are read) and checked for shape and
finiteness; one that is truncated or corrupt is reported on stderr, removed and recomputed.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import pathlib
from typing import Any, NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from selfsup_jax.data.disparity import CacheEntryError, DisparityCache, discard_entry, read_entry, store_entry
from selfsup_jax.data.experience import Experience
from selfsup_jax.features.sampling import bilinear_sample_finite
from selfsup_jax.geometry import se3
from selfsup_jax.geometry.ransac import ransac_pose
from selfsup_jax.geometry.stereo import StereoCamera, points_to_stereo, stereo_to_points
from selfsup_jax.odometry.direct import align_direct, fill_pixels, select_pixels
from selfsup_jax.progress import Progress

# Bump when the algorithm changes so that stale cached results are not reused.
_CACHE_VERSION = 8


@dataclasses.dataclass(frozen=True)
class VOParams:
    """Parameters of `estimate_odometry` (all part of the result cache key).

    Attributes:
      detector: 'orb' or 'sift'.
      depth_mask: detect keypoints only where the disparity is valid (others have no 3-D point).
      illumination_sigma: scale (pixels) of `normalise_illumination` applied to the images used for
        temporal tracking (0 = none).
      min_detect_size: images whose short side is smaller are upsampled for detection (pixels).
      max_features: keypoints per frame (the jitted pose step is padded to this size).
      ratio: Lowe ratio test, best ÷ second-best descriptor distance must be below it.
      threshold_space: RANSAC inlier test, 'stereo' (pixels in (u, v, d)) or 'metric' (metres).
      threshold: RANSAC inlier threshold in that space.
      num_hypotheses: RANSAC minimal sets per frame pair.
      min_inliers: a pose needs this many inliers; with none plausible → constant-velocity fallback.
      refine_iterations: Gauss–Newton steps on the stereo reprojection error (0 = none).
      huber: Huber threshold (pixels) of the refinement.
      direct: refine each frame's pose by direct photometric alignment (`odometry.direct`), started
        from the chosen sparse pose (or the constant-velocity guess); kept when it lowers the
        photometric cost and stays plausible.
      min_depth, max_depth: valid depth range of keypoints (metres).
      guided_radius: from the second frame pair on, match only within this many pixels of where the
        previous motion predicts each keypoint (0 = always unguided); a failed guided pose is retried
        unguided.
      klt_below: when descriptor matching yields fewer inliers than this, keypoints are also tracked
        with Lucas–Kanade (`track_klt`) (0 = never).
      klt_window, klt_levels: window side (pixels) and pyramid levels of that tracking.
      klt_rounds: tracking passes, each started from the motion of the previous one.
      klt_first: when the previous frame pair's pose came from tracks, track first, and match
        descriptors only when the tracks leave fewer than `klt_below` inliers. At night descriptor
        matching fails on every frame (22:00 of the default world: none of its poses comes from
        matches), and its two passes cost a sixth of the frame's time.
      start_forward: without a previous motion (the first frame pair, or after `reset_after`
        fallbacks), the tracking passes start from no motion and from each of these forward motions
        (metres per frame) too, and the candidate with most inliers wins. Forward is the vehicle's x
        axis seen from the camera (the calibration's T_sv; the optical axis when T_sv is the identity,
        i.e. not given). At night, tracks started at no motion lock onto the far, slow points and give
        a short, wrong first motion, which the plausibility check then defends (the short-route night
        drive lost its first 19 frames so); () starts from no motion only.
      max_rotation_change_deg, max_translation_change: a pose is implausible when it differs from
        the previous frame's motion by more than this rotation (degrees) or translation (metres);
        vehicles change their motion smoothly. 0 disables the check.
      reset_after: after this many consecutive fallbacks the previous motion is no longer used as a
        prediction or plausibility reference.
      subpixel: refine matched target positions (`refine_matches`) and keypoint disparities
        (`refine_disparity`) by Lucas–Kanade tracking.
      subpixel_window: its window side (pixels).
      seed: RANSAC PRNG seed (frame k uses fold_in(seed, k)).
    """

    detector: str = "orb"
    depth_mask: bool = True
    illumination_sigma: float = 5.0
    min_detect_size: int = 100
    max_features: int = 1000
    ratio: float = 0.8
    threshold_space: str = "stereo"
    threshold: float = 2.0
    num_hypotheses: int = 256
    min_inliers: int = 12
    refine_iterations: int = 5
    huber: float = 1.0
    direct: bool = True
    min_depth: float = 0.1
    max_depth: float = 400.0
    guided_radius: float = 20.0
    klt_below: int = 40
    klt_window: int = 7
    klt_levels: int = 1
    klt_rounds: int = 2
    klt_first: bool = True
    start_forward: tuple[float, ...] = (0.5, 1.0, 2.0)
    max_rotation_change_deg: float = 3.0
    max_translation_change: float = 0.5
    reset_after: int = 3
    subpixel: bool = True
    subpixel_window: int = 11
    seed: int = 0

    def __post_init__(self):
        if self.detector not in ("orb", "sift"):
            raise ValueError(f"detector must be 'orb' or 'sift', got {self.detector!r}")
        if self.threshold_space not in ("stereo", "metric"):
            raise ValueError(f"threshold_space must be 'stereo' or 'metric', got {self.threshold_space!r}")
        if not 0 < self.ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {self.ratio}")
        if self.max_features < 3 or self.min_inliers < 3:
            raise ValueError("max_features and min_inliers must be at least 3")


def _make_detector(params: VOParams, image_shape: tuple[int, int]):
    """OpenCV feature detector; ORB's patch adapts to the (H, W) image size."""
    if params.detector == "sift":
        return cv2.SIFT_create(nfeatures=params.max_features)
    # ORB's default 31-pixel patch (and equal border) suits VGA images; on small images (the synthetic
    # default is 128 rows) it leaves little room, so the patch shrinks with the image, down to 15 px.
    patch = int(np.clip(min(image_shape) // 8, 15, 31))
    return cv2.ORB_create(nfeatures=params.max_features, scaleFactor=1.2, nlevels=4, edgeThreshold=patch,
                          patchSize=patch, fastThreshold=10)


def normalise_illumination(grey: np.ndarray, sigma: float) -> np.ndarray:
    """(H, W) uint8 image divided by its Gaussian-weighted neighbourhood mean (scale `sigma` pixels).

    Temporal tracking assumes a point keeps its brightness, which fails under light that moves with
    the vehicle: headlights brighten the road ahead as it approaches and their cone edge stays fixed
    in the image. Dividing by the local mean removes such smooth illumination and keeps texture.
    """
    grey = grey.astype(np.float32)
    local = cv2.GaussianBlur(grey, (0, 0), sigma)
    return np.clip(64.0 * grey / (local + 2.0), 0, 255).astype(np.uint8)


def detect(grey: np.ndarray, params: VOParams, mask: np.ndarray | None = None
           ) -> tuple[np.ndarray, np.ndarray | None]:
    """Keypoints and descriptors of an (H, W) uint8 grey image.

    Images smaller than `params.min_detect_size` on their short side are upsampled by an integer
    factor first, so that detectors find enough structure in the tiny synthetic worlds.

    Args:
      grey: (H, W) uint8.
      params: VO parameters.
      mask: optional (H, W) bool, where keypoints may lie (e.g. where disparity is valid).
    Returns:
      uv: (K, 2) float32 (u, v) pixels of the original image, K ≤ params.max_features.
      descriptors: (K, D) uint8 (ORB) or float32 (SIFT), None when K = 0.
    """
    scale = max(1, -(-params.min_detect_size // min(grey.shape)))
    if scale > 1:
        grey = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)
    if mask is not None:
        mask = cv2.resize(np.asarray(mask, np.uint8) * 255, grey.shape[::-1], interpolation=cv2.INTER_NEAREST)
    detector = _make_detector(params, grey.shape)
    keypoints, descriptors = detector.detectAndCompute(grey, mask)
    if not keypoints or descriptors is None:
        return np.zeros((0, 2), np.float32), None
    keypoints, descriptors = keypoints[:params.max_features], descriptors[:params.max_features]
    # OpenCV keypoint coordinates put pixel centres at integers; undo the resize in that convention.
    uv = (np.array([kp.pt for kp in keypoints], np.float32).reshape(-1, 2) + 0.5) / scale - 0.5
    return uv, descriptors


def descriptor_distances(desc_src: np.ndarray, desc_trg: np.ndarray) -> np.ndarray:
    """(Ns, Nt) float32 distances: Hamming for binary (uint8) descriptors, Euclidean for float ones."""
    if desc_src.dtype == np.uint8:
        return np.bitwise_count(desc_src[:, None, :] ^ desc_trg[None, :, :]).sum(-1, dtype=np.int32
                                                                                 ).astype(np.float32)
    a, b = desc_src.astype(np.float32), desc_trg.astype(np.float32)
    squared = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.sqrt(np.maximum(squared, 0.0))


def nearest_two(desc_src: np.ndarray, desc_trg: np.ndarray, allowed: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Each source descriptor's two smallest distances to the (allowed) targets, and its nearest one.

    OpenCV's k-nearest-neighbour search (`cv2.batchDistance`, vectorised popcounts for Hamming), which
    skips disallowed pairs and never forms the (Ns, Nt) matrix of `descriptor_distances`.

    Args:
      desc_src, desc_trg: (Ns, D), (Nt, D) descriptors, uint8 binary (Hamming) or float (Euclidean).
      allowed: optional (Ns, Nt) bool, the candidate targets of each source.
    Returns:
      (Ns, 2) float32 smallest and second-smallest distance (inf where a source has fewer candidates)
      and (Ns,) int64 index of the nearest target (−1 without any).
    """
    binary = desc_src.dtype == np.uint8
    norm, dtype = (cv2.NORM_HAMMING, cv2.CV_32S) if binary else (cv2.NORM_L2, cv2.CV_32F)
    a, b = ((x if binary else x.astype(np.float32)) for x in (desc_src, desc_trg))
    mask = None if allowed is None else np.ascontiguousarray(allowed, np.uint8)
    dist, index = cv2.batchDistance(np.ascontiguousarray(a), np.ascontiguousarray(b), dtype, normType=norm,
                                    K=min(2, len(b)), mask=mask)
    two = np.full((len(a), 2), np.inf, np.float32)
    found = index >= 0  # OpenCV marks missing neighbours with index −1 (and its type's largest value)
    two[:, :dist.shape[1]] = np.where(found, dist, np.inf)
    return two, np.where(found[:, 0], index[:, 0], -1).astype(np.int64)


def match_ratio(desc_src: np.ndarray | None, desc_trg: np.ndarray | None, ratio: float,
                allowed: np.ndarray | None = None) -> np.ndarray:
    """Nearest-neighbour matches passing the ratio test, optionally among allowed pairs only.

    Args:
      desc_src, desc_trg: (Ns, D), (Nt, D) descriptors (uint8 binary or float), or None.
      ratio: best distance must be below ratio × second best (a lone allowed candidate passes).
      allowed: optional (Ns, Nt) bool, the candidate targets of each source (guided matching).
    Returns:
      (M, 2) int64 (source index, target index), sorted by source; a target claimed twice keeps only
      its better match.
    """
    if desc_src is None or desc_trg is None or len(desc_src) == 0 or len(desc_trg) == 0:
        return np.zeros((0, 2), np.int64)
    two, best = nearest_two(desc_src, desc_trg, allowed)
    keep = np.isfinite(two[:, 0]) & (two[:, 0] < ratio * two[:, 1])
    src = np.flatnonzero(keep)
    trg, d = best[src], two[src, 0]
    # One match per target: the smallest distance wins (stable order for ties).
    order = np.lexsort((src, d))
    _, first = np.unique(trg[order], return_index=True)
    chosen = np.sort(order[first])
    return np.stack([src[chosen], trg[chosen]], axis=1).astype(np.int64)


def refine_matches(grey_src: np.ndarray, grey_trg: np.ndarray, uv_src: np.ndarray, uv_trg: np.ndarray,
                   window: int) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel target positions of matches by pyramidal Lucas–Kanade from the source keypoints.

    Descriptor matches locate the target only to the keypoint grid of its pyramid level; tracking the
    source patch into the target image, started at the matched keypoint, makes the pair consistent to
    a fraction of a pixel.

    Args:
      grey_src, grey_trg: (H, W) uint8 images.
      uv_src, uv_trg: (M, 2) float32 matched keypoints, (u, v) pixels.
      window: Lucas–Kanade window side in pixels.
    Returns:
      (M, 2) float32 refined target positions and (M,) bool, tracked and within 2 px of the match.
    """
    refined, status, _ = cv2.calcOpticalFlowPyrLK(
        grey_src, grey_trg, uv_src.reshape(-1, 1, 2).astype(np.float32),
        uv_trg.reshape(-1, 1, 2).astype(np.float32).copy(), winSize=(window, window), maxLevel=1,
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
    refined = refined.reshape(-1, 2)
    ok = (status.reshape(-1) == 1) & np.all(np.isfinite(refined), axis=1)
    ok &= np.linalg.norm(refined - uv_trg, axis=1) <= 2.0
    return np.where(ok[:, None], refined, uv_trg).astype(np.float32), ok


def refine_disparity(grey_left: np.ndarray, grey_right: np.ndarray, uvd: np.ndarray, valid: np.ndarray,
                     window: int) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel disparity at keypoints by Lucas–Kanade from the left into the right image.

    SGBM disparities are biased towards integers (sub-pixel "pixel locking") and, with its paths
    running only from the top, towards the disparity of the rows above on slanted ground; both bias the
    depth and hence the VO scale. Tracking each keypoint's patch into the right image, started at the
    SGBM match, removes both. A keypoint keeps its SGBM disparity when tracking fails, leaves the row
    (rectified images: |Δv| > 0.5 px) or moves the disparity by more than 1 px.

    Args:
      grey_left, grey_right: (H, W) uint8 rectified images.
      uvd: (M, 3) float32 (u, v, d) with d from SGBM.
      valid: (M,) bool, rows whose d is usable.
      window: Lucas–Kanade window side in pixels.
    Returns:
      (M, 3) float32 with refined d and (M,) bool validity (unchanged).
    """
    rows = np.flatnonzero(valid)
    if rows.size == 0:
        return uvd, valid
    start = uvd[rows, :2].reshape(-1, 1, 2).astype(np.float32)
    guess = start.copy()
    guess[:, 0, 0] -= uvd[rows, 2]
    tracked, status, _ = cv2.calcOpticalFlowPyrLK(
        grey_left, grey_right, start, guess, winSize=(window, window), maxLevel=0,
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
    tracked = tracked.reshape(-1, 2)
    d = uvd[rows, 0] - tracked[:, 0]
    ok = (status.reshape(-1) == 1) & np.isfinite(d) & (np.abs(tracked[:, 1] - uvd[rows, 1]) <= 0.5)
    ok &= (np.abs(d - uvd[rows, 2]) <= 1.0) & (d > 0)
    out = uvd.copy()
    out[rows[ok], 2] = d[ok]
    return out, valid


def track_klt(grey_src: np.ndarray, grey_trg: np.ndarray, uv_src: np.ndarray, window: int, levels: int,
              uv_init: np.ndarray | None = None, max_error: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Tracks keypoints into the next image with pyramidal Lucas–Kanade and a forward–backward check.

    Descriptors of noisy, dark images (night, headlights only) rarely pass the ratio test, while
    intensity tracking over a window still locks on, provided it starts close enough: the lit road
    right in front of the camera moves and stretches most, so tracks start at positions predicted
    from a motion estimate (`uv_init`) when there is one.

    Args:
      grey_src, grey_trg: (H, W) uint8 images.
      uv_src: (M, 2) float32 keypoints of the source image.
      window, levels: Lucas–Kanade window side (pixels) and pyramid levels.
      uv_init: optional (M, 2) float32 starting positions in the target image (default uv_src).
      max_error: largest forward–backward distance (pixels) of a kept track.
    Returns:
      (M, 2) float32 target positions and (M,) bool, tracked both ways within max_error.
    """
    if len(uv_src) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    start = uv_src.reshape(-1, 1, 2).astype(np.float32)
    init = start.copy() if uv_init is None else uv_init.reshape(-1, 1, 2).astype(np.float32).copy()
    size, flag = (window, window), cv2.OPTFLOW_USE_INITIAL_FLOW
    forward, ok_f, _ = cv2.calcOpticalFlowPyrLK(grey_src, grey_trg, start, init, winSize=size, maxLevel=levels,
                                                flags=flag)
    backward, ok_b, _ = cv2.calcOpticalFlowPyrLK(grey_trg, grey_src, forward, start.copy(), winSize=size,
                                                 maxLevel=levels, flags=flag)
    forward, backward = forward.reshape(-1, 2), backward.reshape(-1, 2)
    ok = (ok_f.reshape(-1) == 1) & (ok_b.reshape(-1) == 1) & np.all(np.isfinite(forward), axis=1)
    ok &= np.linalg.norm(backward - uv_src, axis=1) <= max_error
    return np.where(ok[:, None], forward, uv_src).astype(np.float32), ok


@jax.jit
def _sample_uvd(disparity: jax.Array, uv: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(H, W) disparity with NaN invalid, (K, 2) uv -> (K, 3) (u, v, d) and (K,) validity."""
    d, valid = bilinear_sample_finite(disparity, uv)
    return jnp.concatenate([uv, d[:, None]], axis=-1), valid & (d > 0)


def _reprojection_residuals(T_ts, uvd_src, uvd_trg, p_src, p_trg, camera, with_jacobian: bool = False):
    """(2N, 3) symmetric stereo reprojection residuals, (2N,) in-front mask and, optionally, their
    (2N, 3, 6) Jacobian with respect to a left perturbation of the pose, T ← exp(ξ) T.

    Forward rows project q = T p_src, with dq = ρ + φ × q, so dr/dξ = P'(q) [I | −q^]; backward rows
    project s = T⁻¹ p_trg, which moves by −C^T (ρ + φ × p_trg), so dr/dξ = P'(s) C^T [−I | p_trg^]
    (P' the derivative of the stereo projection). Points behind the camera get residual rows of a
    dummy point and a zero Jacobian (callers mask them).
    """
    p_t = se3.transform_points(T_ts, p_src)
    p_s = se3.transform_points(se3.inverse(T_ts), p_trg)
    front = jnp.concatenate([p_t[:, 2] > 1e-3, p_s[:, 2] > 1e-3])
    p = jnp.concatenate([p_t, p_s])
    p = jnp.where(front[:, None], p, jnp.ones_like(p))
    residuals = points_to_stereo(p, camera) - jnp.concatenate([uvd_trg, uvd_src])
    if not with_jacobian:
        return residuals, front
    n = p_src.shape[0]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=p.dtype), (n, 3, 3))
    dq = jnp.concatenate([eye, -se3.hat(p_t)], axis=-1)  # (N, 3, 6)
    ds = jnp.swapaxes(se3.rotate_points(T_ts[:3, :3].T, jnp.swapaxes(
        jnp.concatenate([-eye, se3.hat(p_trg)], axis=-1), 1, 2)), 1, 2)
    D = jnp.concatenate([dq, ds])  # (2N, 3, 6) d point / d ξ
    # Through the projection (u, v, d) = (fu x / z + cu, fv y / z + cv, fu b / z), written out (a
    # batched (2N, 3, 3) × (3, 6) product is a slow library call on CPUs).
    fu, fv, b = camera.fu, camera.fv, camera.baseline
    inv_z = (1.0 / p[:, 2])[:, None]
    J = jnp.stack([fu * inv_z * (D[:, 0] - p[:, 0:1] * inv_z * D[:, 2]),
                   fv * inv_z * (D[:, 1] - p[:, 1:2] * inv_z * D[:, 2]),
                   -fu * b * inv_z * inv_z * D[:, 2]], axis=1)
    return residuals, front, jnp.where(front[:, None, None], J, 0.0)


def _huber_weights(residuals: jax.Array, delta: float) -> jax.Array:
    norm = jnp.linalg.norm(residuals, axis=-1)
    return jnp.where(norm <= delta, 1.0, delta / jnp.maximum(norm, 1e-12))


def _robust_cost(residuals, mask, delta):
    norm = jnp.linalg.norm(residuals, axis=-1)
    cost = jnp.where(norm <= delta, 0.5 * norm ** 2, delta * (norm - 0.5 * delta))
    return jnp.sum(jnp.where(mask, cost, 0.0))


def refine_pose(T_ts: jax.Array, uvd_src: jax.Array, uvd_trg: jax.Array, inliers: jax.Array,
                camera: StereoCamera, iterations: int, huber: float) -> jax.Array:
    """Gauss–Newton on the Huber-weighted symmetric stereo reprojection error of the inliers.

    Args:
      T_ts: (4, 4) initial source → target pose.
      uvd_src, uvd_trg: (N, 3) measured stereo coordinates of matched keypoints.
      inliers: (N,) bool, correspondences to use (their disparities must be valid).
      camera: stereo intrinsics.
      iterations: Gauss–Newton steps (static).
      huber: Huber threshold in pixels.
    Returns:
      (4, 4) refined T_ts; the initial pose when the refinement does not lower the robust cost.
    """
    p_src, _ = stereo_to_points(uvd_src, camera)
    p_trg, _ = stereo_to_points(uvd_trg, camera)
    mask2 = jnp.concatenate([inliers, inliers])

    def cost_of(T):
        r, front = _reprojection_residuals(T, uvd_src, uvd_trg, p_src, p_trg, camera)
        return _robust_cost(r, mask2 & front, huber)

    def step(_, T):
        r, front, J = _reprojection_residuals(T, uvd_src, uvd_trg, p_src, p_trg, camera, with_jacobian=True)
        w = jnp.where(mask2 & front, _huber_weights(r, huber), 0.0)
        A = jnp.einsum("n,nij,nik->jk", w, J, J) + 1e-6 * jnp.eye(6, dtype=T.dtype)
        b = -jnp.einsum("n,nij,ni->j", w, J, r)
        return se3.exp(jnp.linalg.solve(A, b)) @ T

    T_refined = jax.lax.fori_loop(0, iterations, step, T_ts)
    better = jnp.all(jnp.isfinite(T_refined)) & (cost_of(T_refined) < cost_of(T_ts))
    return jnp.where(better, T_refined, T_ts)


@functools.partial(jax.jit, static_argnames=("params",))
def _frame_pose(uvd_src, uvd_trg, valid, key, camera, params: VOParams):
    """Pose of one matched frame pair; inputs padded to params.max_features rows."""
    p_src, valid_src = stereo_to_points(uvd_src, camera, params.min_depth, params.max_depth)
    p_trg, valid_trg = stereo_to_points(uvd_trg, camera, params.min_depth, params.max_depth)
    valid = valid & valid_src & valid_trg
    # Depth error grows with depth squared (σ_z ≈ z² σ_d / (fu b)), so the metric refit weighs each
    # correspondence by its smaller disparity squared; otherwise far points dominate it.
    weights = jnp.square(jnp.minimum(uvd_src[:, 2], uvd_trg[:, 2]))
    estimate = ransac_pose(p_src, p_trg, weights, valid, key,
                           num_hypotheses=params.num_hypotheses, chunk_size=64,
                           threshold=params.threshold, threshold_space=params.threshold_space,
                           calib=camera, min_inliers=params.min_inliers, refit=True)
    T_ts = estimate.T_ts
    if params.refine_iterations:
        T_ts = refine_pose(T_ts, uvd_src, uvd_trg, estimate.inliers, camera, params.refine_iterations,
                           params.huber)
    return T_ts, estimate.num_inliers, estimate.success, jnp.sum(valid)


@dataclasses.dataclass
class _Frame:
    """One frame's images and keypoints; uvd/valid are (max_features, ·) padded stereo coordinates.

    grey, grey_right: (H, W) uint8 rectified images; track: the left image used for temporal tracking
    (illumination-normalised when configured).
    """

    grey: np.ndarray
    grey_right: np.ndarray
    track: np.ndarray
    track_right: np.ndarray
    disparity: jax.Array
    uv: np.ndarray
    descriptors: np.ndarray | None
    uvd: np.ndarray | None
    valid: np.ndarray | None


def predict_positions(uvd_src: np.ndarray, valid_src: np.ndarray, T_pred: np.ndarray,
                      camera: StereoCamera) -> tuple[np.ndarray, np.ndarray]:
    """Where source keypoints should appear in the next image if the camera moves by T_pred.

    Args:
      uvd_src: (N, 3) source stereo coordinates; valid_src: (N,) bool.
      T_pred: (4, 4) predicted T_{k+1,k}.
      camera: stereo intrinsics.
    Returns:
      (N, 2) float32 predicted (u, v) and (N,) bool (valid depth, in front of the camera).
    """
    # NumPy, not `stereo_to_points`: the keypoint count changes every frame, and a jitted function
    # would compile anew for each count.
    fu, fv, cu, cv, b = (float(x) for x in (camera.fu, camera.fv, camera.cu, camera.cv, camera.baseline))
    uvd = np.asarray(uvd_src, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        z = fu * b / uvd[:, 2]
        ok = np.isfinite(z) & (uvd[:, 2] > 0) & (z >= 0.1) & (z <= 400.0)
    z = np.where(ok, z, 1.0)
    points = np.stack([(uvd[:, 0] - cu) * z / fu, (uvd[:, 1] - cv) * z / fv, z], axis=1)
    points = points @ T_pred[:3, :3].T + T_pred[:3, 3]
    ok = ok & valid_src & (points[:, 2] > 1e-3)
    z = np.where(ok, points[:, 2], 1.0)
    predicted = np.stack([fu * points[:, 0] / z + cu, fv * points[:, 1] / z + cv], axis=1)
    return np.where(ok[:, None], predicted, uvd_src[:, :2]).astype(np.float32), ok


def guided_candidates(uvd_src: np.ndarray, valid_src: np.ndarray, uv_trg: np.ndarray, T_pred: np.ndarray,
                      camera: StereoCamera, radius: float) -> np.ndarray:
    """Which target keypoints may match each source keypoint, given a predicted motion.

    The candidates of a source keypoint are the targets within `radius` pixels of its predicted
    position (`predict_positions`); sources without depth get none (the pose could not use them).

    Args:
      uvd_src: (Ns, 3) source stereo coordinates; valid_src: (Ns,) bool.
      uv_trg: (Nt, 2) target keypoints.
      T_pred: (4, 4) predicted T_{k+1,k} (e.g. the previous motion: constant velocity).
      camera: stereo intrinsics.
      radius: search radius in pixels.
    Returns:
      (Ns, Nt) bool.
    """
    predicted, ok = predict_positions(uvd_src, valid_src, T_pred, camera)
    # |p − q|² = |p|² + |q|² − 2 p·q as one matrix product, several times faster than broadcasting
    # the differences; centring the coordinates keeps the float32 rounding far below a pixel².
    centre = np.asarray([camera.cu, camera.cv], np.float32)
    p, q = predicted - centre, np.asarray(uv_trg, np.float32) - centre
    squared = (p * p).sum(1)[:, None] + (q * q).sum(1)[None, :] - 2.0 * p @ q.T
    return ok[:, None] & (squared <= np.float32(radius) ** 2)


def forward_motion(T_sv: np.ndarray, distance: float) -> np.ndarray:
    """(4, 4) T_{k+1,k} of a camera on a vehicle that drives `distance` metres straight ahead.

    Ahead is the vehicle's x axis seen from the camera (first column of T_sv's rotation); a T_sv that
    is the identity (a calibration without one) is taken as a forward-looking camera: the optical axis.
    """
    T_sv = np.asarray(T_sv, np.float64)
    heading = np.array([0.0, 0.0, 1.0]) if np.allclose(T_sv, np.eye(4)) else T_sv[:3, 0]
    T = np.eye(4)
    T[:3, 3] = -distance * heading  # the scene moves back as the camera moves on
    return T


def _cache_key(experience: Experience, params: VOParams) -> str:
    digest = hashlib.sha256()
    digest.update(json.dumps({"version": _CACHE_VERSION, "params": dataclasses.asdict(params),
                              "calibration": experience.calibration.to_dict()}, sort_keys=True).encode())
    for left, right in zip(experience.left_paths, experience.right_paths):
        digest.update(left.read_bytes())
        digest.update(right.read_bytes())
    return digest.hexdigest()[:32]


# Per-frame arrays of a cached result: name -> length relative to the frame count N.
_INFO_LENGTHS = {"num_keypoints": 0, "num_matches": -1, "num_valid": -1, "num_inliers": -1,
                 "fallback": -1, "guided": -1, "klt": -1, "direct": -1}


def _check_cached(vo: np.ndarray, info: dict[str, np.ndarray], num_frames: int) -> str | None:
    """Why a cached result cannot be the VO of `num_frames` frames (None when it can)."""
    if vo.dtype.kind != "f" or vo.shape != (num_frames - 1, 4, 4) or not np.all(np.isfinite(vo)):
        return f"'vo' is {vo.dtype} {vo.shape}, expected finite ({num_frames - 1}, 4, 4)"
    if not np.allclose(vo[:, 3], [0.0, 0.0, 0.0, 1.0]):
        return "'vo' has a last row other than [0, 0, 0, 1]"
    for name, offset in _INFO_LENGTHS.items():
        if name not in info:
            return f"member '{name}' is missing"
        if info[name].shape != (num_frames + offset,):
            return f"member '{name}' has shape {info[name].shape}, expected ({num_frames + offset},)"
    return None


def _load_cached(path: pathlib.Path, num_frames: int) -> tuple[np.ndarray, dict[str, Any]] | None:
    """A cached result, or None when there is none or it was corrupt (reported and removed)."""
    if not path.is_file():
        return None
    try:
        info = read_entry(path)
    except CacheEntryError as e:
        discard_entry(path, str(e), "VO cache entry")
        return None
    vo = info.pop("vo", None)
    problem = "member 'vo' is missing" if vo is None else _check_cached(vo, info, num_frames)
    if problem is not None:
        discard_entry(path, problem, "VO cache entry")
        return None
    info["cached"] = True
    return vo, info


def _save_cached(path: pathlib.Path, vo: np.ndarray, info: dict[str, Any]) -> None:
    store_entry(path, "VO result", vo=vo, **{k: v for k, v in info.items() if isinstance(v, np.ndarray)})


def _result_path(experience: Experience, cache: DisparityCache, params: VOParams,
                 result_dir: str | pathlib.Path | None) -> pathlib.Path | None:
    """Where the VO of `experience` under `params` is cached (default `<cache directory>/vo`), None for nowhere."""
    if result_dir is None and getattr(cache, "directory", None) is not None:
        result_dir = pathlib.Path(cache.directory) / "vo"
    if result_dir is None:
        return None
    return pathlib.Path(result_dir) / f"{_cache_key(experience, params)}.npz"


class _PairPose(NamedTuple):
    """A pose of frame pair k → k+1 and its support.

    kind: how the correspondences were found, 'guided', 'unguided' (descriptor matches) or 'klt'
    (Lucas–Kanade tracks); 'fallback' for the constant-velocity guess.
    T_ts: (4, 4) float64 T_{k+1,k}.
    num_valid: correspondences with a valid depth in both frames; num_matches: matches whose sub-pixel
    refinement held, or tracks that passed the forward–backward check (both 0 for the fallback).
    """

    kind: str
    T_ts: np.ndarray
    num_inliers: int
    success: bool
    num_valid: int
    num_matches: int


class _Poser:
    """The frame and frame-pair steps of one experience's VO, sharing its camera and parameters.

    Every pose of frame pair k → k+1 uses the RANSAC key fold_in(seed, k), so a candidate's pose does
    not depend on which candidates were tried before it.
    """

    def __init__(self, experience: Experience, cache: DisparityCache, params: VOParams):
        self.experience, self.cache, self.params = experience, cache, params
        self.camera = StereoCamera.from_calibration(experience.calibration)
        self.base_key = jax.random.key(params.seed)
        self.width = params.max_features
        self.T_sv = np.asarray(experience.calibration.T_sv, np.float64)

    def forward(self, distance: float) -> np.ndarray:
        """`forward_motion` of this experience's camera."""
        return forward_motion(self.T_sv, distance)

    def stereo_coordinates(self, frame: _Frame, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(width, 3) padded (u, v, d) of keypoints at (K, 2) uv and their (width,) validity."""
        params, width = self.params, self.width
        padded = np.zeros((width, 2), np.float32)
        padded[:len(uv)] = uv
        uvd, ok = _sample_uvd(frame.disparity, jnp.asarray(padded))
        uvd, ok = np.array(uvd), np.asarray(ok) & (np.arange(width) < len(uv))
        if params.subpixel:
            uvd, ok = refine_disparity(frame.grey, frame.grey_right, uvd, ok, params.subpixel_window)
        return uvd, ok

    def load(self, k: int) -> _Frame:
        """Frame k: images, disparity, keypoints and their stereo coordinates."""
        params = self.params
        left, right = self.experience.stereo(k)
        disparity = self.cache.get(left, right, calibration=self.experience.calibration)
        grey, grey_right = (cv2.cvtColor(np.ascontiguousarray(x), cv2.COLOR_RGB2GRAY) for x in (left, right))
        uv, desc = detect(grey, params, np.isfinite(disparity) if params.depth_mask else None)
        track, track_right = ((normalise_illumination(x, params.illumination_sigma) if params.illumination_sigma > 0
                               else x) for x in (grey, grey_right))
        frame = _Frame(grey, grey_right, track, track_right, jnp.asarray(disparity), uv, desc, None, None)
        frame.uvd, frame.valid = self.stereo_coordinates(frame, uv)
        return frame

    def plausible(self, T_ts: np.ndarray, prior: np.ndarray | None) -> bool:
        """Vehicle-like motion: close to the previous motion (constant velocity) when there is one."""
        params = self.params
        if prior is None or params.max_rotation_change_deg <= 0:
            return True
        change = T_ts @ np.linalg.inv(prior)
        angle = np.degrees(np.arccos(np.clip((np.trace(change[:3, :3]) - 1) / 2, -1, 1)))
        return bool(angle <= params.max_rotation_change_deg
                    and np.linalg.norm(T_ts[:3, 3] - prior[:3, 3]) <= params.max_translation_change)

    def acceptable(self, candidate: _PairPose, prior: np.ndarray | None) -> bool:
        """RANSAC succeeded and the pose is plausible."""
        return candidate.success and self.plausible(candidate.T_ts, prior)

    def pose(self, src: _Frame, trg: _Frame, k: int, kind: str, allowed: np.ndarray | None = None,
             T_pred: np.ndarray | None = None) -> _PairPose:
        """Pose of frame pair k (src → trg) from descriptor matches, among the (Ns, Nt) `allowed` pairs
        when given, or for kind 'klt' from Lucas–Kanade tracks started where the (4, 4) T_pred puts
        the keypoints."""
        params, width, camera = self.params, self.width, self.camera
        if kind == "klt":
            rows = np.flatnonzero(src.valid[:len(src.uv)])[:width]
            init = None if T_pred is None else predict_positions(src.uvd[rows], src.valid[rows], T_pred, camera)[0]
            uv_trg, tracked = track_klt(src.track, trg.track, src.uv[rows], params.klt_window, params.klt_levels,
                                        init)
            matches = np.stack([rows, np.zeros_like(rows)], 1)
        else:
            matches = match_ratio(src.descriptors, trg.descriptors, params.ratio, allowed)[:width]
            uv_trg = trg.uv[matches[:, 1]]
            tracked = np.ones(len(matches), bool)
            if params.subpixel and len(matches):
                uv_trg, tracked = refine_matches(src.track, trg.track, src.uv[matches[:, 0]], uv_trg,
                                                 params.subpixel_window)
        uvd_src = np.zeros((width, 3), np.float32)
        valid = np.zeros(width, bool)
        uvd_src[:len(matches)] = src.uvd[matches[:, 0]]
        valid[:len(matches)] = src.valid[matches[:, 0]] & tracked
        uvd_trg, valid_trg = self.stereo_coordinates(trg, uv_trg)
        T_ts, inliers, success, usable = _frame_pose(jnp.asarray(uvd_src), jnp.asarray(uvd_trg),
                                                     jnp.asarray(valid & valid_trg),
                                                     jax.random.fold_in(self.base_key, k), camera, params)
        return _PairPose(kind, np.asarray(T_ts, np.float64), int(inliers), bool(success), int(usable),
                         int(tracked.sum()))

    def refine_direct(self, T_ts: np.ndarray, previous: _Frame, current: _Frame,
                      prior: np.ndarray | None) -> np.ndarray | None:
        """Direct photometric refinement of the (4, 4) T_ts (previous → current); None when it is not kept."""
        params, camera = self.params, self.camera
        disparity = np.asarray(previous.disparity)
        uvd = select_pixels(previous.track, disparity, camera)
        if params.subpixel:
            uvd, _ = refine_disparity(previous.grey, previous.grey_right, uvd, np.ones(len(uvd), bool),
                                      params.subpixel_window)
        # Where dense stereo covers little of the image (night), textured pixels without a disparity get
        # their own, so that the aligned pixels are not all in one patch (`DirectParams.fill_pixels`).
        uvd = np.concatenate([uvd, fill_pixels(previous.grey, previous.grey_right, disparity, camera)])
        result = align_direct(T_ts, (previous.track, previous.track_right), (current.track, current.track_right),
                              uvd, camera)
        if not (result.improved and self.plausible(result.T_ts, prior)):
            return None
        return result.T_ts


def _candidate_poses(poser: _Poser, previous: _Frame, current: _Frame, k: int,
                     prior: np.ndarray | None, last_kind: str | None = None) -> list[_PairPose]:
    """The candidate poses of frame pair k (previous → current), in the order they are tried.

    Guided descriptor matches (prediction = `prior`, the previous motion, which after a fallback
    repeats the last estimate), unguided matches when no guided pose is acceptable, then Lucas–Kanade
    tracks when the matches leave few inliers, each round started from the pose of the one before.
    With `VOParams.klt_first` and a previous pose from tracks (`last_kind` 'klt'), the tracks come
    first and the matches only when the tracks leave few inliers.
    """
    params = poser.params
    use_klt = params.klt_below > 0

    def tracks() -> list[_PairPose]:
        tracked_poses = []
        starts = [prior] if prior is not None else [None] + [poser.forward(s) for s in params.start_forward]
        for T_pred in starts:
            for _ in range(params.klt_rounds):
                tracked = poser.pose(previous, current, k, "klt", T_pred=T_pred)
                if not tracked.success:
                    break
                tracked_poses.append(tracked)
                T_pred = tracked.T_ts
        return tracked_poses

    def most_inliers(poses: list[_PairPose]) -> int:
        return max((c.num_inliers for c in poses if poser.acceptable(c, prior)), default=0)

    candidates = []
    tracked_first = use_klt and params.klt_first and last_kind == "klt" and prior is not None
    if tracked_first:
        candidates = tracks()
        if most_inliers(candidates) >= params.klt_below:
            return candidates
    if params.guided_radius > 0 and prior is not None:
        allowed = guided_candidates(previous.uvd[:len(previous.uv)], previous.valid[:len(previous.uv)],
                                    current.uv, prior, poser.camera, params.guided_radius)
        candidates.append(poser.pose(previous, current, k, "guided", allowed))
    if not any(poser.acceptable(c, prior) for c in candidates if c.kind != "klt"):
        candidates.append(poser.pose(previous, current, k, "unguided"))
    if use_klt and not tracked_first and most_inliers(candidates) < params.klt_below:
        candidates += tracks()
    return candidates


def _select_pose(poser: _Poser, candidates: list[_PairPose], prior: np.ndarray | None) -> _PairPose:
    """The acceptable candidate with most inliers (the first one on ties); with none, the constant-velocity
    fallback: `prior` repeated (the identity without one), with the most inliers any candidate had."""
    usable = [c for c in candidates if poser.acceptable(c, prior)]
    if usable:
        return max(usable, key=lambda c: c.num_inliers)
    return _PairPose("fallback", prior if prior is not None else np.eye(4),
                     max(c.num_inliers for c in candidates), False, 0, 0)


def _compute_odometry(experience: Experience, cache: DisparityCache, params: VOParams,
                      progress: bool) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """`estimate_odometry` without its result cache: vo (N−1, 4, 4) and info without 'cached'."""
    poser = _Poser(experience, cache, params)
    n = len(experience)
    num_keypoints = np.zeros(n, np.int64)
    num_matches, num_valid, num_inliers = (np.zeros(n - 1, np.int64) for _ in range(3))
    fallback, guided, klt, direct = (np.zeros(n - 1, bool) for _ in range(4))
    vo = np.tile(np.eye(4), (n - 1, 1, 1))
    report = Progress(f"VO {experience.name}", total=n, unit="frames") if progress else None

    previous = poser.load(0)
    num_keypoints[0] = len(previous.uv)
    if report:
        report.update()
    for k in range(n - 1):
        current = poser.load(k + 1)
        num_keypoints[k + 1] = len(current.uv)
        prior = vo[k - 1] if k > 0 else None
        if k >= params.reset_after and fallback[k - params.reset_after:k].all():
            prior = None  # a run of rejections: the prediction itself is suspect, start afresh
        last_kind = None if k == 0 or fallback[k - 1] else ("klt" if klt[k - 1] else "matches")
        chosen = _select_pose(poser, _candidate_poses(poser, previous, current, k, prior, last_kind), prior)
        vo[k] = chosen.T_ts
        num_inliers[k], num_valid[k], num_matches[k] = chosen.num_inliers, chosen.num_valid, chosen.num_matches
        fallback[k], guided[k], klt[k] = (chosen.kind == kind for kind in ("fallback", "guided", "klt"))
        if params.direct:
            refined = poser.refine_direct(vo[k], previous, current, prior)
            direct[k] = refined is not None
            if refined is not None:
                vo[k] = refined
        previous = current
        if report:
            report.update(extra=f"inliers {num_inliers[k]}")
    if report:
        report.close(extra=f"fallbacks {int(fallback.sum())}")
    info = {"num_keypoints": num_keypoints, "num_matches": num_matches, "num_valid": num_valid,
            "num_inliers": num_inliers, "fallback": fallback, "guided": guided, "klt": klt, "direct": direct}
    return vo, info


def estimate_odometry(experience: Experience, cache: DisparityCache, *, detector: str = "orb",
                      result_dir: str | pathlib.Path | None = None, progress: bool = True,
                      **options) -> tuple[np.ndarray, dict[str, Any]]:
    """Stereo VO of a whole experience.

    Args:
      experience: rectified stereo frames (N ≥ 2); its `vo` and ground truth are not used.
      cache: disparity cache (disparities are computed once and reused).
      detector: 'orb' or 'sift'.
      result_dir: where results are cached (default: `<cache directory>/vo`); None-valued caches
        nothing when the disparity cache has no directory.
      progress: print progress lines.
      **options: any other `VOParams` field.
    Returns:
      vo: (N−1, 4, 4) float64, vo[k] = T_{k+1,k}.
      info: {'num_keypoints': (N,) int, 'num_matches', 'num_valid', 'num_inliers': (N−1,) int,
        'fallback': (N−1,) bool (constant-velocity guess used), 'guided', 'klt': (N−1,) bool (pose
        from guided matching / from Lucas–Kanade tracks), 'direct': (N−1,) bool (refined by direct
        alignment), 'cached': bool}.
    """
    params = VOParams(detector=detector, **options)
    n = len(experience)
    if n < 2:
        raise ValueError(f"experience '{experience.name}': VO needs at least 2 frames, got {n}")
    cache_path = _result_path(experience, cache, params, result_dir)
    if cache_path is not None:
        cached = _load_cached(cache_path, n)
        if cached is not None:
            return cached
    vo, info = _compute_odometry(experience, cache, params, progress)
    if cache_path is not None:
        _save_cached(cache_path, vo, info)
    info["cached"] = False
    return vo, info
