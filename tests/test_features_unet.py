"""FeatureNet shapes, input checks and the dense / sparse descriptors built from its block maps."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selfsup_jax import features
from selfsup_jax.features import descriptors, unet

WIDTH = 1 / 16
H, W = 32, 64


@pytest.fixture(scope="module")
def tiny():
    net = features.FeatureNet(width=WIDTH)
    images = jax.random.uniform(jax.random.key(0), (2, H, W, 3))
    variables = jax.jit(net.init)(jax.random.key(1), images)
    return net, variables, images, jax.jit(net.apply)(variables, images)


def _interp_matrix(n_out: int, n_in: int) -> np.ndarray:
    """(n_out, n_in) half-pixel bilinear interpolation weights, edges clamped."""
    a = np.zeros((n_out, n_in))
    for i in range(n_out):
        x = np.clip((i + 0.5) * n_in / n_out - 0.5, 0, n_in - 1)
        lo = int(np.floor(x)); hi = min(lo + 1, n_in - 1)
        a[i, lo] += 1 - (x - lo)
        a[i, hi] += x - lo
    return a


def _numpy_dense_descriptors(maps) -> np.ndarray:
    """Paper's recipe: resize every block to full resolution, concatenate, normalise per pixel."""
    parts = []
    for block in maps:
        block = np.asarray(block, np.float64)
        a_y, a_x = _interp_matrix(H, block.shape[0]), _interp_matrix(W, block.shape[1])
        parts.append(np.einsum("yh,hwc,xw->yxc", a_y, block, a_x))
    d = np.concatenate(parts, axis=-1)
    d = d - d.mean(-1, keepdims=True)
    return d / np.sqrt((d**2).mean(-1, keepdims=True) + 1e-6)


def test_output_shapes_and_ranges(tiny):
    _, _, _, out = tiny
    assert out.keypoint_logits.shape == (2, H, W) and out.keypoint_logits.dtype == jnp.float32
    assert out.scores.shape == (2, H, W)
    assert np.all((np.asarray(out.scores) > 0) & (np.asarray(out.scores) < 1))
    channels = unet.block_channels(WIDTH)
    assert [m.shape for m in out.descriptor_maps] == [
        (2, H // 2**b, W // 2**b, channels[b]) for b in range(4)
    ]
    assert features.descriptor_dim(1.0) == 960
    assert features.descriptor_dim(WIDTH) == sum(channels[:4]) == 60


def test_encoder_parameter_count_is_vgg16():
    # VGG16's 13 conv layers hold 14,714,688 parameters (Simonyan & Zisserman, torchvision).
    net = features.FeatureNet(width=1.0)
    shapes = jax.eval_shape(net.init, jax.random.key(0), jnp.zeros((1, 16, 16, 3)))
    count = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(shapes["params"]["encoder"]))
    assert count == 14_714_688


@pytest.mark.parametrize("shape", [(1, 24, 64, 3), (1, 32, 40, 3)])
def test_size_not_multiple_of_16_is_an_error(tiny, shape):
    net, variables, _, _ = tiny
    with pytest.raises(ValueError, match=str(shape).replace("(", r"\(").replace(")", r"\)")):
        net.apply(variables, jnp.zeros(shape))


def test_bad_layout_or_dtype_is_an_error(tiny):
    net, variables, _, _ = tiny
    with pytest.raises(ValueError, match="NHWC"):
        net.apply(variables, jnp.zeros((1, 3, H, W)))
    with pytest.raises(ValueError, match="uint8"):
        net.apply(variables, jnp.zeros((1, H, W, 3), jnp.uint8))


def test_dense_descriptors_are_normalised_and_match_numpy_recipe(tiny):
    _, _, _, out = tiny
    maps = [m[1] for m in out.descriptor_maps]
    dense, uv = jax.jit(features.dense_descriptors)(maps)
    dense = np.asarray(dense)
    assert dense.shape == (H, W, 60)
    np.testing.assert_allclose(dense.mean(-1), 0.0, atol=1e-5)
    np.testing.assert_allclose(dense.std(-1), 1.0, atol=1e-4)
    np.testing.assert_allclose(dense, _numpy_dense_descriptors(maps), atol=2e-4)
    np.testing.assert_array_equal(uv[3, 5], [5.0, 3.0])
    # Batched maps give the per-image results.
    batched, _ = jax.jit(features.dense_descriptors)(out.descriptor_maps)
    np.testing.assert_allclose(batched[1], dense, atol=1e-6)


def test_sparse_sampling_equals_dense_map(tiny):
    _, _, _, out = tiny
    maps = [m[0] for m in out.descriptor_maps]
    dense, _ = jax.jit(features.dense_descriptors)(maps)
    rng = np.random.default_rng(0)
    pixels = np.stack([rng.integers(0, W, 20), rng.integers(0, H, 20)], axis=-1)
    sample = jax.jit(features.sample_descriptors)
    sampled = sample(maps, jnp.asarray(pixels, jnp.float32))
    np.testing.assert_allclose(sampled, np.asarray(dense)[pixels[:, 1], pixels[:, 0]], atol=1e-5)
    # Strided grid points sit at cell centres and carry the descriptors sampled there.
    coarse, uv = jax.jit(features.dense_descriptors, static_argnames="stride")(maps, stride=4)
    assert coarse.shape == (H // 4, W // 4, 60)
    np.testing.assert_allclose(uv[0, 0], [1.5, 1.5])
    at_grid = sample(maps, uv.reshape(-1, 2))
    np.testing.assert_allclose(coarse.reshape(-1, 60), at_grid, atol=1e-5)


def test_constant_descriptor_normalises_to_zero_not_nan():
    d = descriptors.normalize_descriptors(jnp.full((3, 8), 2.5))
    np.testing.assert_array_equal(d, 0.0)


def test_bfloat16_compute_runs_with_float32_heads(tiny):
    _, variables, images, out = tiny
    out16 = jax.jit(features.FeatureNet(width=WIDTH, dtype=jnp.bfloat16).apply)(variables, images)
    assert out16.keypoint_logits.dtype == jnp.float32 and out16.scores.dtype == jnp.float32
    assert out16.descriptor_maps[0].dtype == jnp.bfloat16
    np.testing.assert_allclose(out16.scores, out.scores, atol=0.05)
