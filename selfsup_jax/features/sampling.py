"""Bilinear sampling and resizing with the project's one pixel convention (docs/CONVENTIONS.md §2).

Pixel (u, v) = (column, row); the centre of pixel [row, col] is at (u, v) = (col, row), so an image
of width W covers u in [-0.5, W - 0.5] and its pixel centres run from 0 to W - 1.

Border handling: coordinates are clamped to the pixel-centre range [0, W - 1] x [0, H - 1] before
interpolating, so a point outside takes the value at the nearest border point (and its gradient with
respect to the coordinate vanishes along the clamped axis). `inside_image` says which points needed
no clamping; `bilinear_sample_finite` additionally rejects points whose interpolation cell touches a
non-finite value (invalid disparity).
"""

from __future__ import annotations

import jax.numpy as jnp


def _axis_weights(coords: jnp.ndarray, size: int):
    """Linear-interpolation indices and weight along one axis of length `size`.

    Args:
      coords: (...) float, positions in pixel units (pixel centres at integers).
      size: number of samples along the axis.

    Returns:
      (i0, i1, t): (...) int32 lower/upper neighbour indices and (...) float weight of i1; the
      value is (1 - t) * x[i0] + t * x[i1]. For size 1 both indices are 0.
    """
    coords = jnp.clip(coords, 0.0, size - 1)
    # The lower index is capped at size - 2 so that the last pixel centre is reached with t = 1
    # and the upper index stays inside the array.
    i0 = jnp.clip(jnp.floor(coords), 0, max(size - 2, 0)).astype(jnp.int32)
    i1 = jnp.minimum(i0 + 1, size - 1)
    t = coords - i0.astype(coords.dtype)
    return i0, i1, t


def inside_image(uv: jnp.ndarray, height: int, width: int) -> jnp.ndarray:
    """Points whose bilinear sample needs no clamping.

    Args:
      uv: (N, 2) float, (u, v) pixels.
      height, width: image size.

    Returns:
      (N,) bool, True where 0 <= u <= W - 1 and 0 <= v <= H - 1 (and finite).
    """
    u, v = uv[..., 0], uv[..., 1]
    return (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)


def bilinear_sample(image: jnp.ndarray, uv: jnp.ndarray) -> jnp.ndarray:
    """Bilinearly interpolate an image at sub-pixel points (clamped at the border).

    Args:
      image: (H, W, C) or (H, W).
      uv: (N, 2) float, (u, v) = (column, row) pixels, pixel centres at integers.

    Returns:
      (N, C) or (N,), same dtype as the image; differentiable in both image and uv.
    """
    if image.ndim not in (2, 3):
        raise ValueError(f"bilinear_sample: image must be (H, W) or (H, W, C), got shape {image.shape}")
    if uv.ndim != 2 or uv.shape[-1] != 2:
        raise ValueError(f"bilinear_sample: uv must be (N, 2), got shape {uv.shape}")
    height, width = image.shape[:2]
    u0, u1, tu = _axis_weights(uv[:, 0], width)
    v0, v1, tv = _axis_weights(uv[:, 1], height)
    if image.ndim == 3:
        tu, tv = tu[:, None], tv[:, None]
    top = (1 - tu) * image[v0, u0] + tu * image[v0, u1]
    bottom = (1 - tu) * image[v1, u0] + tu * image[v1, u1]
    return ((1 - tv) * top + tv * bottom).astype(image.dtype)


def bilinear_sample_finite(image: jnp.ndarray, uv: jnp.ndarray):
    """Bilinear sample of a map with invalid (NaN or inf) entries, such as disparity.

    A point is valid when it lies inside the image (`inside_image`) and all four neighbours of its
    interpolation cell are finite (all channels). Invalid points get value 0. Non-finite entries are
    replaced by 0 before interpolating, so neither values nor gradients (with respect to the image or
    uv) contain NaN.

    Args:
      image: (H, W) or (H, W, C), may contain NaN / inf.
      uv: (N, 2) float, (u, v) pixels.

    Returns:
      values: (N,) or (N, C), finite.
      valid: (N,) bool.
    """
    if image.ndim not in (2, 3):
        raise ValueError(
            f"bilinear_sample_finite: image must be (H, W) or (H, W, C), got shape {image.shape}"
        )
    height, width = image.shape[:2]
    finite = jnp.isfinite(image)
    if image.ndim == 3:
        finite = finite.all(axis=-1)
    safe = jnp.where(jnp.isfinite(image), image, jnp.zeros_like(image))
    u0, u1, _ = _axis_weights(uv[:, 0], width)
    v0, v1, _ = _axis_weights(uv[:, 1], height)
    cell_finite = finite[v0, u0] & finite[v0, u1] & finite[v1, u0] & finite[v1, u1]
    valid = inside_image(uv, height, width) & cell_finite
    values = bilinear_sample(safe, uv)
    mask = valid if image.ndim == 2 else valid[:, None]
    return jnp.where(mask, values, jnp.zeros_like(values)), valid


def cell_spread(image: jnp.ndarray, uv: jnp.ndarray) -> jnp.ndarray:
    """Max minus min of the four pixels that a bilinear sample at each point mixes.

    Args:
      image: (H, W) finite values (e.g. disparity with unknowns set to 0).
      uv: (N, 2) float, (u, v) pixels.

    Returns:
      (N,) float, same dtype as the image; large across an edge of the image's values.
    """
    height, width = image.shape[:2]
    u0, u1, _ = _axis_weights(uv[:, 0], width)
    v0, v1, _ = _axis_weights(uv[:, 1], height)
    corners = jnp.stack([image[v0, u0], image[v0, u1], image[v1, u0], image[v1, u1]], axis=-1)
    return corners.max(axis=-1) - corners.min(axis=-1)


def resample_rows_cols(image: jnp.ndarray, rows: jnp.ndarray, cols: jnp.ndarray) -> jnp.ndarray:
    """Sample an image on the grid rows x cols (separable bilinear, clamped at the border).

    Equal to `bilinear_sample` at every grid point (u = cols[j], v = rows[i]), but costs
    O(R * S * C) gathers of whole rows instead of per-point corner gathers.

    Args:
      image: (..., h, w, C), leading batch axes allowed.
      rows: (R,) float, v coordinates in the image's pixel units.
      cols: (S,) float, u coordinates in the image's pixel units.

    Returns:
      (..., R, S, C), same dtype as the image.
    """
    height, width = image.shape[-3], image.shape[-2]
    v0, v1, tv = _axis_weights(rows, height)
    u0, u1, tu = _axis_weights(cols, width)
    tv = tv[:, None, None].astype(image.dtype)
    tu = tu[:, None].astype(image.dtype)
    rows_sampled = (1 - tv) * jnp.take(image, v0, axis=-3) + tv * jnp.take(image, v1, axis=-3)
    return (1 - tu) * jnp.take(rows_sampled, u0, axis=-2) + tu * jnp.take(rows_sampled, u1, axis=-2)


def map_coordinates(pixels: jnp.ndarray, scale: float) -> jnp.ndarray:
    """Full-resolution pixel coordinates -> coordinates in a map downsampled by `scale`.

    With pixel centres at integers, the image area [-0.5, W - 0.5] maps onto the map's area
    [-0.5, W / s - 0.5]; the affine map between the two is x_map = (x + 0.5) / s - 0.5 (the
    "half-pixel" convention of align_corners=False resizing).
    """
    return (pixels + 0.5) / scale - 0.5


def resize_bilinear(image: jnp.ndarray, out_hw: tuple[int, int]) -> jnp.ndarray:
    """Resize (..., h, w, C) to (..., H, W, C) with half-pixel bilinear interpolation (no antialiasing).

    Output pixel p samples the input at `map_coordinates(p, H / h)`, the same mapping that the
    descriptors use, so upsampling commutes with the project's pixel convention.
    """
    height, width = image.shape[-3], image.shape[-2]
    out_h, out_w = out_hw
    rows = map_coordinates(jnp.arange(out_h, dtype=jnp.float32), out_h / height)
    cols = map_coordinates(jnp.arange(out_w, dtype=jnp.float32), out_w / width)
    return resample_rows_cols(image, rows, cols)
