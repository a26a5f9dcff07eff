"""Descriptor matching: differentiable soft assignment over all target pixels, and a sparse matcher.

Soft assignment (paper eq. 1): for each source descriptor d_s,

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
    targets: jnp.ndarray | None = None,
    cap: float = 0.0,
    centres: jnp.ndarray | None = None,
    radius: float = 0.0,
):
    """Online-softmax weighted mean of target coordinates (and, optionally, the spread around a target).

    Args:
      src_desc: (N, C) normalised descriptors.
      chunks: pytree with a leading axis over chunks, scanned over.
      chunk_fn: one element of `chunks` -> (desc (K, C), coords (K, 2), valid (K,) bool).
      temperature: softmax temperature tau on ZNCC.
      targets: optional (N, 2) points t_i; then the expected capped squared distance
        sum_j p_ij min(|q_j - t_i|^2, cap^2) is accumulated in the same pass.
      cap: cap of that squared distance in pixels (0 = no cap).
      centres, radius: with radius > 0, source i only takes the targets within `radius` pixels (max
        norm) of centres[i], (N, 2) (u, v): a prior search window.

    Returns:
      (coordinates, spread, found): (N, 2) float32 expected coordinates, (0, 0) for a source without
      any valid target; (N,) expected capped squared distances (zeros without `targets`); (N,) bool,
      the source had at least one valid target.
    """
    num_src, channels = src_desc.shape
    # Folding 1 / (C * tau) into the source descriptors makes the chunk logits one matmul.
    src = src_desc.astype(jnp.float32) / (channels * temperature)
    # A finite floor for the running max: a fully invalid chunk then gives exp(-inf - floor) = 0
    # instead of exp(-inf + inf) = NaN.
    floor = jnp.float32(-1e30)
    with_spread = targets is not None
    if with_spread:
        targets = targets.astype(jnp.float32)
    windowed = radius > 0
    if windowed:
        if centres is None or tuple(centres.shape) != (num_src, 2):
            raise ValueError(f"soft assignment: a search radius needs centres of shape ({num_src}, 2), "
                             f"got {None if centres is None else centres.shape}")
        centres = jax.lax.stop_gradient(centres.astype(jnp.float32))

    @jax.checkpoint
    def body(carry, chunk):
        running_max, total, weighted, spread = carry
        desc, coords, valid = chunk_fn(chunk)
        coords = coords.astype(jnp.float32)
        logits = jnp.dot(src, desc.astype(jnp.float32).T)
        allowed = valid[None, :]
        if windowed:
            offset = jnp.abs(coords[None, :, :] - centres[:, None, :]).max(axis=-1)
            allowed = allowed & (offset <= radius)
        logits = jnp.where(allowed, logits, -jnp.inf)
        # The result does not depend on the shift, so it carries no gradient.
        new_max = jax.lax.stop_gradient(jnp.maximum(running_max, logits.max(axis=-1)))
        weights = jnp.exp(logits - new_max[:, None])
        rescale = jnp.exp(running_max - new_max)
        total = total * rescale + weights.sum(axis=-1)
        weighted = weighted * rescale[:, None] + jnp.dot(weights, coords)
        if with_spread:
            d2 = jnp.sum(jnp.square(coords[None, :, :] - targets[:, None, :]), axis=-1)
            if cap > 0:
                d2 = jnp.minimum(d2, cap * cap)
            spread = spread * rescale + jnp.sum(weights * d2, axis=-1)
        return (new_max, total, weighted, spread), None

    init = (
        jnp.full((num_src,), floor),
        jnp.zeros((num_src,), jnp.float32),
        jnp.zeros((num_src, 2), jnp.float32),
        jnp.zeros((num_src,), jnp.float32),
    )
    (_, total, weighted, spread), _ = jax.lax.scan(body, init, chunks)
    found = total > 0
    safe_total = jnp.where(found, total, 1.0)
    return weighted / safe_total[:, None], spread / safe_total, found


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
    return _streaming_soft_assign(src_desc, chunks, lambda c: c, temperature)[0]


def _grid_row_chunks(image_hw, stride: int, chunk_size: int, valid=None, every_pixel: bool = True):
    """A descriptor grid cut into chunks of whole rows (about chunk_size points each), for `lax.scan`.

    Args:
      image_hw: full-resolution (H, W); stride: grid stride (`descriptors.grid_coordinates`).
      valid: optional (H, W) bool full-resolution mask; a grid point is valid when every pixel of its
        stride x stride cell is (`every_pixel`), or any of them.

    Returns:
      cols: (W / s,) u coordinates of the grid; chunks: (rows (K, R), valid (K, R, W / s)), the last
      chunk padded with copies of the last row marked invalid.
    """
    rows, cols = descriptors_lib.grid_coordinates(image_hw, stride)
    num_rows, num_cols = rows.shape[0], cols.shape[0]
    if valid is None:
        grid_valid = jnp.ones((num_rows, num_cols), bool)
    else:
        cells = valid.astype(bool).reshape(num_rows, stride, num_cols, stride)
        grid_valid = cells.all(axis=(1, 3)) if every_pixel else cells.any(axis=(1, 3))
    rows_per_chunk = max(1, min(num_rows, chunk_size // num_cols))
    num_chunks = math.ceil(num_rows / rows_per_chunk)
    pad = num_chunks * rows_per_chunk - num_rows
    return cols, (
        jnp.pad(rows, (0, pad), mode="edge").reshape(num_chunks, rows_per_chunk),
        jnp.pad(grid_valid, ((0, pad), (0, 0))).reshape(num_chunks, rows_per_chunk, num_cols),
    )


def soft_assign_maps(
    src_desc: jnp.ndarray,
    trg_descriptor_maps,
    temperature: float = 0.01,
    chunk_size: int = 4096,
    stride: int = 1,
    eps: float = 1e-6,
    trg_valid: jnp.ndarray | None = None,
    targets: jnp.ndarray | None = None,
    cap: float = 0.0,
    centres: jnp.ndarray | None = None,
    radius: float = 0.0,
    with_found: bool = False,
):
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
      trg_valid: optional (H, W) bool full-resolution mask (e.g. valid disparity); a grid point takes
        part only when every pixel of its stride x stride cell is valid.
      targets, cap: optional (N, 2) points and cap: also return the expected capped squared distance
        of each source's assignment from its target (`_streaming_soft_assign`).
      centres, radius: with radius > 0, source i is assigned only over the grid points within `radius`
        pixels (max norm) of centres[i], (N, 2) (u, v): a prior window (no gradient through centres).
      with_found: also return (N,) bool, the source had a valid grid point to be assigned to.

    Returns:
      (N, 2) float32 (u, v) pixels, differentiable in src_desc and the block maps; with `targets`, the
      tuple (uv, (N,) expected capped squared distance); `with_found` appends the found mask.
    """
    image_hw = trg_descriptor_maps[0].shape[:2]
    if trg_valid is not None and tuple(trg_valid.shape) != tuple(image_hw):
        raise ValueError(f"soft_assign_maps: trg_valid must be {tuple(image_hw)}, got {trg_valid.shape}")
    cols, chunks = _grid_row_chunks(image_hw, stride, chunk_size, trg_valid, every_pixel=True)

    def chunk_fn(chunk):
        chunk_rows, valid = chunk
        desc = descriptors_lib.descriptors_on_grid(trg_descriptor_maps, chunk_rows, cols, eps)
        u, v = jnp.meshgrid(cols, chunk_rows, indexing="xy")
        coords = jnp.stack([u, v], axis=-1).reshape(-1, 2)
        return desc.reshape(-1, desc.shape[-1]), coords, valid.reshape(-1)

    uv, spread, found = _streaming_soft_assign(src_desc, chunks, chunk_fn, temperature, targets, cap,
                                               centres, radius)
    out = (uv, spread) if targets is not None else (uv,)
    out = out + (found,) if with_found else out
    return out if len(out) > 1 else out[0]


@flax.struct.dataclass
class SoftMatch:
    """Soft matches of N source keypoints in a target image.

    Attributes:
      uv: (N, 2) float32, soft-assigned target points (u, v) pixels.
      descriptors: (N, C) float32, normalised target descriptors bilinearly sampled at uv.
      scores: (N,) float32, target scores bilinearly sampled at uv.
      found: (N,) bool, the source had a valid target point (within its window, if any).
    """

    uv: jnp.ndarray
    descriptors: jnp.ndarray
    scores: jnp.ndarray
    found: jnp.ndarray


def soft_match(
    src_desc: jnp.ndarray,
    trg_descriptor_maps,
    trg_scores: jnp.ndarray,
    temperature: float = 0.01,
    chunk_size: int = 4096,
    stride: int = 1,
    eps: float = 1e-6,
    trg_valid: jnp.ndarray | None = None,
    centres: jnp.ndarray | None = None,
    radius: float = 0.0,
) -> SoftMatch:
    """`soft_assign_maps`, then the target descriptor and score at each soft-assigned point.

    Args:
      src_desc: (N, C) normalised source descriptors.
      trg_descriptor_maps: target block maps of one image (see `soft_assign_maps`).
      trg_scores: (H, W) target score map.
      temperature, chunk_size, stride, eps, trg_valid, centres, radius: as in `soft_assign_maps`.
    """
    uv, found = soft_assign_maps(src_desc, trg_descriptor_maps, temperature, chunk_size, stride, eps, trg_valid,
                                 centres=centres, radius=radius, with_found=True)
    return SoftMatch(
        uv=uv,
        descriptors=descriptors_lib.sample_descriptors(trg_descriptor_maps, uv, eps),
        scores=sampling.bilinear_sample(trg_scores, uv),
        found=found,
    )


@flax.struct.dataclass
class DenseMatch:
    """Matches of N source descriptors searched over a whole target image.

    Attributes:
      uv: (N, 2) float32 sub-pixel target points (u, v), the soft-argmax inside the window.
      similarity: (N,) float32 ZNCC of the source descriptor with the target descriptor at uv.
      valid: (N,) bool, the search found a valid target point (False when every candidate was masked).
      sharpness: (N, 2, 2) float32 curvature of the ZNCC surface around the match, per px²: minus the
        Hessian of the least-squares quadratic fitted to the similarities of the full-resolution
        window, its negative eigenvalues set to 0 (`window_sharpness`). Large along directions in which
        the match is well located, near 0 along an edge or on a flat patch; 0 with fewer than six
        window pixels. None unless `dense_match(with_sharpness=True)`.
    """

    uv: jnp.ndarray
    similarity: jnp.ndarray
    valid: jnp.ndarray
    sharpness: jnp.ndarray | None = None


def dense_match(
    src_desc: jnp.ndarray,
    trg_descriptor_maps,
    temperature: float = 0.01,
    coarse_stride: int = 2,
    radius: int = 2,
    chunk_size: int = 4096,
    eps: float = 1e-6,
    trg_valid: jnp.ndarray | None = None,
    src_uv: jnp.ndarray | None = None,
    search_radius: float = 0.0,
    with_sharpness: bool = False,
) -> DenseMatch:
    """Each source descriptor against every target pixel: coarse argmax, then a windowed soft-argmax.

    The coarse search takes the most similar point of the target grid with stride `coarse_stride`
    (streamed over grid rows, like `soft_assign_maps`); the fine step evaluates the descriptors of the
    (2 radius + 1)^2 full-resolution pixels around it and returns their softmax(zncc / tau)-weighted
    mean, the same estimator as the training soft assignment restricted to the neighbourhood of its
    mode, so a second, far mode cannot pull the point away.

    Args:
      src_desc: (N, C) normalised source descriptors.
      trg_descriptor_maps: target block maps of one image (`NetOutput.descriptor_maps`, no batch).
      temperature: tau of the windowed softmax.
      coarse_stride: grid stride of the coarse search (divides the image size).
      radius: half-width of the full-resolution window in pixels.
      chunk_size: approximate number of grid points per coarse scan step.
      eps: descriptor normalisation guard.
      trg_valid: optional (H, W) bool, target pixels that may be matched (e.g. valid disparity).
      src_uv, search_radius: with search_radius > 0, source i is searched only over the coarse grid
        points within search_radius pixels (max norm) of src_uv[i], (N, 2) (u, v): a prior window,
        e.g. the source keypoint's own position when the two frames are known to be close. 0 = the
        whole image.
      with_sharpness: also fit each window's curvature (`DenseMatch.sharpness`).

    Returns:
      DenseMatch.
    """
    height, width = trg_descriptor_maps[0].shape[:2]
    num_src = src_desc.shape[0]
    src = src_desc.astype(jnp.float32)
    if trg_valid is None:
        trg_valid = jnp.ones((height, width), bool)
    trg_valid = trg_valid.astype(bool)
    # A coarse cell with any valid pixel is searched; the window below checks every pixel.
    cols, chunks = _grid_row_chunks((height, width), coarse_stride, chunk_size, trg_valid, every_pixel=False)
    windowed = search_radius > 0
    if windowed and (src_uv is None or tuple(src_uv.shape) != (num_src, 2)):
        raise ValueError(f"dense_match: search_radius needs src_uv of shape ({num_src}, 2), "
                         f"got {None if src_uv is None else src_uv.shape}")

    def coarse(carry, chunk):
        best_sim, best_uv = carry
        chunk_rows, valid = chunk
        desc = descriptors_lib.descriptors_on_grid(trg_descriptor_maps, chunk_rows, cols, eps)
        sim = jnp.dot(src, desc.reshape(-1, desc.shape[-1]).T) / src.shape[-1]
        u, v = jnp.meshgrid(cols, chunk_rows, indexing="xy")
        coords = jnp.stack([u, v], axis=-1).reshape(-1, 2)
        allowed = valid.reshape(-1)[None, :]
        if windowed:
            offset = jnp.abs(coords[None, :, :] - src_uv[:, None, :].astype(jnp.float32)).max(axis=-1)
            allowed = allowed & (offset <= search_radius)
        sim = jnp.where(allowed, sim, -2.0)
        k = jnp.argmax(sim, axis=-1)
        top = jnp.take_along_axis(sim, k[:, None], axis=-1)[:, 0]
        better = top > best_sim
        return (jnp.where(better, top, best_sim), jnp.where(better[:, None], coords[k], best_uv)), None

    init = (jnp.full((num_src,), -2.0, jnp.float32), jnp.zeros((num_src, 2), jnp.float32))
    (coarse_sim, coarse_uv), _ = jax.lax.scan(coarse, init, chunks)
    found = coarse_sim > -2.0

    # Full-resolution window around the coarse point (whole pixels, clipped to the image).
    offsets = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    du, dv = jnp.meshgrid(offsets, offsets, indexing="xy")
    window = jnp.stack([du.reshape(-1), dv.reshape(-1)], axis=-1)  # (K, 2)
    centre = jnp.floor(coarse_uv + 0.5)
    limits = jnp.array([width - 1, height - 1], jnp.float32)
    unclipped = centre[:, None, :] + window[None]
    points = jnp.clip(unclipped, 0.0, limits)  # (N, K, 2)
    k = window.shape[0]
    desc = descriptors_lib.sample_descriptors(trg_descriptor_maps, points.reshape(-1, 2), eps)
    sim = jnp.einsum("nc,nkc->nk", src, desc.reshape(num_src, k, -1)) / src.shape[-1]
    # Window pixels outside the image are left out (clipped copies of the border would pull the mean).
    pixel_ok = trg_valid[points[..., 1].astype(jnp.int32), points[..., 0].astype(jnp.int32)]
    pixel_ok = pixel_ok & jnp.all(unclipped == points, axis=-1)
    logits = jnp.where(pixel_ok, sim / temperature, -jnp.inf)
    any_ok = pixel_ok.any(axis=-1)
    weights = jax.nn.softmax(jnp.where(any_ok[:, None], logits, 0.0), axis=-1)
    uv = jnp.einsum("nk,nkd->nd", weights, points)
    final = descriptors_lib.sample_descriptors(trg_descriptor_maps, uv, eps)
    valid = found & any_ok
    similarity = jnp.where(valid, zncc(src, final), -1.0)
    sharpness = window_sharpness(sim, pixel_ok, window) if with_sharpness else None
    return DenseMatch(uv=uv, similarity=similarity, valid=valid, sharpness=sharpness)


def window_sharpness(similarity: jnp.ndarray, ok: jnp.ndarray, offsets: jnp.ndarray) -> jnp.ndarray:
    """Curvature of similarity windows: −Hessian of a least-squares quadratic, made positive semi-definite.

    s(x, y) ≈ a + b x + c y + ½ (h_uu x² + 2 h_uv x y + h_vv y²) is fitted to each window's usable
    pixels; the result is −[[h_uu, h_uv], [h_uv, h_vv]] with its negative eigenvalues set to 0.

    Args:
      similarity: (N, K) window similarities; ok: (N, K) bool, usable pixels; offsets: (K, 2) (x, y)
        pixel offsets of the window.
    Returns:
      (N, 2, 2) float32; 0 for windows with fewer than six usable pixels.
    """
    x, y = offsets[:, 0], offsets[:, 1]
    design = jnp.stack([jnp.ones_like(x), x, y, 0.5 * x * x, x * y, 0.5 * y * y], axis=-1)  # (K, 6)
    w = ok.astype(jnp.float32)
    normal = jnp.einsum("nk,ki,kj->nij", w, design, design) + 1e-6 * jnp.eye(6)
    rhs = jnp.einsum("nk,ki,nk->ni", w, design, jnp.where(ok, similarity, 0.0))
    coef = jnp.linalg.solve(normal, rhs[..., None])[..., 0]
    hessian = jnp.stack([jnp.stack([coef[:, 3], coef[:, 4]], -1), jnp.stack([coef[:, 4], coef[:, 5]], -1)], -2)
    values, vectors = jnp.linalg.eigh(-hessian)
    sharp = jnp.einsum("nij,nj,nkj->nik", vectors, jnp.maximum(values, 0.0), vectors)
    return jnp.where((jnp.sum(w, axis=-1) >= 6)[:, None, None], sharp, 0.0)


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
