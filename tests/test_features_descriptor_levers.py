"""Descriptor levers of the feature network: per-image channel standardisation and the learned head."""

import jax
import jax.numpy as jnp
import numpy as np

from selfsup_jax.features import descriptors, matching
from selfsup_jax.features.unet import FeatureNet, descriptor_dim


def test_instance_norm_standardises_every_channel_over_the_image():
    images = jax.random.uniform(jax.random.key(0), (2, 32, 64, 3))
    plain = FeatureNet(width=1 / 16, decoder_width=0.5)
    normed = FeatureNet(width=1 / 16, decoder_width=0.5, descriptor_instance_norm=True)
    params = plain.init(jax.random.key(1), images)
    raw = plain.apply(params, images).descriptor_maps
    out = normed.apply(params, images).descriptor_maps
    for r, m in zip(raw, out):
        r = np.asarray(r, np.float64)
        mean = r.mean(axis=(1, 2), keepdims=True)
        std = r.std(axis=(1, 2), keepdims=True)
        expected = (r - mean) / np.sqrt(std**2 + 1e-6)  # NumPy reference, per image and channel
        np.testing.assert_allclose(np.asarray(m), expected, rtol=1e-4, atol=1e-4)


def test_instance_norm_removes_a_per_channel_gain_and_offset_of_one_image():
    # The ZNCC of two images' descriptors is unchanged when one image's block maps are scaled and
    # offset per channel (a lighting change acting on each feature channel); without the
    # normalisation it is not.
    rng = np.random.default_rng(2)
    maps_a = tuple(jnp.asarray(np.abs(rng.normal(size=(16 // s, 24 // s, 8))).astype(np.float32)) for s in (1, 2))
    gain = [rng.uniform(0.5, 2.0, 8).astype(np.float32) for _ in maps_a]
    offset = [rng.uniform(0.0, 3.0, 8).astype(np.float32) for _ in maps_a]
    maps_b = tuple(m * g + o for m, g, o in zip(maps_a, gain, offset))
    uv = jnp.asarray(rng.uniform(0, [23, 15], (30, 2)), jnp.float32)
    from selfsup_jax.features.unet import instance_normalize

    def zncc(ma, mb):
        return np.asarray(matching.zncc(descriptors.sample_descriptors(ma, uv),
                                        descriptors.sample_descriptors(mb, uv)))

    normed = zncc(tuple(map(instance_normalize, maps_a)), tuple(map(instance_normalize, maps_b)))
    np.testing.assert_allclose(normed, 1.0, atol=1e-4)
    assert np.mean(zncc(maps_a, maps_b)) < 0.99


def test_descriptor_head_is_a_full_resolution_map_that_the_soft_assignment_trains():
    images = jax.random.uniform(jax.random.key(3), (2, 32, 64, 3))
    net = FeatureNet(width=1 / 16, decoder_width=0.5, descriptor_head=8)
    params = net.init(jax.random.key(4), images)
    out = net.apply(params, images)
    assert [m.shape for m in out.descriptor_maps][-1] == (2, 32, 64, 8)
    assert sum(m.shape[-1] for m in out.descriptor_maps) == descriptor_dim(1 / 16, head=8) == 4 + 8 + 16 + 32 + 8
    assert descriptors.descriptor_scales(tuple(m[0] for m in out.descriptor_maps)) == [1, 2, 4, 8, 1]

    def loss(p):
        maps = net.apply(p, images).descriptor_maps
        src = descriptors.sample_descriptors(tuple(m[0] for m in maps), jnp.asarray([[10.0, 7.0], [40.0, 20.0]]))
        uv = matching.soft_assign_maps(src, tuple(m[1] for m in maps), 0.05, chunk_size=512)
        return jnp.sum((uv - jnp.asarray([[12.0, 7.0], [38.0, 21.0]])) ** 2)

    grads = jax.grad(loss)(params)["params"]["descriptor_decoder"]
    assert float(jnp.abs(grads["head"]["kernel"]).sum()) > 0.0
