"""Per-cell spatial-softmax keypoints against a NumPy reference."""

import jax.numpy as jnp
import numpy as np
import pytest

from selfsup_jax.features import keypoints


def _numpy_keypoints(logits: np.ndarray, cell: int, temperature: float) -> np.ndarray:
    """(H, W) -> (cells, 2) by explicit loops over cells and pixels."""
    height, width = logits.shape
    out = []
    for r in range(height // cell):
        for c in range(width // cell):
            block = logits[r * cell:(r + 1) * cell, c * cell:(c + 1) * cell].astype(np.float64) / temperature
            p = np.exp(block - block.max())
            p /= p.sum()
            u = sum(p[i, j] * (c * cell + j) for i in range(cell) for j in range(cell))
            v = sum(p[i, j] * (r * cell + i) for i in range(cell) for j in range(cell))
            out.append((u, v))
    return np.array(out)


@pytest.mark.parametrize("cell, temperature", [(16, 1.0), (4, 0.5)])
def test_matches_numpy_reference_and_stays_in_cell(cell, temperature):
    rng = np.random.default_rng(cell)
    logits = rng.normal(scale=2.0, size=(2, 32, 48)).astype(np.float32)
    got = np.asarray(keypoints.spatial_softmax_keypoints(jnp.asarray(logits), cell, temperature))
    assert got.shape == (2, (32 // cell) * (48 // cell), 2)
    for b in range(2):
        np.testing.assert_allclose(got[b], _numpy_keypoints(logits[b], cell, temperature), atol=1e-4)
    cols = np.tile(np.arange(48 // cell), 32 // cell)
    rows = np.repeat(np.arange(32 // cell), 48 // cell)
    assert np.all(got[..., 0] >= cols * cell) and np.all(got[..., 0] <= cols * cell + cell - 1)
    assert np.all(got[..., 1] >= rows * cell) and np.all(got[..., 1] <= rows * cell + cell - 1)


def test_logit_spike_puts_keypoint_on_that_pixel_and_flat_logits_on_cell_centre():
    logits = np.zeros((32, 32), np.float32)
    logits[5, 27] = 50.0  # cell (0, 1)
    logits[16, 0] = 50.0  # cell (1, 0), on the cell's corner pixel
    got = np.asarray(keypoints.spatial_softmax_keypoints(jnp.asarray(logits)))
    np.testing.assert_allclose(got[1], [27.0, 5.0], atol=1e-3)
    np.testing.assert_allclose(got[2], [0.0, 16.0], atol=1e-3)
    # Flat logits: the mean of the cell's pixel centres.
    np.testing.assert_allclose(got[0], [7.5, 7.5], atol=1e-5)
    np.testing.assert_allclose(got[3], [23.5, 23.5], atol=1e-5)


def test_size_not_multiple_of_cell_is_an_error():
    with pytest.raises(ValueError, match="H=20, W=32"):
        keypoints.spatial_softmax_keypoints(jnp.zeros((20, 32)))
