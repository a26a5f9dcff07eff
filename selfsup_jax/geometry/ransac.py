"""RANSAC over minimal three-point sets, then a weighted SVD refit on the inliers."""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from selfsup_jax.geometry.kabsch import MIN_TOTAL_WEIGHT, kabsch_three_points, weighted_kabsch
from selfsup_jax.geometry.se3 import rotation_angle
from selfsup_jax.geometry.stereo import StereoCamera, intrinsics, project_components

# Inlier thresholds used when `threshold` is None: metres for 'metric', pixels for 'stereo'.
DEFAULT_THRESHOLDS = {"metric": 0.2, "stereo": 5.0}


class PoseEstimate(NamedTuple):
    """Result of `ransac_pose` (a pytree; under vmap every field gains the batch axis).

    T_ts: (4, 4) source → target transform; the identity when no usable hypothesis existed.
    inliers: (N,) bool, the correspondences that support the selected hypothesis (never invalid ones).
    num_inliers: () int32, inliers.sum().
    success: () bool, num_inliers ≥ min_inliers and T_ts finite.
    """

    T_ts: jax.Array
    inliers: jax.Array
    num_inliers: jax.Array
    success: jax.Array


def _sample_triples(key: jax.Array, num_valid: jax.Array, num: int) -> jax.Array:
    """(num, 3) int32 ranks of three distinct elements of range(num_valid), uniformly over triples.

    Draws i₀ from m values, i₁ from the m − 1 others and i₂ from the m − 2 remaining ones, shifting
    each past the ones already taken, so no permutation of all N points is ever built. The draws come
    from float32 uniforms, whose 2⁻²⁴ granularity biases nothing at the point counts used here.
    """
    m = num_valid.astype(jnp.int32)
    span = jnp.maximum(m - jnp.arange(3, dtype=jnp.int32), 1)  # m, m − 1, m − 2 choices
    u = jax.random.uniform(key, (num, 3), dtype=jnp.float32)
    ranks = jnp.minimum((u * span).astype(jnp.int32), span - 1)
    i0, i1, i2 = ranks[:, 0], ranks[:, 1], ranks[:, 2]
    i1 = i1 + (i1 >= i0)
    lo, hi = jnp.minimum(i0, i1), jnp.maximum(i0, i1)
    i2 = i2 + (i2 >= lo)
    i2 = i2 + (i2 >= hi)
    return jnp.stack([i0, i1, i2], axis=-1)


def _sample_weighted_triples(key: jax.Array, weights: jax.Array, num: int) -> jax.Array:
    """(num, 3) int32 indices, each drawn independently with probability ∝ `weights` (N,).

    Inverse-CDF draws (a cumulative sum and a sorted search, no (num, N) array). A triple that repeats
    an index is degenerate and rejected by `kabsch_three_points` like any collinear set; with weights
    spread over tens of points that wastes a few per cent of the draws. All-zero weights draw index 0.
    """
    cdf = jnp.cumsum(jnp.maximum(weights, 0).astype(jnp.float32))
    u = jax.random.uniform(key, (num, 3), dtype=jnp.float32) * cdf[-1]
    return jnp.minimum(jnp.searchsorted(cdf, u, side="right"), weights.shape[0] - 1).astype(jnp.int32)


def _inlier_fn(p_src, p_trg, valid, threshold, threshold_space, calib):
    """Returns `inliers(T_ts (4, 4)) -> (N,) bool` for the chosen error space.

    Coordinates are kept as separate (N,) arrays: vmapped over a chunk of hypotheses this becomes
    plain (K, N) elementwise arithmetic, several times faster on CPUs than (K, N, 3) matmuls.
    """
    thr2 = jnp.square(jnp.asarray(threshold, dtype=p_src.dtype))
    src = tuple(p_src[:, i] for i in range(3))

    def transformed(T_ts):
        return tuple(T_ts[i, 0] * src[0] + T_ts[i, 1] * src[1] + T_ts[i, 2] * src[2] + T_ts[i, 3] for i in range(3))

    if threshold_space == "metric":
        reference = tuple(p_trg[:, i] for i in range(3))
    else:
        safe_trg = jnp.where(valid[:, None], p_trg, jnp.ones_like(p_trg))
        reference = project_components(*(safe_trg[:, i] for i in range(3)), intrinsics(calib))

    def inliers(T_ts):
        x, y, z = transformed(T_ts)
        ok = valid
        if threshold_space == "stereo":
            # Points that land behind the camera have no projection; keep the division finite.
            ok = ok & (z > 0)
            x, y, z = project_components(x, y, jnp.where(z > 0, z, jnp.ones_like(z)), intrinsics(calib))
        err2 = sum(jnp.square(a - b) for a, b in zip((x, y, z), reference))
        return ok & (err2 < thr2)

    return inliers


def ransac_pose(
    p_src: jax.Array,
    p_trg: jax.Array,
    weights: jax.Array,
    valid: jax.Array,
    key: jax.Array,
    *,
    num_hypotheses: int = 256,
    chunk_size: int = 64,
    threshold: float | jax.Array | None = None,
    threshold_space: str = "metric",
    calib: Any = None,
    min_inliers: int = 6,
    refit: bool = True,
    rescore: bool = False,
    guided: float = 0.0,
    max_translation: float = 0.0,
    max_rotation_deg: float = 0.0,
) -> PoseEstimate:
    """Robust pose of 3-D correspondences: RANSAC on minimal sets, weighted SVD refit on the inliers.

    Hypotheses come from `num_hypotheses` minimal sets of three distinct valid correspondences (pose by
    `kabsch_three_points`; near-collinear sets are rejected). They are scored in chunks of `chunk_size`
    (`lax.scan` over chunks, `vmap` inside one) by inlier count, ties broken by the inliers' weight sum.
    The best hypothesis's inliers are refit with `weighted_kabsch` (weights × inlier mask); the refit is
    the only differentiable path to the inputs (hypothesis search is under stop_gradient). The returned
    inlier mask is that of the best hypothesis, i.e. the set the refit used.

    Args:
      p_src, p_trg: (N, 3) source / target points, camera frames (metres).
      weights: (N,) non-negative correspondence weights.
      valid: (N,) bool; invalid (or non-finite) correspondences are never sampled nor inliers.
      key: PRNG key; the result is a deterministic function of the inputs and the key.
      num_hypotheses, chunk_size: hypothesis count and how many are scored at once (static).
      threshold: inlier threshold; metres for 'metric' (‖T p_src − p_trg‖), pixels for 'stereo'
        (‖g(T p_src) − g(p_trg)‖ over (u, v, d)); None picks DEFAULT_THRESHOLDS[threshold_space].
      threshold_space: 'metric' or 'stereo' (static).
      calib: stereo intrinsics (`StereoCamera`, `StereoCalibration`, ...), required for 'stereo'.
      min_inliers: success needs at least this many inliers (static).
      refit: refit on the inliers (True) or return the best minimal-set pose (False).
      rescore: after the refit, take the inliers of the refit pose (a minimal-set pose is noisy, so
        its inlier set misses good points and keeps loose ones) and refit once more on them; the
        returned inliers are then that second set. Needs `refit`.
      guided: share of the minimal sets (static, in [0, 1]) whose points are drawn with probability
        ∝ weight instead of uniformly: at inlier ratios of a few per cent uniform sets rarely hold
        three inliers (0.05³ · 2048 ≈ 0.26 all-inlier sets), while the weights (match similarity ×
        scores) favour the right matches. The uniform rest keeps the search whole when they do not.
      max_translation, max_rotation_deg: a prior bound (static; 0 = none): hypotheses that move the
        source by more than this many metres, or rotate it by more than this many degrees, are not
        scored, and a final pose beyond the bound is no success. Teach & repeat knows the live camera
        is near its map keyframe; with few inliers, a blunder far from it is otherwise the consensus.
    Returns:
      PoseEstimate. With fewer than three valid correspondences, or no well-shaped minimal set:
      identity, no inliers, success False.
    """
    if threshold_space not in DEFAULT_THRESHOLDS:
        raise ValueError(f"threshold_space must be 'metric' or 'stereo', got {threshold_space!r}")
    if threshold_space == "stereo" and calib is None:
        raise ValueError("threshold_space='stereo' needs calib (stereo intrinsics)")
    if num_hypotheses < 1 or chunk_size < 1:
        raise ValueError(f"num_hypotheses and chunk_size must be positive, got {num_hypotheses}, {chunk_size}")
    if not 0.0 <= float(guided) <= 1.0:
        raise ValueError(f"guided must be in [0, 1], got {guided}")
    if not (max_translation >= 0 and max_rotation_deg >= 0):
        raise ValueError(f"max_translation and max_rotation_deg must be >= 0 (0 = no bound), got "
                         f"{max_translation}, {max_rotation_deg}")
    if calib is not None and not isinstance(calib, StereoCamera):
        calib = StereoCamera.from_calibration(calib)
    if threshold is None:
        threshold = DEFAULT_THRESHOLDS[threshold_space]
    return _ransac_pose(
        p_src, p_trg, weights, valid, key, threshold, calib, num_hypotheses=num_hypotheses,
        chunk_size=chunk_size, threshold_space=threshold_space, min_inliers=min_inliers, refit=refit,
        rescore=rescore, guided=float(guided), max_translation=float(max_translation),
        max_rotation_deg=float(max_rotation_deg),
    )


@functools.partial(
    jax.jit,
    static_argnames=("num_hypotheses", "chunk_size", "threshold_space", "min_inliers", "refit", "rescore", "guided",
                     "max_translation", "max_rotation_deg"),
)
def _ransac_pose(
    p_src, p_trg, weights, valid, key, threshold, calib, *, num_hypotheses, chunk_size, threshold_space,
    min_inliers, refit, rescore=False, guided=0.0, max_translation=0.0, max_rotation_deg=0.0,
) -> PoseEstimate:
    dtype = jnp.result_type(p_src, p_trg, jnp.float32)
    valid = (
        jnp.asarray(valid, dtype=bool)
        & jnp.all(jnp.isfinite(p_src), axis=-1)
        & jnp.all(jnp.isfinite(p_trg), axis=-1)
        & jnp.isfinite(weights)
    )
    p_src = jnp.where(valid[:, None], p_src, 0).astype(dtype)
    p_trg = jnp.where(valid[:, None], p_trg, 0).astype(dtype)
    weights = jnp.where(valid, weights, 0).astype(dtype)
    num_points = p_src.shape[0]

    # The search is discrete: only the refit below carries gradients.
    s_src, s_trg, s_weights = jax.lax.stop_gradient((p_src, p_trg, weights))
    inliers_of = _inlier_fn(s_src, s_trg, valid, threshold, threshold_space, calib)

    chunk_size = min(chunk_size, num_hypotheses)
    num_chunks = math.ceil(num_hypotheses / chunk_size)
    num_valid = jnp.sum(valid)
    valid_index = jnp.nonzero(valid, size=num_points, fill_value=0)[0]
    # Exactly num_hypotheses sets, so that the result does not depend on chunk_size. Their poses are
    # computed all at once: the closed form is cheap, and one batched call beats one per chunk.
    num_guided = int(round(guided * num_hypotheses))
    sets = valid_index[_sample_triples(key, num_valid, num_hypotheses - num_guided)]
    if num_guided:
        # Weighted draws over all points (invalid ones weigh 0), after the uniform ones.
        guided_sets = _sample_weighted_triples(jax.random.fold_in(key, 1), s_weights, num_guided)
        sets = jnp.concatenate([sets, guided_sets])
    T_hyps, usable = kabsch_three_points(s_src[sets], s_trg[sets])

    def within_bound(T):
        ok = jnp.ones(T.shape[:-2], bool)
        if max_translation > 0:
            ok &= jnp.linalg.norm(T[..., :3, 3], axis=-1) <= max_translation
        if max_rotation_deg > 0:
            ok &= rotation_angle(T) <= math.radians(max_rotation_deg)
        return ok

    usable &= within_bound(T_hyps)
    padding = num_chunks * chunk_size - num_hypotheses
    T_hyps = jnp.pad(T_hyps, ((0, padding), (0, 0), (0, 0)))
    usable = jnp.pad(usable, (0, padding))

    def score(T_ts):
        inl = inliers_of(T_ts)
        # One variadic reduction yields both figures without evaluating the residuals twice.
        return jax.lax.reduce(
            (inl.astype(jnp.int32), jnp.where(inl, s_weights, 0)),
            (jnp.array(0, jnp.int32), jnp.array(0, dtype)),
            lambda a, b: (a[0] + b[0], a[1] + b[1]),
            (0,),
        )

    def score_chunk(best, chunk):
        T_k, usable_k = chunk
        counts, wsums = jax.vmap(score)(T_k)
        counts = jnp.where(usable_k, counts, -1)
        wsums = jnp.where(usable_k, wsums, -jnp.inf)
        top = jnp.max(counts)
        k = jnp.argmax(jnp.where(counts == top, wsums, -jnp.inf))
        best_count, best_wsum, best_T = best
        better = (counts[k] > best_count) | ((counts[k] == best_count) & (wsums[k] > best_wsum))
        return (
            jnp.where(better, counts[k], best_count),
            jnp.where(better, wsums[k], best_wsum),
            jnp.where(better, T_k[k], best_T),
        ), None

    init = (jnp.array(-1, jnp.int32), jnp.array(-jnp.inf, dtype), jnp.eye(4, dtype=dtype))
    chunks = (T_hyps.reshape(num_chunks, chunk_size, 4, 4), usable.reshape(num_chunks, chunk_size))
    (best_count, _, T_hyp), _ = jax.lax.scan(score_chunk, init, chunks)

    found = (best_count >= 0) & (num_valid >= 3)
    inliers = inliers_of(T_hyp) & found
    num_inliers = jnp.sum(inliers, dtype=jnp.int32)
    T_ts = T_hyp
    def refit_on(inliers, T_fallback):
        refit_weights = weights * inliers
        T_refit = weighted_kabsch(p_src, p_trg, refit_weights)
        # All inliers may carry zero weight; the fallback pose is then the better answer.
        use_refit = (jnp.sum(refit_weights) > MIN_TOTAL_WEIGHT) & jnp.all(jnp.isfinite(T_refit))
        return jnp.where(use_refit, T_refit, T_fallback)

    if refit:
        T_ts = refit_on(inliers, T_hyp)
        if rescore:
            rescored = inliers_of(jax.lax.stop_gradient(T_ts)) & found
            # Keep the first set when the refit pose explains fewer points (a degenerate refit).
            better = jnp.sum(rescored) >= num_inliers
            inliers = jnp.where(better, rescored, inliers)
            num_inliers = jnp.sum(inliers, dtype=jnp.int32)
            T_ts = jnp.where(better, refit_on(inliers, T_ts), T_ts)
    T_ts = jnp.where(found, T_ts, jnp.eye(4, dtype=dtype))
    success = found & (num_inliers >= min_inliers) & jnp.all(jnp.isfinite(T_ts)) & within_bound(T_ts)
    return PoseEstimate(T_ts, inliers, num_inliers, success)
