"""Sub-pixel keypoints: one per cell, the spatial-softmax expectation of the pixel coordinates."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def cell_grid_shape(image_hw: tuple[int, int], cell_size: int = 16) -> tuple[int, int]:
    """Number of cells (rows, columns); the image size must be a multiple of the cell size."""
    height, width = image_hw
    if cell_size < 1 or height % cell_size or width % cell_size:
        raise ValueError(
            f"keypoint cell size {cell_size} must divide the image size (H={height}, W={width})"
        )
    return height // cell_size, width // cell_size


def spatial_softmax_keypoints(
    keypoint_logits: jnp.ndarray, cell_size: int = 16, temperature: float = 1.0
) -> jnp.ndarray:
    """Expected pixel coordinate under a softmax of the logits inside each cell.

    p(pixel | cell) = softmax(logits / temperature) over the cell_size^2 pixels of the cell; the
    keypoint is sum p * (u, v) with pixel centres at integers, so it always lies inside its cell's
    pixel-centre range [c * s, c * s + s - 1].

    Args:
      keypoint_logits: (B, H, W) or (H, W).
      cell_size: cell side s in pixels (divides H and W).
      temperature: softmax temperature.

    Returns:
      (B, H/s * W/s, 2) or (H/s * W/s, 2) float32, (u, v) pixels, cells in row-major order
      (cell index = cell_row * (W/s) + cell_col).
    """
    squeeze = keypoint_logits.ndim == 2
    logits = keypoint_logits[None] if squeeze else keypoint_logits
    if logits.ndim != 3:
        raise ValueError(f"keypoint_logits must be (B, H, W) or (H, W), got shape {keypoint_logits.shape}")
    batch, height, width = logits.shape
    rows, cols = cell_grid_shape((height, width), cell_size)
    cells = logits.astype(jnp.float32).reshape(batch, rows, cell_size, cols, cell_size)
    cells = cells.transpose(0, 1, 3, 2, 4).reshape(batch, rows * cols, cell_size * cell_size)
    weights = jax.nn.softmax(cells / temperature, axis=-1)
    weights = weights.reshape(batch, rows * cols, cell_size, cell_size)
    offsets = jnp.arange(cell_size, dtype=jnp.float32)
    # Expected offset inside the cell, then the cell origin (its top-left pixel centre).
    du = jnp.einsum("bnij,j->bn", weights, offsets)
    dv = jnp.einsum("bnij,i->bn", weights, offsets)
    cell_v, cell_u = jnp.meshgrid(
        jnp.arange(rows, dtype=jnp.float32) * cell_size,
        jnp.arange(cols, dtype=jnp.float32) * cell_size,
        indexing="ij",
    )
    uv = jnp.stack([cell_u.reshape(-1) + du, cell_v.reshape(-1) + dv], axis=-1)
    return uv[0] if squeeze else uv
