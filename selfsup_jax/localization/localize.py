"""Metric localization of a live stereo frame against a map keyframe.

The pipeline shared by the learned features and the classical baselines:
  1. 3-D points of the keypoints of both frames from their disparity maps (`keypoint_points`:
     bilinear sample of the disparity, then the inverse stereo model g⁻¹);
  2. matches live → map (learned: mutual nearest neighbours on ZNCC; classical: OpenCV matching);
  3. RANSAC over the matched 3-D points and a weighted-SVD refit (`geometry.ransac_pose`), each
     correspondence's weight divided by the product of its two depths (`depth_weighting`).

The estimated transform is `T_map_live` (`T_ts` with source = live, target = map): it maps points in
the live camera frame into the map keyframe's camera frame, so `PoseEstimate.T_ts` is the pose of the
live camera in the map camera frame. `PoseEstimate.inliers` is indexed by live keypoint.

A pose prior (`prior`, a T_map_live guess such as an earlier localization carried along both drives'
VO, `localization.tracking`) moves the search: dense matching looks for each live keypoint around the
projection of its 3-D point through the prior instead of around its own position, classical matches
are kept only near that projection (`prior_gate`), and RANSAC's bound (`max_translation`,
`max_rotation_deg`) applies to the correction T_map_live · prior⁻¹ instead of to T_map_live itself.
Without a prior the pipeline is the keyframe-prior one; for dense matching and RANSAC the identity
prior is too (the sparse and classical matchers' gate also drops matches then).

Everything is pure and jittable; batch frames with `jax.vmap` (settings are static).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from selfsup_jax.features import descriptors as descriptors_lib
from selfsup_jax.features import matching, sampling
from selfsup_jax.geometry import (PoseEstimate, StereoCamera, inverse_depth_weights, points_to_stereo,
                                  ransac_pose, stereo_to_points, transform_points)
from selfsup_jax.extractor.inference import DenseFeatures, Features
from selfsup_jax.plain import dataclass_from_config

MATCHERS = ("dense", "sparse")


@dataclasses.dataclass(frozen=True)
class LocalizationSettings:
    """Static settings of the stereo + RANSAC pipeline (identical for every method compared).

    match_threshold: minimum ZNCC for a learned-feature match (mutual nearest neighbours).
    num_hypotheses, chunk_size, threshold, threshold_space, min_inliers, refit: `ransac_pose` options
      (threshold in pixels for 'stereo', metres for 'metric'; None = the geometry default).
    min_depth, max_depth: valid depth range of a keypoint's 3-D point, metres.
    depth_weighting: divide each correspondence's weight by z_live · z_map (metres²) before RANSAC
      and the refit. A stereo point's error grows with depth (z² along the ray for a fixed disparity
      error), and the SVD refit measures residuals in metres, so with equal weights a few far points
      dominate it: on the default world this weighting cuts SIFT's lateral RMSE from 0.12 m to 0.015 m
      and the learned features' from 0.80 m to 0.35 m (BUILD_NOTES). Like the VO's disparity²-weighted
      refit.
    depth_edge_px: a keypoint's disparity is interpolated from its four neighbouring pixels only when
      they differ by at most this many pixels; otherwise it lies on a depth edge, where interpolation
      would invent a depth between foreground and background, and has no 3-D point (0 = no check).
    matcher: how the learned features are matched (classical methods use their own matcher):
      'dense': each live keypoint's descriptor is searched over the map frame's whole descriptor map
        (`matching.dense_match`: coarse argmax on a grid of stride `dense_stride`, then a soft-argmax
        in the full-resolution window of radius `dense_radius`), as the training soft assignment
        searches the target image; the map 3-D point is read at that sub-pixel point.
      'sparse': mutual nearest neighbours between the two frames' own keypoints.
    cycle_check_px: dense matching only: the matched map point's descriptor is searched back over the
      live frame's descriptor maps, and the match is kept only when it returns within this many pixels
      of the live keypoint (a forward-backward check that drops ambiguous matches; 0 = off).
    search_radius_px: dense matching: each live keypoint is searched only within this many pixels
      (max norm) of its own position in the map frame, the window of a prior that puts the live
      camera near the map keyframe (teach & repeat follows the taught path, and the keyframe is the
      nearest one). It bounds how far a wrong match can land; it gives no pose (0 = whole image).
      With a pose prior (`prior=`), the window is centred on each point's projection through it, and
      the sparse and classical matches are gated by the same radius (`prior_gate`).
    rescore: after the refit, take the inliers of the refit pose and refit once more (`ransac_pose`),
      as the training E-step does with `train.rescore`.
    guided_sampling: share of RANSAC's minimal sets drawn with probability ∝ the correspondence
      weights (after depth weighting) instead of uniformly (`ransac_pose(guided=...)`; 0 = uniform).
    max_translation, max_rotation_deg: the teach & repeat prior as a bound on T_map_live (metres,
      degrees; `ransac_pose`): poses farther from the map keyframe are neither hypotheses nor a
      success (0 = no bound). With a pose prior they bound the correction T_map_live · prior⁻¹: its
      rotation angle exactly, and its translation, which differs from the distance between the two
      camera centres by at most the correction's angle times the prior's translation (≈ 0.08 m for
      3° and 1.5 m).
    dense_temperature: tau of the full-resolution soft-argmax window of dense matching (0 = the
      model's matching temperature). A tau much smaller than the ZNCC steps between neighbouring
      pixels makes the window an argmax, whose matches sit on whole pixels.
    match_information: dense matching: each correspondence carries the curvature of its ZNCC window
      (`matching.DenseMatch.sharpness`) as the information matrix of its map point's (u, v), scaled by
      the frame's median so that a typical match counts as one identity (`match_information`). The
      tracker's window refit then weighs each residual by it: a match along an edge or a roof line
      counts along the edge for little. RANSAC does not use it.
    """

    match_threshold: float = 0.0
    num_hypotheses: int = 512
    chunk_size: int = 64
    threshold: float | None = None
    threshold_space: str = "stereo"
    min_inliers: int = 6
    refit: bool = True
    min_depth: float = 0.1
    max_depth: float = 400.0
    depth_weighting: bool = True
    depth_edge_px: float = 0.0
    matcher: str = "sparse"
    dense_stride: int = 2
    dense_radius: int = 2
    cycle_check_px: float = 0.0
    search_radius_px: float = 0.0
    dense_temperature: float = 0.0
    match_information: bool = False
    rescore: bool = False
    guided_sampling: float = 0.0
    max_translation: float = 0.0
    max_rotation_deg: float = 0.0

    def __post_init__(self):
        for name in ("search_radius_px", "dense_temperature", "cycle_check_px", "depth_edge_px", "max_translation",
                     "max_rotation_deg"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"localization setting '{name}' must be >= 0, got {getattr(self, name)!r}")
        if self.matcher not in MATCHERS:
            raise ValueError(f"localization setting 'matcher' must be one of {MATCHERS}, got {self.matcher!r}")
        if not 0.0 <= self.guided_sampling <= 1.0:
            raise ValueError(f"localization setting 'guided_sampling' must be in [0, 1], got {self.guided_sampling!r}")
        if self.depth_edge_px < 0:
            raise ValueError(f"localization setting 'depth_edge_px' must be >= 0 (0 = off), got {self.depth_edge_px}")

    @classmethod
    def from_config(cls, config: Any) -> "LocalizationSettings":
        """From a mapping / ConfigDict with any subset of the field names (others keep defaults)."""
        return dataclass_from_config(cls, config, "localization settings")


def _camera(calibration: Any) -> StereoCamera:
    return calibration if isinstance(calibration, StereoCamera) else StereoCamera.from_calibration(calibration)


def keypoint_points(
    keypoints: jax.Array,
    disparity: jax.Array,
    calibration: Any,
    settings: LocalizationSettings = LocalizationSettings(),
) -> tuple[jax.Array, jax.Array]:
    """Camera-frame 3-D points of keypoints from a disparity map.

    Args:
      keypoints: (N, 2) float, (u, v) pixels.
      disparity: (H, W) float32 pixels; NaN, inf or ≤ 0 where unknown.
      calibration: `StereoCalibration` or `StereoCamera`.
      settings: depth range.
    Returns:
      points: (N, 3) float32 metres (zero where invalid); valid: (N,) bool — the interpolation cell
      has four known disparities and the depth lies in [min_depth, max_depth].
    """
    disparity = jnp.asarray(disparity, jnp.float32)
    # A zero or negative disparity means "unknown"; interpolating it with its neighbours would
    # invent a depth, so it is treated like NaN.
    disparity = jnp.where(disparity > 0, disparity, jnp.nan)
    uv = keypoints.astype(jnp.float32)
    d, known = sampling.bilinear_sample_finite(disparity, uv)
    if settings.depth_edge_px > 0:
        known = known & (sampling.cell_spread(jnp.nan_to_num(disparity), uv) <= settings.depth_edge_px)
    uvd = jnp.concatenate([uv, d[:, None]], axis=-1)
    points, valid = stereo_to_points(uvd, _camera(calibration), settings.min_depth, settings.max_depth)
    return points, valid & known


class Correspondences(NamedTuple):
    """The 3-D correspondences of one live frame with its map keyframe, as RANSAC and the refit see them.

    live_points: (N, 3) live keypoints' points, live camera frame; map_points: (N, 3) each live
    keypoint's matched map point, map camera frame (zero where none); weights: (N,) the RANSAC and
    weighted-SVD refit weights (depth weighting applied; 0 where invalid; the tracker's (u, v, d) refit
    counts every correspondence of positive weight alike); valid: (N,) bool, a usable correspondence;
    information: optional (N, 2, 2) information matrix of each map point's image position (u, v), in
    units of one identity per correspondence (`match_information`); None: the identity for each.
    A pytree: under vmap every field gains the batch axis.
    """

    live_points: jax.Array
    map_points: jax.Array
    weights: jax.Array
    valid: jax.Array
    information: jax.Array | None = None


def correspondences(live_points: jax.Array, live_valid: jax.Array, map_points: jax.Array, map_valid: jax.Array,
                    matches: jax.Array, weights: jax.Array,
                    settings: LocalizationSettings = LocalizationSettings()) -> Correspondences:
    """Matched keypoints' 3-D points as `Correspondences`.

    Args:
      live_points: (N, 3), live_valid: (N,) bool — live keypoints' points (`keypoint_points`).
      map_points: (M, 3), map_valid: (M,) bool — map keypoints' points.
      matches: (N,) int, index of each live keypoint's map match, −1 for none.
      weights: (N,) non-negative correspondence weights; divided by z_live · z_map when
        `settings.depth_weighting`.
    """
    matched = matches >= 0
    safe = jnp.where(matched, matches, 0)
    valid = matched & live_valid & map_valid[safe]
    paired = jnp.where(valid[:, None], map_points[safe], 0.0)
    if settings.depth_weighting:
        weights = weights * inverse_depth_weights(live_points, paired, settings.min_depth)
    return Correspondences(jnp.where(valid[:, None], live_points, 0.0), paired, jnp.where(valid, weights, 0.0), valid)


def pose_from_correspondences(c: Correspondences, calibration: Any, key: jax.Array,
                              settings: LocalizationSettings = LocalizationSettings(),
                              prior: jax.Array | None = None) -> PoseEstimate:
    """RANSAC pose `T_map_live` of `Correspondences` (`pose_from_matches`, whose arguments these are)."""
    live_points = c.live_points
    if prior is not None:
        # RANSAC estimates the correction T_map_live · prior⁻¹ from the live points moved by the prior.
        prior = jnp.asarray(prior, jnp.float32)
        live_points = jnp.where(c.valid[:, None], transform_points(prior, live_points), 0.0)
    estimate = ransac_pose(
        live_points,
        c.map_points,
        c.weights,
        c.valid,
        key,
        num_hypotheses=settings.num_hypotheses,
        chunk_size=settings.chunk_size,
        threshold=settings.threshold,
        threshold_space=settings.threshold_space,
        calib=_camera(calibration),
        min_inliers=settings.min_inliers,
        refit=settings.refit,
        rescore=settings.rescore,
        guided=settings.guided_sampling,
        max_translation=settings.max_translation,
        max_rotation_deg=settings.max_rotation_deg,
    )
    return estimate if prior is None else estimate._replace(T_ts=estimate.T_ts @ prior)


def pose_from_matches(
    live_points: jax.Array,
    live_valid: jax.Array,
    map_points: jax.Array,
    map_valid: jax.Array,
    matches: jax.Array,
    weights: jax.Array,
    calibration: Any,
    key: jax.Array,
    settings: LocalizationSettings = LocalizationSettings(),
    prior: jax.Array | None = None,
) -> PoseEstimate:
    """RANSAC pose `T_map_live` from matched keypoints' 3-D points.

    Args:
      live_points: (N, 3), live_valid: (N,) bool — live keypoints' points (`keypoint_points`).
      map_points: (M, 3), map_valid: (M,) bool — map keypoints' points.
      matches: (N,) int, index of each live keypoint's map match, −1 for none.
      weights: (N,) non-negative correspondence weights (RANSAC tie-break and refit); divided by
        z_live · z_map when `settings.depth_weighting`.
      calibration: stereo intrinsics (for the 'stereo' threshold space).
      key: PRNG key.
      prior: optional (4, 4) T_map_live guess. RANSAC then estimates the correction T_map_live ·
        prior⁻¹ from the live points moved by the prior, so that the settings' bound is a distance
        from the prior; the result is that correction composed with the prior.
    Returns:
      PoseEstimate (T_ts = T_map_live, inliers (N,) over live keypoints). Without three valid
      correspondences: the prior (identity without one), success False.
    """
    c = correspondences(live_points, live_valid, map_points, map_valid, matches, weights, settings)
    return pose_from_correspondences(c, calibration, key, settings, prior)


def predicted_pixels(live_points: jax.Array, live_valid: jax.Array, fallback_uv: jax.Array, prior: jax.Array,
                     calibration: Any, min_depth: float = 0.1) -> jax.Array:
    """Where the live keypoints' 3-D points fall in the map image under a prior pose T_map_live.

    Args:
      live_points: (N, 3) live camera-frame points; live_valid: (N,) bool.
      fallback_uv: (N, 2) pixels used where a point has no depth or lands behind the map camera
        (the keypoints' own positions: the keyframe prior).
      prior: (4, 4) T_map_live.
    Returns:
      (N, 2) (u, v) pixels.
    """
    moved = transform_points(jnp.asarray(prior, jnp.float32), live_points)
    ahead = live_valid & (moved[:, 2] >= min_depth)
    uv = points_to_stereo(jnp.where(ahead[:, None], moved, jnp.array([0.0, 0.0, 1.0])), _camera(calibration))[:, :2]
    return jnp.where(ahead[:, None], uv, fallback_uv.astype(jnp.float32))


def prior_gate(matches: jax.Array, map_uv: jax.Array, predicted_uv: jax.Array, radius: float) -> jax.Array:
    """Matches whose map keypoint lies within `radius` pixels (max norm) of the predicted pixel.

    Args:
      matches: (N,) map index per live keypoint (−1 none); map_uv: (M, 2) map keypoints;
      predicted_uv: (N, 2) (`predicted_pixels`); radius: pixels (0 = keep all).
    Returns:
      (N,) matches with those farther away set to −1.
    """
    if radius <= 0:
        return matches
    offset = jnp.abs(map_uv[jnp.where(matches >= 0, matches, 0)] - predicted_uv).max(axis=-1)
    return jnp.where((matches >= 0) & (offset <= radius), matches, -1)


def gate_by_prior(matches: jax.Array, map_uv: jax.Array, live_uv: jax.Array, live_points: jax.Array,
                  live_valid: jax.Array, prior: jax.Array | None, calibration: Any,
                  settings: LocalizationSettings) -> jax.Array:
    """`prior_gate` of matches between two frames' own keypoints around the live points' projections
    through `prior` (`predicted_pixels`, radius `settings.search_radius_px`); unchanged without a prior.

    Args:
      matches: (N,) map index per live keypoint (−1 none); map_uv: (M, 2); live_uv: (N, 2);
      live_points: (N, 3), live_valid: (N,) — the live keypoints' 3-D points (`keypoint_points`).
    """
    if prior is None:
        return matches
    predicted = predicted_pixels(live_points, live_valid, live_uv, prior, calibration, settings.min_depth)
    return prior_gate(matches, map_uv, predicted, settings.search_radius_px)


def match_features(
    map_features: Features,
    live_features: Features,
    threshold: float,
    map_valid: jax.Array | None = None,
    live_valid: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Sparse matches live → map: mutual nearest neighbours on ZNCC ≥ threshold.

    Args:
      map_valid: optional (M,) bool, live_valid: optional (N,) bool — keypoints allowed to match
        (those with a 3-D point, so that a keypoint's nearest neighbour is never one without depth).
    Returns:
      matches: (N,) int32 map index per live keypoint (−1 none); similarity: (N,) float32 ZNCC.
    """
    return matching.mutual_nearest_neighbours(
        live_features.descriptors, map_features.descriptors, threshold, live_valid, map_valid
    )


def localize(
    map_features: Features,
    live_features: Features,
    map_disparity: jax.Array,
    live_disparity: jax.Array,
    calibration: Any,
    key: jax.Array,
    settings: LocalizationSettings = LocalizationSettings(),
    prior: jax.Array | None = None,
) -> PoseEstimate:
    """Pose of a live frame in a map keyframe from learned features.

    Correspondence weights follow the E-step: w = ½ (zncc + 1) · s_live · s_map.

    Args:
      map_features, live_features: `Features` of the map keyframe (M keypoints) and the live frame (N).
      map_disparity, live_disparity: (H, W) disparity maps of the two left images (NaN / ≤ 0 unknown).
      calibration: `StereoCalibration` or `StereoCamera` (both frames share the camera).
      key: PRNG key for RANSAC.
      settings: `LocalizationSettings` (static).
      prior: optional (4, 4) T_map_live guess: matches are kept only within `settings.search_radius_px`
        of the live points' projections through it (`prior_gate`; 0 = all) and RANSAC's bound is
        measured from it (`pose_from_matches`). Mutual nearest neighbours are found over the whole
        frames first, so the gate only removes matches.
    Returns:
      PoseEstimate with T_ts = T_map_live; success False (never an exception or NaN) when the live
      frame has too few valid points or matches.
    """
    c = sparse_correspondences(map_features, live_features, map_disparity, live_disparity, calibration, settings, prior)
    return pose_from_correspondences(c, calibration, key, settings, prior)


def sparse_correspondences(map_features: Features, live_features: Features, map_disparity: jax.Array,
                           live_disparity: jax.Array, calibration: Any,
                           settings: LocalizationSettings = LocalizationSettings(),
                           prior: jax.Array | None = None) -> Correspondences:
    """The `Correspondences` that `localize` (same arguments, less the key) estimates its pose from."""
    live_points, live_valid = keypoint_points(live_features.keypoints, live_disparity, calibration, settings)
    map_points, map_valid = keypoint_points(map_features.keypoints, map_disparity, calibration, settings)
    matches, similarity = match_features(
        map_features, live_features, settings.match_threshold, map_valid, live_valid
    )
    matches = gate_by_prior(matches, map_features.keypoints, live_features.keypoints, live_points, live_valid,
                            prior, calibration, settings)
    map_scores = map_features.scores[jnp.where(matches >= 0, matches, 0)]
    weights = 0.5 * (similarity + 1.0) * live_features.scores * map_scores
    return correspondences(live_points, live_valid, map_points, map_valid, matches, weights, settings)


def localize_dense(
    map_dense: DenseFeatures,
    live_features: Features | DenseFeatures,
    map_disparity: jax.Array,
    live_disparity: jax.Array,
    calibration: Any,
    key: jax.Array,
    settings: LocalizationSettings = LocalizationSettings(),
    temperature: float = 0.01,
    eps: float = 1e-6,
    prior: jax.Array | None = None,
) -> PoseEstimate:
    """Pose of a live frame in a map keyframe by dense matching of the live keypoints.

    Each live keypoint's descriptor is searched over the map frame's descriptor map
    (`matching.dense_match`, restricted to map pixels with a known disparity); its map 3-D point comes
    from the disparity at the matched sub-pixel point (`keypoint_points`, depth-edge rule included).
    Weights follow the E-step: w = ½ (zncc + 1) · s_live · s_map(matched point); a match needs
    zncc ≥ `settings.match_threshold`.

    Args:
      map_dense: `DenseFeatures` of the map keyframe; live_features: `Features` of the live frame (N),
        or its `DenseFeatures` (needed by `settings.cycle_check_px`).
      map_disparity, live_disparity: (H, W) disparity maps (NaN / ≤ 0 unknown).
      calibration, key, settings: as in `localize`.
      temperature: tau of the windowed soft-argmax (the model's matching temperature).
      eps: descriptor normalisation guard (the model's).
      prior: optional (4, 4) T_map_live guess: the search windows are centred on the live points'
        projections through it (`predicted_pixels`) and RANSAC's bound is measured from it
        (`pose_from_matches`).
    Returns:
      PoseEstimate with T_ts = T_map_live and inliers over live keypoints.
    """
    c = dense_correspondences(map_dense, live_features, map_disparity, live_disparity, calibration, settings,
                              temperature, eps, prior)
    return pose_from_correspondences(c, calibration, key, settings, prior)


def dense_correspondences(map_dense: DenseFeatures, live_features: Features | DenseFeatures,
                          map_disparity: jax.Array, live_disparity: jax.Array, calibration: Any,
                          settings: LocalizationSettings = LocalizationSettings(), temperature: float = 0.01,
                          eps: float = 1e-6, prior: jax.Array | None = None) -> Correspondences:
    """The `Correspondences` that `localize_dense` (same arguments, less the key) estimates its pose from."""
    live_dense = live_features if isinstance(live_features, DenseFeatures) else None
    live_features = live_dense.features if live_dense is not None else live_features
    map_disparity = jnp.asarray(map_disparity, jnp.float32)
    known = jnp.isfinite(map_disparity) & (map_disparity > 0)
    live_points, live_valid = keypoint_points(live_features.keypoints, live_disparity, calibration, settings)
    centres = live_features.keypoints if prior is None else predicted_pixels(
        live_points, live_valid, live_features.keypoints, prior, calibration, settings.min_depth)
    match = matching.dense_match(live_features.descriptors, map_dense.descriptor_maps, temperature,
                                 settings.dense_stride, settings.dense_radius, eps=eps, trg_valid=known,
                                 src_uv=centres, search_radius=settings.search_radius_px,
                                 with_sharpness=settings.match_information)
    if settings.cycle_check_px > 0:
        if live_dense is None:
            raise ValueError("localize_dense: cycle_check_px needs the live frame's DenseFeatures")
        # The way back is searched around the match moved by the prior's flow backwards.
        flow = centres - live_features.keypoints
        back = matching.dense_match(descriptors_lib.sample_descriptors(map_dense.descriptor_maps, match.uv, eps),
                                    live_dense.descriptor_maps, temperature, settings.dense_stride,
                                    settings.dense_radius, eps=eps, src_uv=match.uv - flow,
                                    search_radius=settings.search_radius_px)
        returns = jnp.linalg.norm(back.uv - live_features.keypoints, axis=-1) <= settings.cycle_check_px
        match = match.replace(valid=match.valid & back.valid & returns)
    map_points, map_valid = keypoint_points(match.uv, map_disparity, calibration, settings)
    matched = match.valid & (match.similarity >= settings.match_threshold)
    matches = jnp.where(matched, jnp.arange(match.uv.shape[0]), -1)
    map_scores = sampling.bilinear_sample(map_dense.score_map, match.uv)
    weights = 0.5 * (match.similarity + 1.0) * live_features.scores * map_scores
    c = correspondences(live_points, live_valid, map_points, map_valid, matches, weights, settings)
    if settings.match_information:
        c = c._replace(information=match_information(match.sharpness, c.valid))
    return c


# Bounds of a normalised information matrix's eigenvalues (multiples of the frame's median match).
_INFORMATION_RANGE = (0.1, 10.0)


def match_information(sharpness: jax.Array, valid: jax.Array) -> jax.Array:
    """(N, 2, 2) information matrices of one frame's matches from their window curvatures.

    Each (N, 2, 2) curvature is divided by the median over the valid matches of its mean eigenvalue,
    so that a typical match weighs as the identity, and its eigenvalues are clipped to
    `_INFORMATION_RANGE`; invalid matches get the identity.
    """
    values, vectors = jnp.linalg.eigh(sharpness)
    level = jnp.nanmedian(jnp.where(valid, jnp.mean(values, axis=-1), jnp.nan))
    level = jnp.where(jnp.isfinite(level) & (level > 0), level, 1.0)
    values = jnp.clip(values / level, *_INFORMATION_RANGE)
    info = jnp.einsum("nij,nj,nkj->nik", vectors, values, vectors)
    return jnp.where(valid[:, None, None], info, jnp.eye(2))
