"""Rectified stereo camera model.

`g(p) = [fu x/z + cu, fv y/z + cv, fu b/z]` maps a left-camera point to (u, v, d): pixel column, pixel
row (centres at integers) and disparity in pixels; `g⁻¹(u, v, d) = (b/d) [u − cu, (fu/fv)(v − cv), fu]`.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class StereoCamera(NamedTuple):
    """Rectified stereo intrinsics as arrays, so that a calibration can be traced or vmapped.

    Each field is a scalar array (or (B,) under vmap): fu, fv focal lengths in pixels, cu, cv principal
    point in pixels, baseline in metres.
    """

    fu: jax.Array
    fv: jax.Array
    cu: jax.Array
    cv: jax.Array
    baseline: jax.Array

    @classmethod
    def from_calibration(cls, calib: Any) -> "StereoCamera":
        """From any object with float attributes fu, fv, cu, cv, baseline (e.g. `StereoCalibration`)."""
        return cls(*(jnp.asarray(getattr(calib, name)) for name in cls._fields))


def intrinsics(calib: Any) -> tuple[Any, Any, Any, Any, Any]:
    """(fu, fv, cu, cv, baseline) of any object with those attributes; a TypeError names what is missing."""
    try:
        return tuple(getattr(calib, name) for name in StereoCamera._fields)
    except AttributeError as e:
        raise TypeError(
            f"calib must have attributes {', '.join(StereoCamera._fields)}; got {type(calib).__name__}"
        ) from e


def points_to_stereo(points: jax.Array, calib: Any) -> jax.Array:
    """Projects left-camera points into stereo image coordinates.

    Args:
      points: (..., 3) camera-frame points (x right, y down, z forward), metres. z must be non-zero;
        points with z ≤ 0 have no meaningful projection (callers mask them).
      calib: `StereoCamera`, `StereoCalibration` or any object with fu, fv, cu, cv, baseline.
    Returns:
      (..., 3) (u, v, d): pixel column, pixel row, disparity in pixels.
    """
    return _project(points, *intrinsics(calib))


@jax.jit
def _project(points, fu, fv, cu, cv, b):
    return jnp.stack(project_components(points[..., 0], points[..., 1], points[..., 2], (fu, fv, cu, cv, b)), -1)


def project_components(x, y, z, camera_intrinsics):
    """`points_to_stereo` on separate coordinate arrays: (x, y, z), (fu, fv, cu, cv, b) -> (u, v, d).

    Scoring many hypotheses is much faster on CPUs with one array per coordinate than with a
    trailing axis of size 3.
    """
    fu, fv, cu, cv, b = camera_intrinsics
    inv_z = 1.0 / z
    return fu * x * inv_z + cu, fv * y * inv_z + cv, fu * b * inv_z


def stereo_to_points(
    uvd: jax.Array, calib: Any, min_depth: float = 0.1, max_depth: float = 400.0
) -> tuple[jax.Array, jax.Array]:
    """Back-projects stereo image coordinates into left-camera points.

    Args:
      uvd: (..., 3) (u, v, d) in pixels; d is the disparity (may be inf/NaN/≤ 0 where unknown).
      calib: `StereoCamera`, `StereoCalibration` or any object with fu, fv, cu, cv, baseline.
      min_depth, max_depth: valid depth range in metres (inclusive).
    Returns:
      points: (..., 3) camera-frame points in metres; exactly zero where invalid, so that neither the
        values nor their gradients are ever NaN.
      valid: (..., ) bool, finite input, d > 0 and depth within [min_depth, max_depth].
    """
    return _back_project(uvd, *intrinsics(calib), min_depth, max_depth)


@jax.jit
def _back_project(uvd, fu, fv, cu, cv, b, min_depth, max_depth):
    finite = jnp.all(jnp.isfinite(uvd), axis=-1)
    d = uvd[..., 2]
    positive = finite & (d > 0)
    # Sanitise before dividing: jnp.where alone would still send NaN gradients through the unused branch.
    safe = jnp.where(positive[..., None], uvd, jnp.ones_like(uvd))
    u, v, d = safe[..., 0], safe[..., 1], safe[..., 2]
    scale = b / d
    points = jnp.stack([scale * (u - cu), scale * (fu / fv) * (v - cv), scale * fu], axis=-1)
    depth = points[..., 2]
    valid = positive & (depth >= min_depth) & (depth <= max_depth)
    return jnp.where(valid[..., None], points, jnp.zeros_like(points)), valid


def inverse_depth_weights(points_a: jax.Array, points_b: jax.Array, min_depth: float) -> jax.Array:
    """(N,) 1 / (z_a · z_b) of corresponding camera-frame points, depths floored at `min_depth`.

    A stereo point's error grows with its depth, so a metric-space fit (weighted SVD) that gives every
    correspondence the same weight is set by its farthest points; multiplying the weights by this
    (like weighting by disparity²) evens that out.
    """
    depth = lambda p: jnp.maximum(p[..., 2], min_depth)
    return 1.0 / (depth(points_a) * depth(points_b))
