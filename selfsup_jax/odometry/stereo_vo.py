"""Frame-to-frame stereo visual odometry for experiences recorded without odometry (SPEC §5).

For each frame: OpenCV keypoints and descriptors (ORB or SIFT) on the left image, and their stereo
coordinates (u, v, d) with d bilinearly sampled from the cached SGBM disparity (invalid where the
interpolation cell touches an invalid disparity). Frames k and k+1 are matched with a ratio test on
the two nearest descriptors; the 3-D points of the matches go to `ransac_pose` (RANSAC on minimal
sets, weighted SVD refit on the inliers), and a few Gauss–Newton steps then minimise the symmetric
stereo reprojection error of the inliers (Huber-weighted, in (u, v, d) pixels), which weighs far,
depth-uncertain points less than the 3-D refit does. When too few inliers support a pose the previous
motion is repeated (constant velocity) and the frame is flagged in the returned info.

Ground truth is never read here. Results are cached on disk, keyed by the image contents, the
calibration and every parameter, so a re-run only reads the images to hash them.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import pathlib
import tempfile
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from selfsup_jax.data.disparity import DisparityCache
from selfsup_jax.data.experience import Experience
from selfsup_jax.features.sampling import bilinear_sample_finite
from selfsup_jax.geometry import se3
from selfsup_jax.geometry.ransac import ransac_pose
from selfsup_jax.geometry.stereo import StereoCamera, points_to_stereo, stereo_to_points
from selfsup_jax.progress import Progress

# Bump when the algorithm changes so that stale cached results are not reused.
_CACHE_VERSION = 1


@dataclasses.dataclass(frozen=True)
class VOParams:
    """Parameters of `estimate_odometry` (all part of the result cache key).

    Attributes:
      detector: 'orb' or 'sift'.
      max_features: keypoints per frame (the jitted pose step is padded to this size).
      ratio: Lowe ratio test, best ÷ second-best descriptor distance must be below it.
      threshold_space: RANSAC inlier test, 'stereo' (pixels in (u, v, d)) or 'metric' (metres).
      threshold: RANSAC inlier threshold in that space.
      num_hypotheses: RANSAC minimal sets per frame pair.
      min_inliers: fewer inliers than this → constant-velocity fallback.
      refine_iterations: Gauss–Newton steps on the stereo reprojection error (0 = none).
      huber: Huber threshold (pixels) of the refinement.
      min_depth, max_depth: valid depth range of keypoints (metres).
      seed: RANSAC PRNG seed (frame k uses fold_in(seed, k)).
    """

    detector: str = "orb"
    max_features: int = 1000
    ratio: float = 0.8
    threshold_space: str = "stereo"
    threshold: float = 2.0
    num_hypotheses: int = 256
    min_inliers: int = 12
    refine_iterations: int = 5
    huber: float = 1.0
    min_depth: float = 0.1
    max_depth: float = 400.0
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


def detect(image: np.ndarray, params: VOParams) -> tuple[np.ndarray, np.ndarray | None]:
    """Keypoints and descriptors of an (H, W, 3) uint8 RGB image.

    Returns:
      uv: (K, 2) float32 (u, v) pixels, K ≤ params.max_features.
      descriptors: (K, D) uint8 (ORB) or float32 (SIFT), None when K = 0.
    """
    detector = _make_detector(params, image.shape[:2])
    grey = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    keypoints, descriptors = detector.detectAndCompute(grey, None)
    if not keypoints or descriptors is None:
        return np.zeros((0, 2), np.float32), None
    keypoints, descriptors = keypoints[:params.max_features], descriptors[:params.max_features]
    # OpenCV keypoint coordinates already put pixel centres at integers.
    uv = np.array([kp.pt for kp in keypoints], np.float32).reshape(-1, 2)
    return uv, descriptors


def match_ratio(desc_src: np.ndarray | None, desc_trg: np.ndarray | None, norm: int,
                ratio: float) -> np.ndarray:
    """Nearest-neighbour matches passing the ratio test.

    Returns:
      (M, 2) int64 (source index, target index); a target used twice keeps only its better match.
    """
    if desc_src is None or desc_trg is None or len(desc_trg) < 2:
        return np.zeros((0, 2), np.int64)
    knn = cv2.BFMatcher(norm).knnMatch(desc_src, desc_trg, k=2)
    best: dict[int, tuple[float, int]] = {}
    for pair in knn:
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
            m = pair[0]
            if m.trainIdx not in best or m.distance < best[m.trainIdx][0]:
                best[m.trainIdx] = (m.distance, m.queryIdx)
    out = np.array([(q, t) for t, (_, q) in best.items()], np.int64).reshape(-1, 2)
    return out[np.argsort(out[:, 0])]


@jax.jit
def _sample_uvd(disparity: jax.Array, uv: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(H, W) disparity with NaN invalid, (K, 2) uv -> (K, 3) (u, v, d) and (K,) validity."""
    d, valid = bilinear_sample_finite(disparity, uv)
    return jnp.concatenate([uv, d[:, None]], axis=-1), valid & (d > 0)


def _reprojection_residuals(T_ts, uvd_src, uvd_trg, p_src, p_trg, camera):
    """(2N, 3) symmetric stereo reprojection residuals and (2N,) in-front mask."""
    p_t = se3.transform_points(T_ts, p_src)
    p_s = se3.transform_points(se3.inverse(T_ts), p_trg)
    front = jnp.concatenate([p_t[:, 2] > 1e-3, p_s[:, 2] > 1e-3])
    p = jnp.concatenate([p_t, p_s])
    p = jnp.where(front[:, None], p, jnp.ones_like(p))
    return points_to_stereo(p, camera) - jnp.concatenate([uvd_trg, uvd_src]), front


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

    def residual_of(xi, T0):
        return _reprojection_residuals(se3.exp(xi) @ T0, uvd_src, uvd_trg, p_src, p_trg, camera)

    def cost_of(T):
        r, front = _reprojection_residuals(T, uvd_src, uvd_trg, p_src, p_trg, camera)
        return _robust_cost(r, mask2 & front, huber)

    def step(_, T):
        xi0 = jnp.zeros(6, T.dtype)
        r, front = residual_of(xi0, T)
        J = jax.jacfwd(lambda xi: residual_of(xi, T)[0])(xi0)  # (2N, 3, 6)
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
    estimate = ransac_pose(p_src, p_trg, jnp.ones(valid.shape, p_src.dtype), valid, key,
                           num_hypotheses=params.num_hypotheses, chunk_size=64,
                           threshold=params.threshold, threshold_space=params.threshold_space,
                           calib=camera, min_inliers=params.min_inliers, refit=True)
    T_ts = estimate.T_ts
    if params.refine_iterations:
        T_ts = refine_pose(T_ts, uvd_src, uvd_trg, estimate.inliers, camera, params.refine_iterations,
                           params.huber)
    return T_ts, estimate.num_inliers, estimate.success, jnp.sum(valid)


def _cache_key(experience: Experience, params: VOParams) -> str:
    digest = hashlib.sha256()
    digest.update(json.dumps({"version": _CACHE_VERSION, "params": dataclasses.asdict(params),
                              "calibration": experience.calibration.to_dict()}, sort_keys=True).encode())
    for left, right in zip(experience.left_paths, experience.right_paths):
        digest.update(left.read_bytes())
        digest.update(right.read_bytes())
    return digest.hexdigest()[:32]


def _load_cached(path: pathlib.Path) -> tuple[np.ndarray, dict[str, Any]] | None:
    if not path.is_file():
        return None
    with np.load(path) as data:
        vo = data["vo"]
        info = {k: data[k] for k in data.files if k != "vo"}
    info["cached"] = True
    return vo, info


def _save_cached(path: pathlib.Path, vo: np.ndarray, info: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".npz")
    os.close(fd)
    try:
        np.savez(tmp, vo=vo, **{k: v for k, v in info.items() if isinstance(v, np.ndarray)})
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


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
        'fallback': (N−1,) bool (constant-velocity guess used), 'cached': bool}.
    """
    params = VOParams(detector=detector, **options)
    n = len(experience)
    if n < 2:
        raise ValueError(f"experience '{experience.name}': VO needs at least 2 frames, got {n}")
    if result_dir is None and getattr(cache, "directory", None) is not None:
        result_dir = pathlib.Path(cache.directory) / "vo"
    cache_path = None
    if result_dir is not None:
        cache_path = pathlib.Path(result_dir) / f"{_cache_key(experience, params)}.npz"
        cached = _load_cached(cache_path)
        if cached is not None:
            return cached

    camera = StereoCamera.from_calibration(experience.calibration)
    norm = cv2.NORM_L2 if params.detector == "sift" else cv2.NORM_HAMMING
    base_key = jax.random.key(params.seed)
    width = params.max_features
    num_keypoints = np.zeros(n, np.int64)
    num_matches, num_valid, num_inliers = (np.zeros(n - 1, np.int64) for _ in range(3))
    fallback = np.zeros(n - 1, bool)
    vo = np.tile(np.eye(4), (n - 1, 1, 1))
    report = Progress(f"VO {experience.name}", total=n, unit="frames") if progress else None

    def frame_features(k):
        left, right = experience.stereo(k)
        uv, desc = detect(left, params)
        padded = np.zeros((width, 2), np.float32)
        padded[:len(uv)] = uv
        disparity = cache.get(left, right, calibration=experience.calibration)
        uvd, ok = _sample_uvd(jnp.asarray(disparity), jnp.asarray(padded))
        return np.asarray(uvd)[:len(uv)], np.asarray(ok)[:len(uv)], desc

    previous = frame_features(0)
    num_keypoints[0] = len(previous[0])
    if report:
        report.update()
    for k in range(n - 1):
        current = frame_features(k + 1)
        num_keypoints[k + 1] = len(current[0])
        matches = match_ratio(previous[2], current[2], norm, params.ratio)[:width]
        uvd_src = np.zeros((width, 3), np.float32)
        uvd_trg = np.zeros((width, 3), np.float32)
        valid = np.zeros(width, bool)
        m = len(matches)
        uvd_src[:m] = previous[0][matches[:, 0]]
        uvd_trg[:m] = current[0][matches[:, 1]]
        valid[:m] = previous[1][matches[:, 0]] & current[1][matches[:, 1]]
        T_ts, inliers, success, usable = _frame_pose(jnp.asarray(uvd_src), jnp.asarray(uvd_trg),
                                                     jnp.asarray(valid), jax.random.fold_in(base_key, k),
                                                     camera, params)
        num_matches[k], num_valid[k], num_inliers[k] = m, int(usable), int(inliers)
        if bool(success):
            vo[k] = np.asarray(T_ts, np.float64)
        else:
            fallback[k] = True
            vo[k] = vo[k - 1] if k > 0 else np.eye(4)
        previous = current
        if report:
            report.update(extra=f"inliers {int(inliers)}")
    if report:
        report.close(extra=f"fallbacks {int(fallback.sum())}")
    info = {"num_keypoints": num_keypoints, "num_matches": num_matches, "num_valid": num_valid,
            "num_inliers": num_inliers, "fallback": fallback}
    if cache_path is not None:
        _save_cached(cache_path, vo, info)
    info["cached"] = False
    return vo, info
