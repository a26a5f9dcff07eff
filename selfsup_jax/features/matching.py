"""Descriptor matching: differentiable soft assignment over all target pixels, and a sparse matcher.

Soft assignment (paper eq. 1, SPEC §6): for each source descriptor d_s,

    q_hat = sum_j softmax_j(zncc(d_s, d_t^j) / tau) q_t^j      over all target pixels j.

The softmax runs over up to H * W = 196608 target pixels at 384x512, so the functions here stream the
targets in chunks with an online log-sum-exp (`lax.scan`, running max held without gradient, the body
rematerialised on the backward pass): memory is O(N * chunk_size) for the logits instead of O(N * M),
and the result is the same as the dense softmax up to float rounding. All functions handle one image
pair; vmap them over a batch.
"""

from __future__ import annotations

import math
from typing import Callable

import flax.struct
import jax
import jax.numpy as jnp

from selfsup_jax.features import descriptors as descriptors_lib
from selfsup_jax.features import sampling


def zncc(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Zero-normalised cross-correlation of normalised descriptors: (..., C), (..., C) -> (...).

    For zero-mean, unit-std descriptors (`descriptors.normalize_descriptors`) ZNCC is dot / C, in
    [-1, 1].
    """
    return jnp.sum(a.astype(jnp.float32) * b.astype(jnp.float32), axis=-1) / a.shape[-1]


def _streaming_soft_assign(
    src_desc: jnp.ndarray,
    chunks,
    chunk_fn: Callable,
    temperature: float,
) -> jnp.ndarray:
    """Online-softmax weighted mean of target coordinates.

    Args:
      src_desc: (N, C) normalised descriptors.
      chunks: pytree with a leading axis over chunks, scanned over.
      chunk_fn: one element of `chunks` -> (desc (K, C), coords (K, 2), valid (K,) bool).
      temperature: softmax temperature tau on ZNCC.

    Returns:
      (N, 2) float32; (0, 0) for a source whose targets are all invalid.
    """
    num_src, channels = src_desc.shape
    # Folding 1 / (C * tau) into the source descriptors makes the chunk logits one matmul.
    src = src_desc.astype(jnp.float32) / (channels * temperature)
    # A finite floor for the running max: a fully invalid chunk then gives exp(-inf - floor) = 0
    # instead of exp(-inf + inf) = NaN.
    floor = jnp.float32(-1e30)

    @jax.checkpoint
    def body(carry, chunk):
        running_max, total, weighted = carry
        desc, coords, valid = chunk_fn(chunk)
        logits = jnp.dot(src, desc.astype(jnp.float32).T)
        logits = jnp.where(valid[None, :], logits, -jnp.inf)
        # The result does not depend on the shift, so it carries no gradient.
        new_max = jax.lax.stop_gradient(jnp.maximum(running_max, logits.max(axis=-1)))
        weights = jnp.exp(logits - new_max[:, None])
        rescale = jnp.exp(running_max - new_max)
        total = total * rescale + weights.sum(axis=-1)
        weighted = weighted * rescale[:, None] + jnp.dot(weights, coords.astype(jnp.float32))
        return (new_max, total, weighted), None

    init = (
        jnp.full((num_src,), floor),
        jnp.zeros((num_src,), jnp.float32),
        jnp.zeros((num_src, 2), jnp.float32),
    )
    (_, total, weighted), _ = jax.lax.scan(body, init, chunks)
    return weighted / jnp.where(total > 0, total, 1.0)[:, None]


def soft_assign(
    src_desc: jnp.ndarray,
    trg_desc: jnp.ndarray,
    trg_coords: jnp.ndarray | None = None,
    temperature: float = 0.01,
    chunk_size: int = 4096,
    trg_valid: jnp.ndarray | None = None,
) -> jnp.ndarray:
    """Soft-assigned target points for source descriptors, from precomputed target descriptors.

    Args:
      src_desc: (N, C) normalised source descriptors.
      trg_desc: (M, C) normalised target descriptors, or a map (H, W, C).
      trg_coords: (M, 2) float (u, v) pixels of the targets; for a map, defaults to its pixel centres
        (pass `descriptors.dense_descriptors`' uv for a strided map).
      temperature: tau in softmax(zncc / tau).
      chunk_size: target descriptors per scan step (memory ~ N * chunk_size floats).
      trg_valid: optional (M,) (or (H, W) for a map) bool, targets that may be matched.

    Returns:
      (N, 2) float32 (u, v) pixels, differentiable in src_desc, trg_desc and trg_coords.
    """
    if trg_desc.ndim == 3:
        height, width, _ = trg_desc.shape
        if trg_coords is None:
            v, u = jnp.meshgrid(
                jnp.arange(height, dtype=jnp.float32), jnp.arange(width, dtype=jnp.float32), indexing="ij"
            )
            trg_coords = jnp.stack([u, v], axis=-1)
        trg_desc = trg_desc.reshape(height * width, -1)
        trg_coords = trg_coords.reshape(height * width, 2)
    elif trg_coords is None:
        raise ValueError(f"soft_assign: trg_coords is required for flat target descriptors {trg_desc.shape}")
    num_trg, channels = trg_desc.shape
    if src_desc.ndim != 2 or src_desc.shape[1] != channels:
        raise ValueError(
            f"soft_assign: src_desc must be (N, {channels}) to match trg_desc, got {src_desc.shape}"
        )
    if trg_coords.shape != (num_trg, 2):
        raise ValueError(f"soft_assign: trg_coords must be ({num_trg}, 2), got {trg_coords.shape}")
    valid = jnp.ones((num_trg,), bool) if trg_valid is None else trg_valid.reshape(num_trg).astype(bool)
    chunk = max(1, min(chunk_size, num_trg))
    num_chunks = math.ceil(num_trg / chunk)
    pad = num_chunks * chunk - num_trg
    chunks = (
        jnp.pad(trg_desc, ((0, pad), (0, 0))).reshape(num_chunks, chunk, channels),
        jnp.pad(trg_coords, ((0, pad), (0, 0))).reshape(num_chunks, chunk, 2),
        jnp.pad(valid, (0, pad)).reshape(num_chunks, chunk),
    )
    return _streaming_soft_assign(src_desc, chunks, lambda c: c, temperature)


def soft_assign_maps(
    src_desc: jnp.ndarray,
    trg_descriptor_maps,
    temperature: float = 0.01,
    chunk_size: int = 4096,
    stride: int = 1,
    eps: float = 1e-6,
) -> jnp.ndarray:
    """Soft assignment over the target's descriptor grid, built chunk by chunk from the block maps.

    Equal to `soft_assign(src_desc, *dense_descriptors(trg_descriptor_maps, stride))` without ever
    holding the dense (H / s) x (W / s) x C target map: each scan step builds the descriptors of a few
    grid rows (about chunk_size points) from the encoder block maps. At 384x512, width 1, N = 768
    sources and chunk_size 4096 the working set is a few tens of MB besides the block maps.

    Args:
      src_desc: (N, C) normalised source descriptors.
      trg_descriptor_maps: target encoder block maps (H / s_b, W / s_b, C_b) (`NetOutput.descriptor_maps`
        of one image).
      temperature: tau in softmax(zncc / tau).
      chunk_size: approximate number of target points per scan step (whole grid rows, at least one).
      stride: target grid stride in pixels; 1 = every pixel (the paper).
      eps: descriptor normalisation guard.

    Returns:
      (N, 2) float32 (u, v) pixels, differentiable in src_desc and the block maps.
    """
    image_hw = trg_descriptor_maps[0].shape[:2]
    rows, cols = descriptors_lib.grid_coordinates(image_hw, stride)
    num_rows, num_cols = rows.shape[0], cols.shape[0]
    rows_per_chunk = max(1, min(num_rows, chunk_size // num_cols))
    num_chunks = math.ceil(num_rows / rows_per_chunk)
    pad = num_chunks * rows_per_chunk - num_rows
    chunks = (
        jnp.pad(rows, (0, pad), mode="edge").reshape(num_chunks, rows_per_chunk),
        jnp.pad(jnp.ones((num_rows,), bool), (0, pad)).reshape(num_chunks, rows_per_chunk),
    )

    def chunk_fn(chunk):
        chunk_rows, row_valid = chunk
        desc = descriptors_lib.descriptors_on_grid(trg_descriptor_maps, chunk_rows, cols, eps)
        u, v = jnp.meshgrid(cols, chunk_rows, indexing="xy")
        coords = jnp.stack([u, v], axis=-1).reshape(-1, 2)
        valid = jnp.repeat(row_valid, num_cols)
        return desc.reshape(-1, desc.shape[-1]), coords, valid

    return _streaming_soft_assign(src_desc, chunks, chunk_fn, temperature)


@flax.struct.dataclass
class SoftMatch:
    """Soft matches of N source keypoints in a target image.

    Attributes:
      uv: (N, 2) float32, soft-assigned target points (u, v) pixels.
      descriptors: (N, C) float32, normalised target descriptors bilinearly sampled at uv.
      scores: (N,) float32, target scores bilinearly sampled at uv.
    """

    uv: jnp.ndarray
    descriptors: jnp.ndarray
    scores: jnp.ndarray


def soft_match(
    src_desc: jnp.ndarray,
    trg_descriptor_maps,
    trg_scores: jnp.ndarray,
    temperature: float = 0.01,
    chunk_size: int = 4096,
    stride: int = 1,
    eps: float = 1e-6,
) -> SoftMatch:
    """`soft_assign_maps`, then the target descriptor and score at each soft-assigned point.

    Args:
      src_desc: (N, C) normalised source descriptors.
      trg_descriptor_maps: target block maps of one image (see `soft_assign_maps`).
      trg_scores: (H, W) target score map.
      temperature, chunk_size, stride, eps: as in `soft_assign_maps`.
    """
    uv = soft_assign_maps(src_desc, trg_descriptor_maps, temperature, chunk_size, stride, eps)
    return SoftMatch(
        uv=uv,
        descriptors=descriptors_lib.sample_descriptors(trg_descriptor_maps, uv, eps),
        scores=sampling.bilinear_sample(trg_scores, uv),
    )


def mutual_nearest_neighbours(
    desc_a: jnp.ndarray,
    desc_b: jnp.ndarray,
    threshold: float,
    valid_a: jnp.ndarray | None = None,
    valid_b: jnp.ndarray | None = None,
):
    """Sparse matcher: mutual nearest neighbours on ZNCC with a minimum similarity.

    a_i and b_j match when b_j is a_i's most similar valid descriptor, a_i is b_j's, and
    zncc(a_i, b_j) >= threshold.

    Args:
      desc_a: (N, C) normalised descriptors; desc_b: (M, C).
      threshold: minimum ZNCC in [-1, 1].
      valid_a: optional (N,) bool; valid_b: optional (M,) bool. Invalid descriptors never match.

    Returns:
      idx: (N,) int32, index into desc_b of a_i's match, -1 for none.
      similarity: (N,) float32, ZNCC of a_i with its nearest valid b (-1 where b has none valid).
    """
    if desc_a.ndim != 2 or desc_b.ndim != 2 or desc_a.shape[1] != desc_b.shape[1]:
        raise ValueError(
            f"mutual_nearest_neighbours: descriptors must be (N, C) and (M, C), got {desc_a.shape} "
            f"and {desc_b.shape}"
        )
    valid_a = jnp.ones(desc_a.shape[:1], bool) if valid_a is None else valid_a.astype(bool)
    valid_b = jnp.ones(desc_b.shape[:1], bool) if valid_b is None else valid_b.astype(bool)
    similarity = jnp.dot(desc_a.astype(jnp.float32), desc_b.astype(jnp.float32).T) / desc_a.shape[1]
    pair_valid = valid_a[:, None] & valid_b[None, :]
    # Below any attainable ZNCC, so an invalid pair is never a nearest neighbour.
    masked = jnp.where(pair_valid, similarity, -2.0)
    best_b = masked.argmax(axis=1)
    best_a = masked.argmax(axis=0)
    best_similarity = jnp.take_along_axis(masked, best_b[:, None], axis=1)[:, 0]
    mutual = best_a[best_b] == jnp.arange(desc_a.shape[0])
    matched = mutual & (best_similarity >= threshold) & (best_similarity > -2.0)
    idx = jnp.where(matched, best_b, -1).astype(jnp.int32)
    return idx, jnp.maximum(best_similarity, -1.0)
