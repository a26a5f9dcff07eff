"""Dense descriptors from the encoder's block outputs.

The descriptor at a full-resolution point q is defined as

    d(q) = normalise(concat_b  bilinear(block_b, map_coordinates(q, s_b)))

where block_b is the output of encoder block b (b = 1..4, downsampled by s_b = 1, 2, 4, 8) and
`normalise` makes the vector zero-mean and unit-std over channels, so that ZNCC is a dot product
divided by C. At pixel centres this is exactly the paper's "resize every block to full resolution
(bilinear, half-pixel convention), concatenate, normalise"; at sub-pixel points it is the same formula
evaluated there. Everything here works from the block maps (a few tens of MB at 384x512) and never
needs the full-resolution 960-channel map (755 MB at 384x512) unless asked for it.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

from selfsup_jax.features import sampling

DescriptorMaps = Sequence[jnp.ndarray]


def normalize_descriptors(x: jnp.ndarray, eps: float = 1e-6) -> jnp.ndarray:
    """Zero mean, unit std over the last axis, in float32: (..., C) -> (..., C).

    `eps` is added to the variance so that a constant descriptor maps to 0 (ZNCC 0 with anything)
    instead of dividing by zero.
    """
    x = x.astype(jnp.float32)
    centred = x - x.mean(axis=-1, keepdims=True)
    return centred * jax.lax.rsqrt((centred**2).mean(axis=-1, keepdims=True) + eps)


def descriptor_scales(descriptor_maps: DescriptorMaps) -> list[int]:
    """Downsampling factor of each block map relative to the first (full-resolution) one.

    Args:
      descriptor_maps: block maps (..., H / s_b, W / s_b, C_b), the first at full resolution.

    Returns:
      [s_1, s_2, ...] integers (1, 2, 4, 8 for the network's maps).
    """
    height, width = descriptor_maps[0].shape[-3:-1]
    scales = []
    for b, block in enumerate(descriptor_maps):
        h, w = block.shape[-3:-1]
        if height % h or width % w or height // h != width // w:
            raise ValueError(
                f"descriptor map {b} has spatial shape {(h, w)}, not an integer downsampling of "
                f"the full-resolution map {(height, width)}"
            )
        scales.append(height // h)
    return scales


def sample_descriptors(
    descriptor_maps: DescriptorMaps, uv: jnp.ndarray, eps: float = 1e-6
) -> jnp.ndarray:
    """Descriptors of one image at sub-pixel points (vmap for batches).

    Args:
      descriptor_maps: block maps (H / s_b, W / s_b, C_b) of one image.
      uv: (N, 2) float, (u, v) full-resolution pixels.
      eps: variance guard of the normalisation.

    Returns:
      (N, C) float32 normalised descriptors, C = sum of C_b.
    """
    scales = descriptor_scales(descriptor_maps)
    parts = [
        sampling.bilinear_sample(block, sampling.map_coordinates(uv, s))
        for block, s in zip(descriptor_maps, scales)
    ]
    return normalize_descriptors(jnp.concatenate(parts, axis=-1), eps)


def grid_coordinates(image_hw: tuple[int, int], stride: int = 1):
    """Pixel coordinates of a descriptor grid with the given stride.

    Grid point (i, j) sits at the centre of the stride x stride cell [i*s, (i+1)*s) x [j*s, (j+1)*s),
    i.e. at v = s*i + (s - 1)/2, u = s*j + (s - 1)/2; stride 1 gives the pixel centres.

    Returns:
      rows: (H / s,) float32 v coordinates; cols: (W / s,) float32 u coordinates.
    """
    height, width = image_hw
    if stride < 1 or height % stride or width % stride:
        raise ValueError(f"descriptor stride {stride} must be >= 1 and divide the image size {image_hw}")
    offset = (stride - 1) / 2
    rows = jnp.arange(height // stride, dtype=jnp.float32) * stride + offset
    cols = jnp.arange(width // stride, dtype=jnp.float32) * stride + offset
    return rows, cols


def descriptors_on_grid(
    descriptor_maps: DescriptorMaps, rows: jnp.ndarray, cols: jnp.ndarray, eps: float = 1e-6
) -> jnp.ndarray:
    """Descriptors on the grid rows x cols (full-resolution pixel coordinates).

    Same values as `sample_descriptors` at every grid point, computed separably.

    Args:
      descriptor_maps: block maps (..., H / s_b, W / s_b, C_b); leading batch axes allowed.
      rows: (R,) float v coordinates; cols: (S,) float u coordinates.

    Returns:
      (..., R, S, C) float32 normalised descriptors.
    """
    scales = descriptor_scales(descriptor_maps)
    parts = [
        sampling.resample_rows_cols(
            block, sampling.map_coordinates(rows, s), sampling.map_coordinates(cols, s)
        )
        for block, s in zip(descriptor_maps, scales)
    ]
    return normalize_descriptors(jnp.concatenate(parts, axis=-1), eps)


def dense_descriptors(descriptor_maps: DescriptorMaps, stride: int = 1, eps: float = 1e-6):
    """Dense descriptor map at full resolution (stride 1) or on a coarser grid.

    Memory is (H / s) * (W / s) * C * 4 bytes per image: 755 MB at 384x512 with C = 960 and s = 1,
    47 MB with s = 4. For soft assignment over all pixels use `matching.soft_assign_maps`, which
    builds these descriptors chunk by chunk instead.

    Args:
      descriptor_maps: block maps (..., H / s_b, W / s_b, C_b); leading batch axes allowed.
      stride: grid stride in pixels (must divide H and W).
      eps: variance guard of the normalisation.

    Returns:
      descriptors: (..., H / s, W / s, C) float32.
      uv: (H / s, W / s, 2) float32, the (u, v) pixel coordinates of the grid points.
    """
    image_hw = descriptor_maps[0].shape[-3:-1]
    rows, cols = grid_coordinates(image_hw, stride)
    uv = jnp.stack(jnp.meshgrid(cols, rows, indexing="xy"), axis=-1)
    return descriptors_on_grid(descriptor_maps, rows, cols, eps), uv
