"""SeqSLAM sequence matching (Milford & Wyeth, ICRA 2012) with OpenSeqSLAM's defaults, in JAX.

Reference frames index rows ``i`` (``Nr``), query frames index columns ``j`` (``Nq``) of every matrix.

1. :func:`difference_matrix` — ``D[i, j]`` = mean absolute difference of the preprocessed images.
2. :func:`enhance_contrast` — ``D[i, j]`` is z-scored against the rows ``max(0, i - R//2)`` ..
   ``min(Nr - 1, i + R//2)`` (inclusive, so up to R + 1 rows for even R, as OpenSeqSLAM's
   ``D(a:b, :)``) of its column, with the sample std (divisor n - 1, MATLAB's ``std``). A window
   whose std is below 1e-5 of its mean (constant up to rounding) gives 0. Then, as OpenSeqSLAM,
   the global minimum is subtracted so that every enhanced value is >= 0 (this keeps the
   uniqueness ratio meaningful).
3. :func:`sequence_scores` — for query ``j`` and reference ``i`` the score is the minimum over
   velocities ``v`` of ``sum_k E[i + round(v k), j + k]`` for ``k = -ds//2 .. ds//2``. The window
   is symmetric about the query: for even ``ds`` it holds ``ds + 1`` frames (OpenSeqSLAM sums
   ``ds + 1`` frames too, anchored at the window start), for odd ``ds`` exactly ``ds``. ``round``
   is to the nearest row with exact decimal halves away from zero, so every line is symmetric
   about ``(i, j)``. A line that leaves the reference range scores +inf (OpenSeqSLAM pads an inf
   row at the end for the same purpose); a query without a full window (the first and last
   ``ds//2`` queries) scores +inf for every reference. The velocity set is given explicitly and
   does not change with ``ds`` (OpenSeqSLAM derives it from whole-row moves ``vmin ds .. vmax ds``,
   e.g. 9 velocities for ds = 20); the reported match is the line's centre row ``i`` (OpenSeqSLAM
   reports the line's start row + ds/2, the centre only for v = 1).
4. :func:`select_matches` — best reference per query and the uniqueness ratio
   ``best / (best score among references more than rwindow rows from the best)``. OpenSeqSLAM
   excludes only ``rwindow / 2`` rows on each side; this project excludes ``rwindow``.

Memory stays bounded: every stage walks the reference axis in blocks of ``block_size`` rows
(``lax.fori_loop`` / ``lax.scan``, ``vmap`` inside a block); nothing of size ``(Nr, Nq, P)`` or
``(Nr, Nq, V)`` exists. :func:`seqslam_preprocessed` with ``return_enhanced=False`` keeps ``D`` as
the only full-size matrix: enhancement is recomputed per block from ``D`` and the selection is a
running reduction over blocks.

No NaN can come out: flat patches, constant windows and all-equal scores are guarded.
Unmatched queries have ``matches == -1`` and ``ratios == +inf``; if every other candidate is +inf
the ratio is 0 (nothing competes), and if the competitor scores 0 (all scores equal 0) it is 1.
"""

import functools
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from selfsup_jax.place_recognition.preprocess import preprocess

DEFAULT_VELOCITIES = (0.8, 0.9, 1.0, 1.1, 1.2)
_CONSTANT_RELATIVE_STD = 1e-5
_CONSTANT_ABSOLUTE_STD = 1e-30
# v * k is computed in binary floating point; this nudge makes exact decimal halves (0.9 * 5 = 4.5)
# round away from zero whichever way the product's last bit fell.
_HALF_NUDGE = 1e-9
# Pixels per step of the difference matrix (one 8x8 patch), and its reference rows per block
# inside seqslam (see difference_matrix).
_PIXEL_CHUNK = 64
_DIFFERENCE_BLOCK = 128


class SeqSLAMResult(NamedTuple):
    """SeqSLAM output.

    matches: (Nq,) int32, best reference row per query, -1 where the query has no full window
      (or no line fits in the reference range).
    ratios: (Nq,) float32, best / best outside +-rwindow rows (lower = more distinctive), +inf
      where unmatched.
    difference: (Nr, Nq) float32, the difference matrix D.
    enhanced: (Nr, Nq) float32 contrast-enhanced D, or None when not requested.
    """

    matches: jax.Array
    ratios: jax.Array
    difference: jax.Array
    enhanced: jax.Array | None


def line_offsets(ds: int = 10, velocities: Sequence[float] = DEFAULT_VELOCITIES) -> np.ndarray:
    """Reference-row offsets of the search lines.

    Returns: (V, 2 * (ds // 2) + 1) int32; entry ``[v, k + ds // 2]`` is ``round(velocities[v] * k)``
    for ``k = -ds // 2 .. ds // 2`` (nearest integer, exact decimal halves away from zero).
    """
    if not isinstance(ds, (int, np.integer)) or ds < 1:
        raise ValueError(f"ds must be a positive integer, got {ds!r}")
    v = np.asarray(velocities, np.float64).reshape(-1)
    if v.size == 0 or not np.all(np.isfinite(v)):
        raise ValueError(f"velocities must be a non-empty list of finite numbers, got {velocities!r}")
    half = ds // 2
    x = v[:, None] * np.arange(-half, half + 1)[None, :]
    return (np.sign(x) * np.floor(np.abs(x) + 0.5 + _HALF_NUDGE)).astype(np.int32)


def _check_positive(name: str, value, minimum: int = 1) -> None:
    if not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")


def _check_pair(reference, query) -> None:
    for name, x in (("reference", reference), ("query", query)):
        if x.ndim not in (2, 3):
            raise ValueError(f"{name} must be (N, H, W) or (N, P) preprocessed images, got shape {x.shape}")
        if x.shape[0] == 0:
            raise ValueError(f"{name} has no frames (shape {x.shape})")
    if reference.shape[1:] != query.shape[1:]:
        raise ValueError(
            f"reference and query images differ in size: reference shape {reference.shape}, "
            f"query shape {query.shape}")


def _take_rows(x: jax.Array, start, count: int) -> tuple[jax.Array, jax.Array]:
    """Rows ``start .. start + count - 1`` of ``x`` (clamped copies outside) and their validity."""
    idx = start + jnp.arange(count)
    valid = (idx >= 0) & (idx < x.shape[0])
    return jnp.take(x, jnp.clip(idx, 0, x.shape[0] - 1), axis=0), valid


def _fill_blocks(shape: tuple[int, int], block_shape: tuple[int, int], block_fn) -> jax.Array:
    """(rows, cols) float32 built from ``block_fn(r0, c0) -> block_shape`` (the block at r0, c0).

    Last blocks are moved back to end at the matrix edge (recomputing a few entries) rather than
    padded, so the only full-size buffer is the output, updated in place.
    """
    (n_rows, n_cols), (block, tile) = shape, block_shape
    n_tiles = -(-n_cols // tile)

    def body(b, out):
        r0 = jnp.minimum((b // n_tiles) * block, n_rows - block)
        c0 = jnp.minimum((b % n_tiles) * tile, n_cols - tile)
        return lax.dynamic_update_slice(out, block_fn(r0, c0), (r0, c0))

    return lax.fori_loop(0, -(-n_rows // block) * n_tiles, body, jnp.zeros(shape, jnp.float32))


def _fill_rows(n_rows: int, n_cols: int, block: int, rows_fn) -> jax.Array:
    """(n_rows, n_cols) float32 from ``rows_fn(start) -> (block, n_cols)``, rows start .. start + block - 1."""
    return _fill_blocks((n_rows, n_cols), (block, n_cols), lambda r0, c0: rows_fn(r0))


def _blocked_min(n_rows: int, block: int, rows_fn) -> jax.Array:
    """Minimum over all rows of ``rows_fn(start) -> (block, n_cols)``, block by block."""
    def body(b, acc):
        return jnp.minimum(acc, rows_fn(jnp.minimum(b * block, n_rows - block)).min())

    return lax.fori_loop(0, -(-n_rows // block), body, jnp.float32(jnp.inf))


@functools.partial(jax.jit, static_argnames=("block_size", "query_tile"))
def difference_matrix(
    reference: jax.Array, query: jax.Array, block_size: int = 128, query_tile: int = 512
) -> jax.Array:
    """Mean absolute difference between every reference and query image.

    Args:
      reference: (Nr, H, W) or (Nr, P) float, preprocessed images.
      query: (Nq, H, W) or (Nq, P) float, same image size as ``reference``.
      block_size: reference rows per block.
      query_tile: query columns per block. Each (block_size x query_tile) piece is computed 64
        pixels at a time; with the defaults the tile's 64-pixel query slice (128 KiB) and the
        running sums (256 KiB) stay in L2 cache.
    Returns:
      (Nr, Nq) float32, ``D[i, j] = mean_p |reference[i, p] - query[j, p]|``.
    """
    _check_pair(reference, query)
    _check_positive("block_size", block_size)
    _check_positive("query_tile", query_tile)
    n_ref, n_query = reference.shape[0], query.shape[0]
    ref = reference.reshape(n_ref, -1).astype(jnp.float32)
    n_pixels = ref.shape[1]
    chunk = min(_PIXEL_CHUNK, n_pixels)
    # Zero pixels appended to both sides add |0 - 0| = 0 to every sum.
    pad = -n_pixels % chunk
    ref = jnp.pad(ref, ((0, 0), (0, pad)))
    query_t = jnp.pad(query.reshape(n_query, -1).astype(jnp.float32), ((0, 0), (0, pad))).T
    block, tile = min(block_size, n_ref), min(query_tile, n_query)

    def tile_values(r0, c0):
        def one_reference(r):
            def step(c, total):
                r_chunk = lax.dynamic_slice_in_dim(r, c * chunk, chunk)
                q_chunk = lax.dynamic_slice(query_t, (c * chunk, c0), (chunk, tile))
                # A sum of broadcast rows, not a reduce over pixels: this elementwise fusion
                # vectorises over the contiguous query axis, a float reduce on CPU does not.
                return total + sum(jnp.abs(q_chunk[k] - r_chunk[k]) for k in range(chunk))

            return lax.fori_loop(0, ref.shape[1] // chunk, step, jnp.zeros((tile,), jnp.float32)) / n_pixels

        return jax.vmap(one_reference)(lax.dynamic_slice_in_dim(ref, r0, block))

    return _fill_blocks((n_ref, n_query), (block, tile), tile_values)


def _window_zscore(d_rows: jax.Array, valid: jax.Array, half: int) -> jax.Array:
    """Local contrast enhancement of the inner rows of a slab (before the global shift).

    Args:
      d_rows: (L + 2 half, Nq) consecutive rows of D (rows outside D may hold anything).
      valid: (L + 2 half,) bool, whether each row lies inside D.
    Returns:
      (L, Nq) z-scores of rows ``half .. half + L - 1`` against their valid neighbours within
      ``+-half`` rows (sample std; a constant window gives 0).
    """
    length = d_rows.shape[0] - 2 * half
    taps = range(2 * half + 1)
    weight = valid.astype(jnp.float32)[:, None]
    masked = jnp.where(valid[:, None], d_rows, 0.0)
    count = sum(weight[k:k + length] for k in taps)
    mean = sum(masked[k:k + length] for k in taps) / jnp.maximum(count, 1.0)
    # Second pass about the window mean rather than E[x^2] - E[x]^2: no cancellation, so a
    # constant window has a std at rounding level and the guard below catches it.
    squares = sum(weight[k:k + length] * jnp.square(masked[k:k + length] - mean) for k in taps)
    std = jnp.sqrt(squares / jnp.maximum(count - 1.0, 1.0))
    contrast = std > _CONSTANT_RELATIVE_STD * jnp.abs(mean) + _CONSTANT_ABSOLUTE_STD
    centre = d_rows[half:half + length]
    return jnp.where(contrast, (centre - mean) / jnp.where(contrast, std, 1.0), 0.0)


def _zscore_rows(difference: jax.Array, half: int, start, count: int) -> tuple[jax.Array, jax.Array]:
    """Unshifted enhanced rows ``start .. start + count - 1`` and their validity."""
    rows, valid = _take_rows(difference, start - half, count + 2 * half)
    return _window_zscore(rows, valid, half), valid[half:half + count]


def _zscore_min(difference: jax.Array, half: int, block: int) -> jax.Array:
    return _blocked_min(difference.shape[0], block, lambda s: _zscore_rows(difference, half, s, block)[0])


@functools.partial(jax.jit, static_argnames=("window", "block_size"))
def enhance_contrast(difference: jax.Array, window: int = 10, block_size: int = 256) -> jax.Array:
    """OpenSeqSLAM local contrast enhancement along the reference axis.

    Args:
      difference: (Nr, Nq) float, the difference matrix.
      window: R; row i is z-scored against rows ``max(0, i - R//2) .. min(Nr - 1, i + R//2)``.
      block_size: reference rows per block.
    Returns:
      (Nr, Nq) float32, z-scores minus their global minimum (so the minimum is 0).
    """
    _check_positive("window", window, minimum=0)
    _check_positive("block_size", block_size)
    n_ref, n_query = difference.shape
    difference = difference.astype(jnp.float32)
    half, block = window // 2, min(block_size, n_ref)
    z_min = _zscore_min(difference, half, block)
    return _fill_rows(n_ref, n_query, block, lambda s: _zscore_rows(difference, half, s, block)[0] - z_min)


def _line_scores(slab: jax.Array, offsets: tuple[tuple[int, ...], ...], margin: int, half: int) -> jax.Array:
    """Sequence scores of a block of references from a padded slab of enhanced values.

    Args:
      slab: (B + 2 margin, Nq + 2 half) enhanced rows ``t - margin .. t + B + margin - 1`` and
        columns ``-half .. Nq + half - 1``, +inf outside the matrix.
      offsets: (V, 2 half + 1) line offsets (see :func:`line_offsets`), |offset| <= margin.
    Returns:
      (B, Nq) float32, minimum over lines of the summed enhanced values (+inf where none fits).
    """
    block = slab.shape[0] - 2 * margin
    n_query = slab.shape[1] - 2 * half
    best = None
    for row in offsets:
        total = sum(
            slab[margin + o:margin + o + block, half + k:half + k + n_query]
            for k, o in zip(range(-half, half + 1), row))
        best = total if best is None else jnp.minimum(best, total)
    return best


def _scores_from_slabs(slab_fn, offsets, half: int, block: int, margin: int):
    """``scores(start) -> (block, Nq)`` from ``slab_fn(start) -> (block + 2 margin, Nq)``."""
    def scores(start):
        slab = jnp.pad(slab_fn(start), ((0, 0), (half, half)), constant_values=jnp.inf)
        # Materialise the slab: fused into the line sums, its computation (a gather, or the
        # z-scores rebuilt from D) would be repeated for each of the V x (2 half + 1) reads.
        return _line_scores(lax.optimization_barrier(slab), offsets, margin, half)

    return scores


def _enhanced_slab(enhanced: jax.Array, margin: int, block: int):
    def slab(start):
        rows, valid = _take_rows(enhanced, start - margin, block + 2 * margin)
        return jnp.where(valid[:, None], rows, jnp.inf)

    return slab


def _normalise_offsets(ds: int, velocities) -> tuple[tuple[tuple[int, ...], ...], int]:
    """Distinct line offsets as a hashable tuple and the largest |offset| (rows of slab margin)."""
    offsets = np.unique(line_offsets(ds, velocities), axis=0)
    return tuple(tuple(int(o) for o in row) for row in offsets), int(np.abs(offsets).max())


@functools.partial(jax.jit, static_argnames=("offsets", "block_size"))
def _sequence_scores(enhanced, offsets, block_size):
    n_ref, n_query = enhanced.shape
    half = (len(offsets[0]) - 1) // 2
    margin = max(abs(o) for row in offsets for o in row)
    block = min(block_size, n_ref)
    scores = _scores_from_slabs(_enhanced_slab(enhanced.astype(jnp.float32), margin, block), offsets, half, block, margin)
    return _fill_rows(n_ref, n_query, block, scores)


def sequence_scores(
    enhanced: jax.Array,
    ds: int = 10,
    velocities: Sequence[float] = DEFAULT_VELOCITIES,
    block_size: int = 256,
) -> jax.Array:
    """Sequence search scores along straight lines through every (reference, query) cell.

    Args:
      enhanced: (Nr, Nq) float, the contrast-enhanced difference matrix (>= 0).
      ds: sequence length; the window is queries ``j - ds//2 .. j + ds//2``.
      velocities: (V,) reference rows per query frame.
      block_size: reference rows per block.
    Returns:
      (Nr, Nq) float32, ``min_v sum_k enhanced[i + round(v k), j + k]``; +inf where no line fits
      in the reference range or the query lacks a full window.
    """
    _check_positive("block_size", block_size)
    if enhanced.ndim != 2 or 0 in enhanced.shape:
        raise ValueError(f"enhanced must be a non-empty (Nr, Nq) matrix, got shape {enhanced.shape}")
    offsets, _ = _normalise_offsets(ds, velocities)
    return _sequence_scores(jnp.asarray(enhanced), offsets, block_size)


def _select_blocks(n_ref: int, n_query: int, block: int, rwindow: int, scores_fn):
    """Best row per column and the best row outside +-rwindow of it, in one pass over row blocks.

    ``scores_fn(start) -> (block, n_query)`` gives rows ``start ..`` and must be +inf for rows
    ``>= n_ref``. The carry holds, per column: the best score and row so far, ``second`` = best
    score more than rwindow rows from that row, ``before`` = best score of rows older than the
    last rwindow, and those last rwindow rows (``halo``). When a new block brings a new best row
    b, every older row outside b's window is in ``before`` or ``halo``, so ``second`` stays exact.
    """
    def step(carry, b):
        best, best_row, second, before, halo = carry
        start = b * block
        scores = scores_fn(start)
        block_best = scores.min(axis=0)
        block_row = start + jnp.argmin(scores, axis=0).astype(jnp.int32)
        new = block_best < best
        best = jnp.where(new, block_best, best)
        best_row = jnp.where(new, block_row, best_row)
        recent = jnp.concatenate([halo, scores], axis=0)
        rows = start - rwindow + jnp.arange(rwindow + block)
        outside = jnp.abs(rows[:, None] - best_row[None, :]) > rwindow
        second = jnp.minimum(jnp.where(new, before, second), jnp.where(outside, recent, jnp.inf).min(axis=0))
        before = jnp.minimum(before, recent[:block].min(axis=0))
        return (best, best_row, second, before, recent[block:]), None

    inf = jnp.full((n_query,), jnp.inf, jnp.float32)
    init = (inf, jnp.full((n_query,), -1, jnp.int32), inf, inf, jnp.full((rwindow, n_query), jnp.inf, jnp.float32))
    (best, best_row, second, _, _), _ = lax.scan(step, init, jnp.arange(-(-n_ref // block)))
    matched = jnp.isfinite(best)
    matches = jnp.where(matched, best_row, -1)
    ratios = jnp.where(matched, jnp.where(second > 0, best / jnp.where(second > 0, second, 1.0), 1.0), jnp.inf)
    return matches, ratios.astype(jnp.float32)


def _mask_rows(scores_fn, n_ref: int, block: int):
    def masked(start):
        inside = (start + jnp.arange(block)) < n_ref
        return jnp.where(inside[:, None], scores_fn(start), jnp.inf)

    return masked


@functools.partial(jax.jit, static_argnames=("rwindow", "block_size"))
def select_matches(scores: jax.Array, rwindow: int = 10, block_size: int = 256) -> tuple[jax.Array, jax.Array]:
    """Best reference per query and its uniqueness ratio.

    Args:
      scores: (Nr, Nq) float, sequence scores (>= 0, +inf = no line).
      rwindow: rows on each side of the best excluded from the competitor search.
      block_size: reference rows per block.
    Returns:
      matches: (Nq,) int32 best row (first on ties), -1 where every score is +inf.
      ratios: (Nq,) float32 best / min over rows with ``|i - best| > rwindow`` (0 if no finite
        competitor, 1 if the competitor is 0, +inf where unmatched).
    """
    _check_positive("rwindow", rwindow, minimum=0)
    _check_positive("block_size", block_size)
    n_ref, n_query = scores.shape
    scores = scores.astype(jnp.float32)
    block = min(block_size, n_ref)
    rows = lambda start: _take_rows(scores, start, block)[0]
    return _select_blocks(n_ref, n_query, block, rwindow, _mask_rows(rows, n_ref, block))


@functools.partial(
    jax.jit, static_argnames=("offsets", "half_window", "rwindow", "block_size", "return_enhanced"))
def _seqslam(reference, query, offsets, half_window, rwindow, block_size, return_enhanced):
    difference = difference_matrix(reference, query, min(block_size, _DIFFERENCE_BLOCK))
    n_ref, n_query = difference.shape
    half = (len(offsets[0]) - 1) // 2
    margin = max(abs(o) for row in offsets for o in row)
    block = min(block_size, n_ref)
    if return_enhanced:
        enhanced = enhance_contrast(difference, 2 * half_window, block_size)
        slab = _enhanced_slab(enhanced, margin, block)
    else:
        # Enhanced rows are rebuilt per block from D so no second full-size matrix exists.
        enhanced = None
        z_min = _zscore_min(difference, half_window, block)

        def slab(start):
            z, valid = _zscore_rows(difference, half_window, start - margin, block + 2 * margin)
            return jnp.where(valid[:, None], z - z_min, jnp.inf)

    scores = _mask_rows(_scores_from_slabs(slab, offsets, half, block, margin), n_ref, block)
    matches, ratios = _select_blocks(n_ref, n_query, block, rwindow, scores)
    return SeqSLAMResult(matches, ratios, difference, enhanced)


def seqslam_preprocessed(
    reference,
    query,
    *,
    ds: int = 10,
    contrast_window: int = 10,
    velocities: Sequence[float] = DEFAULT_VELOCITIES,
    rwindow: int = 10,
    block_size: int = 256,
    return_enhanced: bool = True,
) -> SeqSLAMResult:
    """SeqSLAM on preprocessed images (see :func:`preprocess`).

    Args:
      reference: (Nr, H, W) or (Nr, P) float, finite.
      query: (Nq, H, W) or (Nq, P) float, same image size as ``reference``.
      ds: sequence length (OpenSeqSLAM default 10).
      contrast_window: R of the contrast enhancement (default 10, so +-5 rows).
      velocities: line slopes in reference rows per query frame (default 0.8 .. 1.2 step 0.1).
      rwindow: half-width of the rows excluded around the best match for the uniqueness ratio.
      block_size: reference rows per block (memory ~ a few block_size x Nq float32 buffers).
      return_enhanced: keep the enhanced matrix in the result (one more (Nr, Nq) buffer).
    Returns:
      :class:`SeqSLAMResult`. A query sequence shorter than the window, or a reference sequence
      too short for any line, is not an error: those queries get ``matches == -1``.
    """
    reference, query = jnp.asarray(reference), jnp.asarray(query)
    _check_pair(reference, query)
    for name, x in (("reference", reference), ("query", query)):
        if not bool(jnp.isfinite(x).all()):
            raise ValueError(f"{name} contains NaN or infinite values")
    _check_positive("contrast_window", contrast_window, minimum=0)
    _check_positive("rwindow", rwindow, minimum=0)
    _check_positive("block_size", block_size)
    offsets, _ = _normalise_offsets(ds, velocities)
    return _seqslam(reference, query, offsets, contrast_window // 2, rwindow, block_size, bool(return_enhanced))


def seqslam(
    reference,
    query,
    *,
    size: tuple[int, int] = (64, 32),
    patch_size: int = 8,
    **options,
) -> SeqSLAMResult:
    """SeqSLAM on raw image stacks: :func:`preprocess` then :func:`seqslam_preprocessed`.

    Args:
      reference: (Nr, H, W, 3) RGB or (Nr, H, W) grey images, uint8 or float.
      query: (Nq, H, W[, 3]) images of the same size and layout as ``reference``.
      size, patch_size: preprocessing, see :func:`preprocess` (``size`` is (width, height)).
      **options: keyword arguments of :func:`seqslam_preprocessed`.
    Returns:
      :class:`SeqSLAMResult`.
    """
    ref_shape, query_shape = np.shape(reference), np.shape(query)
    if ref_shape[1:] != query_shape[1:]:
        raise ValueError(
            f"reference and query images differ in size: reference shape {ref_shape}, query shape {query_shape}")
    return seqslam_preprocessed(preprocess(reference, size, patch_size), preprocess(query, size, patch_size), **options)
