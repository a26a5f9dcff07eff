"""Chunked soft assignment against the dense softmax, and the mutual-nearest-neighbour matcher."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selfsup_jax import features
from selfsup_jax.features import matching


def _normalised(rng, shape):
    x = rng.normal(size=shape)
    x -= x.mean(-1, keepdims=True)
    return (x / x.std(-1, keepdims=True)).astype(np.float32)


def _dense_soft_assign(src, trg, coords, temperature):
    """The formula with one softmax over all targets at once (no chunks, no streaming)."""
    logits = src @ trg.T / src.shape[1] / temperature
    return jax.nn.softmax(logits, axis=-1) @ coords


def test_zncc_is_pearson_correlation():
    rng = np.random.default_rng(0)
    a, b = _normalised(rng, (5, 16)), _normalised(rng, (5, 16))
    expected = [np.corrcoef(a[i], b[i])[0, 1] for i in range(5)]
    np.testing.assert_allclose(matching.zncc(jnp.asarray(a), jnp.asarray(b)), expected, atol=1e-5)


@pytest.mark.parametrize("chunk_size", [7, 50, 1000])
def test_chunked_soft_assign_equals_dense_softmax_in_value_and_gradient(chunk_size):
    rng = np.random.default_rng(chunk_size)
    src, trg = _normalised(rng, (6, 12)), _normalised(rng, (50, 12))
    coords = rng.uniform(0, 30, size=(50, 2)).astype(np.float32)
    temperature = 0.1
    chunked = jax.jit(functools.partial(matching.soft_assign, temperature=temperature, chunk_size=chunk_size))
    got = chunked(src, trg, coords)
    # NumPy float64 reference for the value.
    logits = src.astype(np.float64) @ trg.T / 12 / temperature
    p = np.exp(logits - logits.max(-1, keepdims=True))
    np.testing.assert_allclose(got, (p / p.sum(-1, keepdims=True)) @ coords, rtol=1e-5, atol=1e-4)
    weights = jnp.asarray(rng.normal(size=(6, 2)).astype(np.float32))

    def loss(fn, s, t, c):
        return jnp.sum(weights * fn(s, t, c))

    grads = jax.grad(functools.partial(loss, chunked), argnums=(0, 1, 2))(src, trg, coords)
    dense = functools.partial(_dense_soft_assign, temperature=temperature)
    expected = jax.grad(functools.partial(loss, dense), argnums=(0, 1, 2))(src, trg, coords)
    for g, e in zip(grads, expected):
        np.testing.assert_allclose(g, e, rtol=1e-4, atol=1e-5)


def test_sharp_temperature_recovers_a_permutation():
    rng = np.random.default_rng(1)
    trg = _normalised(rng, (64, 32))
    coords = rng.uniform(0, 100, size=(64, 2)).astype(np.float32)
    perm = rng.permutation(64)[:20]
    got = matching.soft_assign(jnp.asarray(trg[perm]), jnp.asarray(trg), jnp.asarray(coords),
                               temperature=0.01, chunk_size=24)
    np.testing.assert_allclose(got, coords[perm], atol=1e-3)
    # The same through a (H, W, C) map with default pixel-centre coordinates.
    grid = trg.reshape(8, 8, 32)
    got_map = matching.soft_assign(jnp.asarray(trg[perm]), jnp.asarray(grid), temperature=0.01, chunk_size=24)
    np.testing.assert_allclose(got_map, np.stack([perm % 8, perm // 8], -1), atol=1e-3)


def test_invalid_targets_are_never_assigned():
    rng = np.random.default_rng(2)
    trg = _normalised(rng, (30, 16))
    coords = rng.uniform(0, 10, size=(30, 2)).astype(np.float32)
    valid = np.ones(30, bool)
    valid[:12] = False  # first chunk entirely invalid, and the true matches of sources 0..4
    got = matching.soft_assign(jnp.asarray(trg[:5]), jnp.asarray(trg), jnp.asarray(coords),
                               temperature=0.05, chunk_size=12, trg_valid=jnp.asarray(valid))
    logits = trg[:5].astype(np.float64) @ trg[valid].T / 16 / 0.05
    p = np.exp(logits - logits.max(-1, keepdims=True))
    np.testing.assert_allclose(got, (p / p.sum(-1, keepdims=True)) @ coords[valid], rtol=1e-5, atol=1e-4)


def test_windowed_soft_assign_is_the_softmax_over_each_window(block_maps):
    rng = np.random.default_rng(6)
    src = _normalised(rng, (4, 18))
    dense, uv = features.dense_descriptors(block_maps, 2)
    trg, coords = np.asarray(dense).reshape(-1, 18), np.asarray(uv).reshape(-1, 2)
    valid = rng.uniform(size=(16, 32)) > 0.2
    grid_valid = valid.reshape(8, 2, 16, 2).all(axis=(1, 3)).reshape(-1)
    # The last centre lies far outside the image: its window holds no target.
    centres = np.array([[5.0, 3.0], [20.0, 10.0], [31.0, 15.0], [200.0, 200.0]], np.float32)
    radius, temperature = 4.5, 0.05
    uv_got, found = jax.jit(lambda s, m: matching.soft_assign_maps(
        s, m, temperature, 40, 2, trg_valid=jnp.asarray(valid), centres=jnp.asarray(centres), radius=radius,
        with_found=True))(jnp.asarray(src), block_maps)
    np.testing.assert_array_equal(np.asarray(found), [True, True, True, False])
    for i in range(3):
        inside = grid_valid & (np.abs(coords - centres[i]).max(-1) <= radius)
        logits = src[i].astype(np.float64) @ trg[inside].T / 18 / temperature
        p = np.exp(logits - logits.max())
        np.testing.assert_allclose(uv_got[i], p @ coords[inside] / p.sum(), rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(uv_got[3]), [0.0, 0.0])
    # The spread pass sees the same windows.
    targets = centres + 1.0
    _, spread = matching.soft_assign_maps(jnp.asarray(src), block_maps, temperature, 40, 2,
                                          trg_valid=jnp.asarray(valid), targets=jnp.asarray(targets), cap=3.0,
                                          centres=jnp.asarray(centres), radius=radius)
    inside = grid_valid & (np.abs(coords - centres[0]).max(-1) <= radius)
    logits = src[0].astype(np.float64) @ trg[inside].T / 18 / temperature
    p = np.exp(logits - logits.max())
    d2 = np.minimum(np.sum((coords[inside] - targets[0]) ** 2, -1), 9.0)
    np.testing.assert_allclose(spread[0], p @ d2 / p.sum(), rtol=1e-4)
    assert float(spread[3]) == 0.0
    with pytest.raises(ValueError, match="centres of shape"):
        matching.soft_assign_maps(jnp.asarray(src), block_maps, temperature, 40, 2, radius=radius)


@pytest.fixture(scope="module")
def block_maps():
    """Random encoder-like block maps for a 16x32 image (scales 1, 2, 4, 8)."""
    rng = np.random.default_rng(3)
    channels = (3, 4, 5, 6)
    return [jnp.asarray(rng.uniform(size=(16 // 2**b, 32 // 2**b, c)).astype(np.float32))
            for b, c in enumerate(channels)]


@pytest.mark.parametrize("stride, chunk_size", [(1, 100), (2, 40)])
def test_soft_assign_on_block_maps_equals_dense_descriptor_version(block_maps, stride, chunk_size):
    rng = np.random.default_rng(4)
    src = jnp.asarray(_normalised(rng, (5, 18)))
    temperature = 0.05

    def from_maps(s, maps):
        return matching.soft_assign_maps(s, maps, temperature, chunk_size, stride)

    def from_dense(s, maps):
        dense, uv = features.dense_descriptors(maps, stride)
        return matching.soft_assign(s, dense, uv, temperature, chunk_size=10_000)

    np.testing.assert_allclose(jax.jit(from_maps)(src, block_maps), jax.jit(from_dense)(src, block_maps),
                               rtol=1e-5, atol=1e-4)
    weights = jnp.asarray(rng.normal(size=(5, 2)).astype(np.float32))
    grad_maps = jax.jit(jax.grad(lambda s, m: jnp.sum(weights * from_maps(s, m)), argnums=(0, 1)))
    grad_dense = jax.jit(jax.grad(lambda s, m: jnp.sum(weights * from_dense(s, m)), argnums=(0, 1)))
    for g, e in zip(jax.tree.leaves(grad_maps(src, block_maps)), jax.tree.leaves(grad_dense(src, block_maps))):
        np.testing.assert_allclose(g, e, rtol=1e-4, atol=1e-5)


def test_soft_match_samples_descriptor_and_score_at_the_match(block_maps):
    rng = np.random.default_rng(5)
    dense, _ = features.dense_descriptors(block_maps)
    pixels = np.array([[3, 2], [30, 15], [17, 8]])
    src = dense[pixels[:, 1], pixels[:, 0]]
    scores = jnp.asarray(rng.uniform(size=(16, 32)).astype(np.float32))
    match = jax.jit(functools.partial(matching.soft_match, temperature=1e-3, chunk_size=64))(
        src, block_maps, scores)
    np.testing.assert_allclose(match.uv, pixels, atol=1e-2)
    np.testing.assert_allclose(match.descriptors, features.sample_descriptors(block_maps, match.uv), atol=1e-5)
    np.testing.assert_allclose(match.scores, features.bilinear_sample(scores, match.uv), atol=1e-6)


def _numpy_mnn(a, b, threshold, valid_a, valid_b):
    sim = a.astype(np.float64) @ b.T / a.shape[1]
    idx = np.full(len(a), -1)
    for i in np.flatnonzero(valid_a):
        cand = np.flatnonzero(valid_b)
        if cand.size == 0:
            continue
        j = cand[np.argmax(sim[i, cand])]
        back = np.flatnonzero(valid_a)[np.argmax(sim[valid_a, j])]
        if back == i and sim[i, j] >= threshold:
            idx[i] = j
    return idx


def test_mutual_nearest_neighbours_against_brute_force():
    rng = np.random.default_rng(6)
    b = _normalised(rng, (40, 16))
    perm = rng.permutation(40)[:25]
    a = b[perm] + rng.normal(scale=0.3, size=(25, 16))
    a[20:] = rng.normal(size=(5, 16))  # no counterpart
    a = ((a - a.mean(-1, keepdims=True)) / a.std(-1, keepdims=True)).astype(np.float32)
    valid_a = np.ones(25, bool); valid_a[3] = False
    valid_b = np.ones(40, bool); valid_b[perm[5]] = False
    for threshold in (0.0, 0.8):
        idx, sim = matching.mutual_nearest_neighbours(jnp.asarray(a), jnp.asarray(b), threshold,
                                                      jnp.asarray(valid_a), jnp.asarray(valid_b))
        np.testing.assert_array_equal(idx, _numpy_mnn(a, b, threshold, valid_a, valid_b))
    idx, sim = matching.mutual_nearest_neighbours(jnp.asarray(a), jnp.asarray(b), 0.8)
    # Noisy copies (ZNCC ~0.95) find their originals, unrelated descriptors (ZNCC ~0.5 at best)
    # none; the similarity reported is the ZNCC with the nearest neighbour.
    np.testing.assert_array_equal(np.asarray(idx)[:20], perm[:20])
    np.testing.assert_allclose(sim[:20], (a[:20] * b[perm[:20]]).mean(-1), atol=1e-5)
    assert np.all(np.asarray(idx)[20:] == -1)
