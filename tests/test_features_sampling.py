"""Bilinear sampling with pixel centres at integers, border clamping and NaN-safe disparity sampling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selfsup_jax.features import sampling


def _numpy_resize(image: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """Half-pixel bilinear resize of (h, w, C), edges clamped; loop reference."""
    h, w = image.shape[:2]
    out = np.zeros((out_h, out_w, image.shape[2]))
    for i in range(out_h):
        y = min(max((i + 0.5) * h / out_h - 0.5, 0.0), h - 1)
        y0 = int(np.floor(y)); y1 = min(y0 + 1, h - 1); ty = y - y0
        for j in range(out_w):
            x = min(max((j + 0.5) * w / out_w - 0.5, 0.0), w - 1)
            x0 = int(np.floor(x)); x1 = min(x0 + 1, w - 1); tx = x - x0
            out[i, j] = ((1 - ty) * ((1 - tx) * image[y0, x0] + tx * image[y0, x1])
                         + ty * ((1 - tx) * image[y1, x0] + tx * image[y1, x1]))
    return out


def test_bilinear_sample_hand_computation():
    image = jnp.array([[1.0, 2.0, 4.0], [8.0, 16.0, 32.0]])
    # u = 1.25 (between columns 1 and 2), v = 0.5 (halfway between the rows).
    top = 0.75 * 2.0 + 0.25 * 4.0
    bottom = 0.75 * 16.0 + 0.25 * 32.0
    uv = jnp.array([[1.25, 0.5], [2.0, 1.0], [0.0, 0.0]])
    got = sampling.bilinear_sample(image, uv)
    np.testing.assert_allclose(got, [0.5 * top + 0.5 * bottom, 32.0, 1.0], rtol=1e-6)


def test_pixel_centres_are_integers_and_channels():
    rng = np.random.default_rng(0)
    image = rng.normal(size=(5, 7, 3)).astype(np.float32)
    rows, cols = np.meshgrid(np.arange(5), np.arange(7), indexing="ij")
    uv = np.stack([cols.ravel(), rows.ravel()], axis=-1).astype(np.float32)
    got = sampling.bilinear_sample(jnp.asarray(image), jnp.asarray(uv))
    np.testing.assert_allclose(got, image[rows.ravel(), cols.ravel()], rtol=1e-6)


def test_border_clamps_and_inside_mask():
    image = jnp.arange(12.0).reshape(3, 4)
    uv = jnp.array([[-2.0, 1.0], [3.4, 0.0], [1.0, 5.0], [0.0, 0.0], [3.0, 2.0], [-0.1, 1.0]])
    got = sampling.bilinear_sample(image, uv)
    np.testing.assert_allclose(got, [4.0, 3.0, 9.0, 0.0, 11.0, 4.0])
    inside = sampling.inside_image(uv, 3, 4)
    np.testing.assert_array_equal(inside, [False, False, False, True, True, False])


def test_gradient_wrt_coordinates_of_a_linear_image():
    rows, cols = np.meshgrid(np.arange(6.0), np.arange(8.0), indexing="ij")
    image = jnp.asarray(3.0 * cols + 10.0 * rows)
    uv = jnp.array([[2.3, 1.7], [5.5, 4.1]])
    grad = jax.grad(lambda p: sampling.bilinear_sample(image, p).sum())(uv)
    np.testing.assert_allclose(grad, [[3.0, 10.0], [3.0, 10.0]], rtol=1e-5)


def test_finite_variant_rejects_cells_touching_nan_without_nan_anywhere():
    rng = np.random.default_rng(1)
    disparity = rng.uniform(1, 5, size=(6, 8)).astype(np.float32)
    disparity[2, 3] = np.nan
    disparity[5, 0] = np.inf
    uv = jnp.array([
        [3.0, 2.0],   # on the NaN pixel
        [2.5, 1.5],   # cell (1..2, 2..3) contains it
        [3.5, 2.5],   # cell (2..3, 3..4) contains it
        [5.5, 3.5],   # far away: valid
        [0.2, 4.6],   # cell touches the inf at row 5, col 0
        [6.0, 0.5],   # valid
        [-1.0, 0.5],  # outside
    ])
    values, valid = sampling.bilinear_sample_finite(jnp.asarray(disparity), uv)
    np.testing.assert_array_equal(valid, [False, False, False, True, False, True, False])
    assert np.all(np.isfinite(values))
    np.testing.assert_array_equal(np.asarray(values)[~np.asarray(valid)], 0.0)
    reference = sampling.bilinear_sample(jnp.asarray(disparity), uv[jnp.array([3, 5])])
    np.testing.assert_allclose(np.asarray(values)[[3, 5]], reference, rtol=1e-6)

    def total(image, points):
        return sampling.bilinear_sample_finite(image, points)[0].sum()

    g_image, g_uv = jax.grad(total, argnums=(0, 1))(jnp.asarray(disparity), uv)
    assert np.all(np.isfinite(g_image)) and np.all(np.isfinite(g_uv))


@pytest.mark.parametrize("factor", [2, 4])
def test_resize_matches_references(factor):
    rng = np.random.default_rng(factor)
    image = rng.normal(size=(3, 5, 2)).astype(np.float32)
    out_hw = (3 * factor, 5 * factor)
    got = sampling.resize_bilinear(jnp.asarray(image), out_hw)
    np.testing.assert_allclose(got, _numpy_resize(image, *out_hw), atol=1e-5)
    # jax.image.resize uses the same half-pixel convention when upsampling.
    np.testing.assert_allclose(got, jax.image.resize(image, out_hw + (2,), "bilinear"), atol=1e-5)


def test_grid_resampling_equals_pointwise_sampling():
    rng = np.random.default_rng(3)
    image = jnp.asarray(rng.normal(size=(2, 6, 9, 3)).astype(np.float32))
    rows = jnp.array([-0.7, 0.0, 2.25, 5.0, 5.9])
    cols = jnp.array([0.5, 3.3, 8.0, 9.4])
    got = sampling.resample_rows_cols(image, rows, cols)
    v, u = jnp.meshgrid(rows, cols, indexing="ij")
    uv = jnp.stack([u.ravel(), v.ravel()], axis=-1)
    for b in range(2):
        expected = sampling.bilinear_sample(image[b], uv).reshape(5, 4, 3)
        np.testing.assert_allclose(got[b], expected, atol=1e-6)
