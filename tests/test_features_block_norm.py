"""Per-block descriptor normalisation: every encoder block weighs the same in the ZNCC."""

import jax
import jax.numpy as jnp
import numpy as np

from selfsup_jax.features import descriptors, matching
from selfsup_jax.features.unet import FeatureNet


def _zncc(a, b):
    a = (a - a.mean()) / a.std()
    b = (b - b.mean()) / b.std()
    return float(np.mean(a * b))


def test_zncc_of_block_normalised_descriptors_is_the_mean_of_per_block_znccs():
    net = FeatureNet(width=1 / 16, decoder_width=0.5, descriptor_block_norm=True)
    images = jax.random.uniform(jax.random.key(0), (2, 32, 64, 3))
    params = net.init(jax.random.key(1), images)
    plain = FeatureNet(width=1 / 16, decoder_width=0.5).apply(params, images)
    normed = net.apply(params, images)
    uv = jnp.asarray([[4.0, 6.0], [30.0, 17.0], [51.0, 3.0]])
    d0 = descriptors.sample_descriptors(tuple(m[0] for m in normed.descriptor_maps), uv)
    d1 = descriptors.sample_descriptors(tuple(m[1] for m in normed.descriptor_maps), uv)
    got = np.asarray(matching.zncc(d0, d1))
    # Reference from the raw block maps: the ZNCC of each block at the pixel, averaged over blocks.
    scales = [1, 2, 4, 8]
    for i, (u, v) in enumerate(np.asarray(uv)):
        per_block = []
        for m, s in zip(plain.descriptor_maps, scales):
            r, c = int(v) // s, int(u) // s
            per_block.append(_zncc(np.asarray(m[0, r, c], np.float64), np.asarray(m[1, r, c], np.float64)))
        expected = np.mean(per_block)
        # Coarse blocks are sampled between their pixel centres (bilinear), hence the tolerance.
        assert abs(got[i] - expected) < 0.15, (i, got[i], expected)
    # Without block normalisation the ZNCC is dominated by the 1/8 block (most channels): different.
    d0p = descriptors.sample_descriptors(tuple(m[0] for m in plain.descriptor_maps), uv)
    d1p = descriptors.sample_descriptors(tuple(m[1] for m in plain.descriptor_maps), uv)
    assert not np.allclose(np.asarray(matching.zncc(d0p, d1p)), got, atol=1e-3)


def test_block_normalised_maps_keep_descriptors_normalised_and_add_no_parameters():
    images = jax.random.uniform(jax.random.key(2), (1, 32, 32, 3))
    a = FeatureNet(width=1 / 16, decoder_width=0.5, descriptor_block_norm=True)
    b = FeatureNet(width=1 / 16, decoder_width=0.5)
    pa, pb = a.init(jax.random.key(3), images), b.init(jax.random.key(3), images)
    assert jax.tree.structure(pa) == jax.tree.structure(pb)
    maps = tuple(m[0] for m in a.apply(pa, images).descriptor_maps)
    total = sum(m.shape[-1] for m in maps)
    full = np.concatenate([np.asarray(jax.image.resize(m, (32, 32, m.shape[-1]), "nearest")) for m in maps], -1)
    for m in maps:
        x = np.asarray(m, np.float64)
        np.testing.assert_allclose(x.mean(-1), 0.0, atol=1e-5)
        # A pixel whose ReLU channels are (almost) all zero is shrunk by the eps guard; most are not.
        expected = np.sqrt(total / (4 * m.shape[-1]))
        assert np.all(x.std(-1) <= expected * (1 + 1e-4))
        assert np.mean(np.abs(x.std(-1) - expected) < 1e-3 * expected) > 0.9
    assert np.mean(np.abs(full.std(-1) - 1.0) < 1e-3) > 0.8
