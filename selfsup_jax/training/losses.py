"""The EM objective for one image pair (paper §III-B): correspondences, E-step, M-step losses.

Per pair:
  correspondences  source keypoints (one per 16x16 cell), their descriptors and scores; soft
                   assignment over all target pixels -> q̂_t, target descriptor and score there; 3-D
                   points from the disparity; weights w = ½ (zncc(d_s, d̂_t) + 1) s_s ŝ_t (0 if invalid).
  E-step           RANSAC + weighted SVD on the inliers -> T̂_ts (under stop-gradient unless the
                   `svd_gradient` ablation lets the gradient through the SVD refit).
  M-step           keypoint loss  mean_i∈inliers min(‖T̂_ts p_s − p̂_t‖², cap²), T̂_ts held fixed;
                   optionally weighted by the normalised w (the `weighted_loss` ablation). The
                   error is measured in 3-D (the paper, 'metric'), or after projecting both points
                   with the stereo model, in (u, v, d) pixels ('stereo') or (u, v) pixels ('image').
The supervised predecessor's losses (ground-truth pose; upper-reference ablation only) are here too.

Everything handles one pair; the step vmaps it over the batch. Disparity enters as finite values plus
a validity mask (invalid pixels hold 0), so no NaN is ever part of the graph.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from selfsup_jax import geometry
from selfsup_jax.features import descriptors as descriptors_lib
from selfsup_jax.features import keypoints as keypoints_lib
from selfsup_jax.features import matching, sampling

LOSSES = ("selfsup", "supervised")
LOSS_SPACES = ("metric", "stereo", "image")


@dataclasses.dataclass(frozen=True)
class LossSettings:
    """Static (hashable) settings of the correspondence, E-step and loss computations.

    Attributes:
      cell_size: keypoint cell side in pixels (one keypoint per cell).
      keypoint_temperature: temperature of the per-cell spatial softmax.
      match_temperature: tau of the soft assignment softmax(zncc / tau).
      match_chunk_size: target pixels per soft-assignment scan step (memory bound).
      match_stride: target grid stride of the soft assignment (1 = every pixel, the paper).
      descriptor_eps: variance guard of the descriptor normalisation.
      min_depth, max_depth: valid depth range in metres for 3-D points.
      ransac_hypotheses, ransac_chunk_size: RANSAC minimal sets, and how many are scored at once.
      ransac_threshold: inlier threshold (metres for 'metric', pixels for 'stereo').
      ransac_threshold_space: 'metric' (3-D distance) or 'stereo' ((u, v, d) distance).
      min_inliers: a pair contributes to the loss only when RANSAC finds at least this many inliers.
      loss: 'selfsup' (EM keypoint loss, no ground truth) or 'supervised' (ground-truth pose).
      svd_gradient: let the gradient flow through the weighted-SVD refit of T̂_ts.
      weighted_loss: weight each inlier's squared error by its normalised weight w.
      depth_weighting: divide the E-step's RANSAC and refit weights by z_src · z_trg (metres²), as the
        localization pipeline does, so far stereo points do not dominate T̂_ts (off = the paper).
      loss_space: where the keypoint loss measures the error: 'metric' (3-D, metres, the paper),
        'stereo' ((u, v, d) pixels) or 'image' ((u, v) pixels).
      loss_cap: squared errors are capped at loss_cap² (units of loss_space; 0 = no cap).
      supervised_inlier_threshold: ground-truth outlier rejection, ‖T_gt p_s − p̂_t‖ < threshold (m).
      supervised_keypoint_weight, supervised_rotation_weight, supervised_translation_weight: weights
        of the predecessor's keypoint loss and pose loss terms.
      rescore: E-step inliers re-scored with the refit pose and refit once more (`ransac_pose`).
      min_inlier_ratio: an E-step pair counts only when its inliers are at least this share of its
        valid correspondences (a loose consensus among wrong matches has a low ratio).
      spread_weight: weight of the spread term E_p[min(‖q_j − t_i‖², spread_cap²)], the soft
        assignment's expected capped squared distance (pixels) from the teacher's projection t_i of
        each source point; the keypoint loss constrains only the mean q̂ = E_p[q_j], this term makes the
        assignment peak at t_i (0 = off, the paper).
      score_weight: weight of a binary cross-entropy that trains the source score to predict whether
        the soft match lands within `score_threshold` pixels of t_i (0 = off: the score head gets no
        gradient, as in the paper's default).
      offset_weight: weight of the offset term ‖mean_i (q̂_i − t_i)‖², the squared mean (u, v) error in
        pixels of the pair's matches within `offset_radius` pixels of the teacher's projection t_i. The
        keypoint loss weighs a consistent offset shared by every match (a network that places night
        points half a pixel off their day position) no more than one match's scatter, which is many
        times larger; this term penalises the shared part on its own (0 = off).
      match_valid_only: the soft assignment only takes target pixels with a valid disparity (a match
        without depth is no use to the E-step).
      match_search_radius: with r > 0, each source point's soft assignment only takes target grid points
        within r pixels (max norm) of a prior location: its projection under the pair's prior pose (VO
        or classical teacher) where it has one, else its own position (the teach & repeat prior: the two
        cameras are close; as localization's `search_radius_px`). 0 = the whole image (the paper).
      visibility_threshold: with a prior pose (temporal pairs, `Teacher`), a source point is in the
        loss when its projection t_i lies in the target image and the target disparity there agrees
        with its projected disparity within this many pixels (not occluded).
    """

    cell_size: int = 16
    keypoint_temperature: float = 1.0
    match_temperature: float = 0.01
    match_chunk_size: int = 4096
    match_stride: int = 1
    descriptor_eps: float = 1e-6
    min_depth: float = 0.1
    max_depth: float = 400.0
    ransac_hypotheses: int = 256
    ransac_chunk_size: int = 64
    ransac_threshold: float = 0.2
    ransac_threshold_space: str = "metric"
    min_inliers: int = 6
    loss: str = "selfsup"
    svd_gradient: bool = False
    weighted_loss: bool = False
    depth_weighting: bool = False
    loss_space: str = "metric"
    loss_cap: float = 1.0
    supervised_inlier_threshold: float = 1.0
    supervised_keypoint_weight: float = 1.0
    supervised_rotation_weight: float = 10.0
    supervised_translation_weight: float = 1.0
    rescore: bool = False
    min_inlier_ratio: float = 0.0
    spread_weight: float = 0.0
    spread_cap: float = 10.0
    score_weight: float = 0.0
    score_threshold: float = 2.0
    offset_weight: float = 0.0
    offset_radius: float = 3.0
    match_valid_only: bool = False
    match_search_radius: float = 0.0
    visibility_threshold: float = 1.0

    @property
    def uses_teacher(self) -> bool:
        """Whether the self-supervised loss needs `make_teacher` / `teacher_loss` (any lever beyond the
        paper's keypoint loss is on)."""
        return (self.spread_weight > 0 or self.score_weight > 0 or self.offset_weight > 0
                or self.min_inlier_ratio > 0)

    def __post_init__(self):
        if self.loss not in LOSSES:
            raise ValueError(f"config field 'train.loss' must be one of {LOSSES}, got {self.loss!r}")
        if self.ransac_threshold_space not in geometry.DEFAULT_THRESHOLDS:
            raise ValueError(
                f"config field 'train.ransac_threshold_space' must be one of "
                f"{sorted(geometry.DEFAULT_THRESHOLDS)}, got {self.ransac_threshold_space!r}"
            )
        for name in ("match_temperature", "ransac_threshold", "supervised_inlier_threshold"):
            if not getattr(self, name) > 0:
                raise ValueError(f"loss setting '{name}' must be positive, got {getattr(self, name)}")
        if not self.offset_radius > 0:
            raise ValueError(f"config field 'train.offset_radius' must be positive, got {self.offset_radius}")
        if self.loss_space not in LOSS_SPACES:
            raise ValueError(f"config field 'train.loss_space' must be one of {LOSS_SPACES}, "
                             f"got {self.loss_space!r}")
        if not 0 <= self.min_inlier_ratio <= 1:
            raise ValueError(f"config field 'train.min_inlier_ratio' must be in [0, 1], got {self.min_inlier_ratio}")
        for name in ("spread_weight", "score_weight", "spread_cap", "match_search_radius", "offset_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"config field 'train.{name}' must be >= 0, got {getattr(self, name)}")
        if self.uses_teacher and (self.svd_gradient or self.weighted_loss):
            raise ValueError("config fields 'train.svd_gradient' / 'train.weighted_loss' are ablations of the "
                             "paper's keypoint loss; they cannot be combined with train.spread_weight, "
                             "train.score_weight, train.offset_weight or train.min_inlier_ratio (the teacher loss)")
        if self.loss_cap < 0:
            raise ValueError(f"config field 'train.loss_cap' must be >= 0 (0 = off), got {self.loss_cap}")


@flax.struct.dataclass
class Correspondences:
    """Soft correspondences of one pair, N = number of keypoint cells.

    Attributes:
      uv_src: (N, 2) float32 source keypoints, (u, v) pixels.
      uv_trg: (N, 2) float32 soft-assigned target points q̂_t, (u, v) pixels.
      p_src: (N, 3) float32 source camera-frame points (metres), 0 where invalid.
      p_trg: (N, 3) float32 target camera-frame points p̂_t (metres), 0 where invalid.
      weights: (N,) float32 w in [0, 1], 0 where invalid.
      valid: (N,) bool, both points have valid disparity and depth.
      valid_src: (N,) bool, the source point has a valid disparity and depth.
      desc_src: (N, C) float32 normalised source descriptors.
      score_src: (N,) float32 source scores at the keypoints.
      search_centres: (N, 2) float32 centres of the soft assignment's prior windows (None without).
      (valid_src, desc_src and score_src are always set by `correspondences`; the teacher and its loss
      terms need them.)
    """

    uv_src: jax.Array
    uv_trg: jax.Array
    p_src: jax.Array
    p_trg: jax.Array
    weights: jax.Array
    valid: jax.Array
    valid_src: jax.Array | None = None
    desc_src: jax.Array | None = None
    score_src: jax.Array | None = None
    search_centres: jax.Array | None = None


def sample_disparity(disparity: jax.Array, valid: jax.Array, uv: jax.Array):
    """Bilinear disparity at sub-pixel points, valid only where every pixel it mixes is valid.

    Args:
      disparity: (H, W) float32, finite (0 at invalid pixels).
      valid: (H, W) bool.
      uv: (N, 2) float, (u, v) pixels.

    Returns:
      values: (N,) float32 (0 where invalid); ok: (N,) bool.
    """
    height, width = disparity.shape
    # The interpolated mask is 1 exactly when every pixel with non-zero interpolation weight is valid.
    coverage = sampling.bilinear_sample(valid.astype(jnp.float32), uv)
    ok = sampling.inside_image(uv, height, width) & (coverage > 1.0 - 1e-6)
    values = sampling.bilinear_sample(jnp.where(valid, disparity, 0.0), uv)
    return jnp.where(ok, values, 0.0), ok


def correspondences(
    src_logits: jax.Array,
    src_scores: jax.Array,
    src_maps,
    trg_scores: jax.Array,
    trg_maps,
    src_disparity: jax.Array,
    src_valid: jax.Array,
    trg_disparity: jax.Array,
    trg_valid: jax.Array,
    camera: geometry.StereoCamera,
    settings: LossSettings,
    prior_pose: jax.Array | None = None,
) -> Correspondences:
    """Differentiable soft correspondences of one image pair.

    Args:
      src_logits: (H, W) source keypoint logits; src_scores, trg_scores: (H, W) scores in (0, 1).
      src_maps, trg_maps: descriptor block maps of each image (`NetOutput.descriptor_maps`, no batch).
      src_disparity, trg_disparity: (H, W) float32, 0 where invalid; src_valid, trg_valid: (H, W) bool.
      camera: stereo intrinsics (scalar fields).
      settings: static settings.
      prior_pose: optional (4, 4) T_ts prior; with `settings.match_search_radius` > 0 each source
        point's window is centred on its projection under it (None = identity: its own position).
    """
    uv_src = keypoints_lib.spatial_softmax_keypoints(
        src_logits, settings.cell_size, settings.keypoint_temperature
    )
    desc_src = descriptors_lib.sample_descriptors(src_maps, uv_src, settings.descriptor_eps)
    score_src = sampling.bilinear_sample(src_scores, uv_src)
    d_src, ok_src = sample_disparity(src_disparity, src_valid, uv_src)
    depth = dict(min_depth=settings.min_depth, max_depth=settings.max_depth)
    p_src, in_src = geometry.stereo_to_points(jnp.concatenate([uv_src, d_src[:, None]], -1), camera, **depth)
    centres = search_centres(uv_src, p_src, ok_src & in_src, camera, prior_pose) \
        if settings.match_search_radius > 0 else None
    match = matching.soft_match(
        desc_src, trg_maps, trg_scores, settings.match_temperature, settings.match_chunk_size,
        settings.match_stride, settings.descriptor_eps, trg_valid if settings.match_valid_only else None,
        centres=centres, radius=settings.match_search_radius,
    )
    d_trg, ok_trg = sample_disparity(trg_disparity, trg_valid, match.uv)
    p_trg, in_trg = geometry.stereo_to_points(jnp.concatenate([match.uv, d_trg[:, None]], -1), camera, **depth)
    valid = ok_src & ok_trg & in_src & in_trg & match.found
    weights = 0.5 * (matching.zncc(desc_src, match.descriptors) + 1.0) * score_src * match.scores
    return Correspondences(
        uv_src=uv_src, uv_trg=match.uv, p_src=p_src, p_trg=p_trg,
        weights=jnp.where(valid, weights, 0.0), valid=valid, valid_src=ok_src & in_src,
        desc_src=desc_src, score_src=score_src, search_centres=centres,
    )


def search_centres(uv_src: jax.Array, p_src: jax.Array, valid_src: jax.Array, camera,
                   prior_pose: jax.Array | None) -> jax.Array:
    """(N, 2) centres of the soft assignment's prior windows, without gradient.

    Each source point's projection g(T p_src) under the prior pose T where the point has a depth and
    lies in front of the target camera; its own position otherwise, and everywhere when there is no
    prior (identity: the teach & repeat assumption that the cameras are close).
    """
    if prior_pose is None:
        return jax.lax.stop_gradient(uv_src)
    p = geometry.transform_points(jax.lax.stop_gradient(prior_pose).astype(p_src.dtype), p_src)
    in_front = valid_src & (p[..., 2] > 1e-3)
    uv, _ = _project(jnp.where(in_front[..., None], p, 1.0), camera, "image")
    return jax.lax.stop_gradient(jnp.where(in_front[..., None], uv, uv_src))


def e_step(corr: Correspondences, key: jax.Array, camera: geometry.StereoCamera,
           settings: LossSettings) -> geometry.PoseEstimate:
    """RANSAC + weighted SVD on the inliers.

    The hypothesis search never carries gradients; the refit does, and `ransac_pose` returns it with
    its gradient intact, so the caller decides whether T̂_ts is held fixed (EM) or differentiated.
    """
    weights = corr.weights
    if settings.depth_weighting:
        weights = weights * geometry.inverse_depth_weights(corr.p_src, corr.p_trg, settings.min_depth)
    return geometry.ransac_pose(
        corr.p_src, corr.p_trg, weights, corr.valid, key,
        num_hypotheses=settings.ransac_hypotheses, chunk_size=settings.ransac_chunk_size,
        threshold=settings.ransac_threshold, threshold_space=settings.ransac_threshold_space,
        calib=camera, min_inliers=settings.min_inliers, refit=True, rescore=settings.rescore,
    )


@flax.struct.dataclass
class Teacher:
    """The pose a pair's M-step trains against, and which source points take part.

    Attributes:
      T_ts: (4, 4) source → target pose, held fixed (no gradient).
      mask: (N,) bool, source points in the loss.
      counts: () bool, the pair takes part in the loss.
      from_prior: () bool, T_ts is the prior (stage-1 VO) pose rather than the E-step's.
    """

    T_ts: jax.Array
    mask: jax.Array
    counts: jax.Array
    from_prior: jax.Array


def visible_projections(T_ts: jax.Array, corr: Correspondences, trg_disparity: jax.Array,
                        trg_valid: jax.Array, camera, threshold: float) -> tuple[jax.Array, jax.Array]:
    """Projections t_i = g(T_ts p_src) into the target and whether the target sees them.

    A point is visible when its source point is valid, it lies in front of the target camera and
    inside the image, and the target disparity at t_i (valid at all four interpolation pixels) is
    within `threshold` pixels of its projected disparity (otherwise something nearer hides it, or it
    lies on a depth edge).

    Returns:
      uv: (N, 2) float32 projections (differentiable through p_src); visible: (N,) bool.
    """
    p = geometry.transform_points(T_ts, corr.p_src)
    in_front = p[..., 2] > 1e-3
    uvd = geometry.points_to_stereo(jnp.where(in_front[..., None], p, 1.0), camera)
    d_trg, ok = sample_disparity(trg_disparity, trg_valid, jax.lax.stop_gradient(uvd[:, :2]))
    consistent = jnp.abs(d_trg - jax.lax.stop_gradient(uvd[:, 2])) <= threshold
    return uvd[:, :2], corr.valid_src & in_front & ok & consistent


def make_teacher(corr: Correspondences, estimate: geometry.PoseEstimate, settings: LossSettings, camera,
                 trg_disparity: jax.Array, trg_valid: jax.Array, T_prior: jax.Array | None = None,
                 use_prior: jax.Array | None = None) -> Teacher:
    """The E-step's pose and inliers, or, where `use_prior`, the prior pose and its visible points.

    An E-step pair counts when RANSAC succeeds and its inliers make up at least
    `settings.min_inlier_ratio` of the valid correspondences; a prior pair counts when at least
    `settings.min_inliers` source points are visible under the prior (`visible_projections`).
    """
    num_valid = jnp.sum(corr.valid)
    ratio_ok = estimate.num_inliers >= settings.min_inlier_ratio * num_valid
    e_mask = estimate.inliers & corr.valid
    e_counts = estimate.success & ratio_ok
    T_e = jax.lax.stop_gradient(estimate.T_ts)
    if T_prior is None:
        return Teacher(T_e, e_mask, e_counts, jnp.array(False))
    T_prior = jax.lax.stop_gradient(T_prior.astype(T_e.dtype))
    _, visible = visible_projections(T_prior, corr, trg_disparity, trg_valid, camera,
                                     settings.visibility_threshold)
    p_counts = jnp.sum(visible) >= settings.min_inliers
    return Teacher(
        T_ts=jnp.where(use_prior, T_prior, T_e),
        mask=jnp.where(use_prior, visible, e_mask),
        counts=jnp.where(use_prior, p_counts, e_counts),
        from_prior=jnp.asarray(use_prior, bool),
    )


def spread_targets(corr: Correspondences, teacher: Teacher, camera) -> jax.Array:
    """(N, 2) teacher projections t_i of the source points, without gradient (the spread term's)."""
    uv, _ = _project(geometry.transform_points(teacher.T_ts, corr.p_src), camera, "image")
    return jax.lax.stop_gradient(uv)


def teacher_loss(corr: Correspondences, teacher: Teacher, settings: LossSettings, camera,
                 spread: jax.Array | None = None) -> tuple[jax.Array, dict]:
    """M-step loss of one pair against its teacher: keypoint term (+ spread and score terms).

    keypoint: mean over the mask of min(‖t_i − q̂_i‖², cap²) in settings.loss_space ('image': t_i =
      g(T p_src) in pixels against the soft-assigned q̂_i; other spaces as `keypoint_loss`);
    spread: settings.spread_weight × mean over the mask of the given (N,) expected capped squared
      distances (`matching.soft_assign_maps` with targets t_i);
    score: settings.score_weight × mean binary cross-entropy of the source score against
      1[‖t_i − q̂_i‖ < score_threshold] over the mask;
    offset: settings.offset_weight × ‖mean (q̂_i − t_i)‖² over the teacher's points (its mask, in
      front of the target camera) whose (u, v) error is below settings.offset_radius pixels
      (`offset_term`); offset_du / offset_dv: that mean (logged,
      not in the loss).

    Returns:
      (loss () float32, 0 where the pair does not count; dict of the terms).
    """
    mask = teacher.mask
    # The teacher's projections t_i in the target image: the image-space keypoint term and the offset
    # term both measure against them.
    projected = _project(geometry.transform_points(teacher.T_ts, corr.p_src), camera, "image") \
        if settings.loss_space == "image" or settings.offset_weight > 0 else None
    if settings.loss_space == "image":
        t, front = projected
        mask = mask & front
        denom = jnp.maximum(jnp.sum(mask), 1).astype(jnp.float32)
        error = jnp.sum(jnp.square(t - corr.uv_trg), axis=-1)
        if settings.loss_cap > 0:
            error = jnp.minimum(error, settings.loss_cap ** 2)
        keypoint = jnp.sum(jnp.where(mask, error, 0.0)) / denom
    else:
        # The 3-D spaces compare with the target's stereo point, which needs a valid target disparity
        # (a prior teacher's mask only asks for a visible source point).
        mask = mask & corr.valid
        denom = jnp.maximum(jnp.sum(mask), 1).astype(jnp.float32)
        keypoint = keypoint_loss(teacher.T_ts, corr.p_src, corr.p_trg, mask, None, settings.loss_cap,
                                 settings.loss_space, camera)
    terms = {"keypoint": keypoint}
    loss = keypoint
    if spread is not None and settings.spread_weight > 0:
        terms["spread"] = jnp.sum(jnp.where(mask, spread, 0.0)) / denom
        loss = loss + settings.spread_weight * terms["spread"]
    if settings.score_weight > 0:
        target_uv = spread_targets(corr, teacher, camera)
        hit = jnp.sum(jnp.square(jax.lax.stop_gradient(corr.uv_trg) - target_uv), -1) < settings.score_threshold ** 2
        s = jnp.clip(corr.score_src, 1e-6, 1 - 1e-6)
        bce = -jnp.where(hit, jnp.log(s), jnp.log1p(-s))
        terms["score"] = jnp.sum(jnp.where(mask, bce, 0.0)) / denom
        terms["score_hit_rate"] = jnp.sum(mask & hit) / denom
        loss = loss + settings.score_weight * terms["score"]
    if settings.offset_weight > 0:
        t_uv, front_uv = projected
        terms["offset"], mean = offset_term(corr.uv_trg, t_uv, teacher.mask & front_uv, settings.offset_radius)
        terms["offset_du"], terms["offset_dv"] = jax.lax.stop_gradient(mean[0]), jax.lax.stop_gradient(mean[1])
        loss = loss + settings.offset_weight * terms["offset"]
    terms = {k: jnp.where(teacher.counts, v, 0.0) for k, v in terms.items()}
    return jnp.where(teacher.counts, loss, 0.0), terms


def offset_term(uv_match: jax.Array, uv_target: jax.Array, mask: jax.Array,
                radius: float) -> tuple[jax.Array, jax.Array]:
    """‖mean_i (uv_match_i − uv_target_i)‖² over the masked points within `radius` pixels of their target.

    Which points take part is decided without gradient; the mean is differentiable in both arguments.
    Outliers (matches beyond the radius) would make the mean the outliers' mean, so they are left out.

    Args:
      uv_match: (N, 2) soft-assigned target points q̂_i; uv_target: (N, 2) the teacher's projections t_i;
      mask: (N,) bool; radius: pixels.
    Returns:
      (the term () float32 in pixels², the mean (2,) (du, dv) itself); both 0 when no point qualifies.
    """
    residual = uv_match - uv_target
    near = mask & (jnp.sum(jnp.square(jax.lax.stop_gradient(residual)), -1) < radius * radius)
    count = jnp.sum(near)
    mean = jnp.sum(jnp.where(near[:, None], residual, 0.0), 0) / jnp.maximum(count, 1).astype(residual.dtype)
    return jnp.where(count > 0, jnp.sum(jnp.square(mean)), 0.0), mean


def _project(points: jax.Array, camera, space: str) -> tuple[jax.Array, jax.Array]:
    """Points in the loss space and whether they can be projected (in front of the camera)."""
    if space == "metric":
        return points, jnp.ones(points.shape[:-1], bool)
    in_front = points[..., 2] > 1e-3
    uvd = geometry.points_to_stereo(jnp.where(in_front[..., None], points, 1.0), camera)
    return (uvd if space == "stereo" else uvd[..., :2]), in_front


def keypoint_loss(T_ts: jax.Array, p_src: jax.Array, p_trg: jax.Array, mask: jax.Array,
                  weights: jax.Array | None = None, cap: float = 0.0, space: str = "metric",
                  camera=None) -> jax.Array:
    """Mean capped squared error between T_ts p_src and p_trg over the masked points.

    Args:
      T_ts: (4, 4) source → target; p_src, p_trg: (N, 3) metres; mask: (N,) bool.
      weights: optional (N,) non-negative weights; the mean is then weighted by them (normalised to sum
        to one over the mask), otherwise every masked point counts once.
      cap: squared errors are capped at cap² (0 = no cap); a capped point has no gradient.
      space: 'metric' (3-D, metres), 'stereo' ((u, v, d) pixels) or 'image' ((u, v) pixels); the
        projected spaces need `camera` and drop points that T_ts moves behind the camera.
      camera: `StereoCamera` for the projected spaces.

    Returns:
      () float32; 0 when the mask is empty (or its weights sum to 0).
    """
    a, front_a = _project(geometry.transform_points(T_ts, p_src), camera, space)
    b, front_b = _project(p_trg, camera, space)
    mask = mask & front_a & front_b
    residual = a - b
    error = jnp.sum(residual * residual, axis=-1)
    if cap > 0:
        error = jnp.minimum(error, cap * cap)
    w = mask.astype(error.dtype) if weights is None else jnp.where(mask, weights, 0.0)
    total = jnp.sum(w)
    return jnp.sum(w * error) / jnp.where(total > 0, total, 1.0)


def pose_loss(T_est: jax.Array, T_gt: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The supervised predecessor's pose loss terms.

    Returns:
      rotation: mean over the 9 entries of (C_estᵀ C_gt − I)²; translation: mean of (r_est − r_gt)².
    """
    C_err = jnp.swapaxes(T_est[:3, :3], -1, -2) @ T_gt[:3, :3] - jnp.eye(3, dtype=T_est.dtype)
    return jnp.mean(C_err * C_err), jnp.mean(jnp.square(T_est[:3, 3] - T_gt[:3, 3]))


def pair_loss(corr: Correspondences, estimate: geometry.PoseEstimate, settings: LossSettings,
              camera, T_ts_gt: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Training loss of one pair and whether the pair counts.

    Args:
      corr: the pair's correspondences (differentiable).
      estimate: `e_step` result (its T_ts still differentiable through the refit).
      settings: static settings.
      camera: the pair's `StereoCamera` (for the projected loss spaces).
      T_ts_gt: (4, 4) ground truth, only for settings.loss == 'supervised'.

    Returns:
      loss: () float32; counts: () bool — False when the pair has no usable estimate (the loss is
      then 0 and the pair is left out of the batch mean).
    """
    if settings.loss == "selfsup":
        T_ts = estimate.T_ts if settings.svd_gradient else jax.lax.stop_gradient(estimate.T_ts)
        mask = estimate.inliers & corr.valid
        weights = corr.weights if settings.weighted_loss else None
        loss = keypoint_loss(T_ts, corr.p_src, corr.p_trg, mask, weights, settings.loss_cap,
                             settings.loss_space, camera)
        return jnp.where(estimate.success, loss, 0.0), estimate.success
    if T_ts_gt is None:
        raise ValueError("the supervised loss needs the ground-truth pose T_ts_gt in the batch")
    # The predecessor: inliers by the ground-truth pose, pose by weighted SVD on them (the gradient
    # flows through the SVD), keypoint loss against the ground truth plus the pose loss.
    T_gt = jax.lax.stop_gradient(T_ts_gt.astype(corr.p_src.dtype))
    residual = geometry.transform_points(T_gt, corr.p_src) - corr.p_trg
    inliers = corr.valid & (jnp.sum(residual * residual, -1) < settings.supervised_inlier_threshold ** 2)
    counts = jnp.sum(inliers) >= max(settings.min_inliers, 3)
    weights = corr.weights if settings.weighted_loss else None
    kp = keypoint_loss(T_gt, corr.p_src, corr.p_trg, inliers, weights, settings.loss_cap,
                       settings.loss_space, camera)
    svd_weights = jnp.where(inliers, corr.weights, 0.0)
    T_est = geometry.weighted_kabsch(corr.p_src, corr.p_trg, svd_weights)
    T_est = jnp.where(jnp.sum(svd_weights) > geometry.MIN_TOTAL_WEIGHT, T_est, jnp.eye(4, dtype=T_est.dtype))
    rot, trans = pose_loss(T_est, T_gt)
    loss = (settings.supervised_keypoint_weight * kp + settings.supervised_rotation_weight * rot
            + settings.supervised_translation_weight * trans)
    return jnp.where(counts, loss, 0.0), counts


def settings_from_config(config: Any) -> LossSettings:
    """LossSettings from a training config (`model` and `train` sub-dicts)."""
    model, train = config.model, config.train
    return LossSettings(
        cell_size=int(model.cell_size),
        keypoint_temperature=float(model.softmax_temperature),
        match_temperature=float(model.matching_temperature),
        match_chunk_size=int(model.match_chunk_size),
        match_stride=int(model.match_stride),
        descriptor_eps=float(model.descriptor_eps),
        min_depth=float(train.min_depth),
        max_depth=float(train.max_depth),
        ransac_hypotheses=int(train.ransac_hypotheses),
        ransac_chunk_size=int(train.ransac_chunk_size),
        ransac_threshold=float(train.ransac_threshold),
        ransac_threshold_space=str(train.ransac_threshold_space),
        min_inliers=int(train.min_inliers),
        loss=str(train.loss),
        svd_gradient=bool(train.svd_gradient),
        weighted_loss=bool(train.weighted_loss),
        depth_weighting=bool(train.get("depth_weighting", False)),
        loss_space=str(train.loss_space),
        loss_cap=float(train.loss_cap),
        supervised_inlier_threshold=float(train.supervised_inlier_threshold),
        supervised_keypoint_weight=float(train.supervised_keypoint_weight),
        supervised_rotation_weight=float(train.supervised_rotation_weight),
        supervised_translation_weight=float(train.supervised_translation_weight),
        rescore=bool(train.get("rescore", False)),
        min_inlier_ratio=float(train.get("min_inlier_ratio", 0.0)),
        spread_weight=float(train.get("spread_weight", 0.0)),
        spread_cap=float(train.get("spread_cap", 10.0)),
        score_weight=float(train.get("score_weight", 0.0)),
        score_threshold=float(train.get("score_threshold", 2.0)),
        offset_weight=float(train.get("offset_weight", 0.0)),
        offset_radius=float(train.get("offset_radius", 3.0)),
        match_valid_only=bool(model.get("match_valid_only", False)),
        match_search_radius=float(model.get("match_search_radius", 0.0)),
        visibility_threshold=float(train.get("visibility_threshold", 1.0)),
    )
